"""The bridge over a real UDP socket against a raw-pymavlink fake autopilot on 127.0.0.1:
heartbeats, streams, commands, refusals, pilot override, link loss, signing, other systems, PX4
streaming, tlog. (Acceptance against `homing-sitl run` is in test_bridge_sitl.py.)"""

from __future__ import annotations

import hashlib
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest
from bridge_fake_autopilot import wait_until
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from homing.firmware_bridge import (
    ConnectTimeout,
    PositionStep,
    PositionTarget,
    SafetyLimits,
    SafetyRefusal,
)

KEY = hashlib.sha256(b"bridge tests").digest()



def flying(vehicle, ap, alt_m: float = 2.0) -> PositionTarget:
    assert vehicle.set_mode("GUIDED").accepted
    assert vehicle.arm().accepted
    assert vehicle.takeoff(alt_m).accepted
    assert wait_until(lambda: abs(ap.state.down_m + alt_m) < 1e-6)
    start = PositionTarget(0.0, 0.0, -alt_m, 0.0)
    assert vehicle.wait_settled(start, 1e-3, 2.0)   # the fake lands exactly on it
    return start


def setpoints(ap, after_t_s: float = 0.0) -> list:
    return [r for r in ap.messages("SET_POSITION_TARGET_LOCAL_NED") if r.t_s > after_t_s]


def test_connect_heartbeats_both_ways_and_telemetry(fake, connect) -> None:
    ap = fake(sysid=42)
    v = connect(ap.url)
    t = v.telemetry()
    assert (t.autopilot, t.system_id, t.component_id, t.mode, t.armed) == (
        "ardupilot", 42, 1, "STABILIZE", False)
    assert v.streams_requested_with == "SET_MESSAGE_INTERVAL"
    assert wait_until(lambda: len(ap.messages("HEARTBEAT")) >= 2, 2.5)
    hb = ap.messages("HEARTBEAT")[-1].msg
    # we are the autopilot's system id, component 191, an onboard controller, MAVLink 2
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (42, 191)
    assert (hb.type, hb.autopilot) == (mav.MAV_TYPE_ONBOARD_CONTROLLER,
                                       mav.MAV_AUTOPILOT_INVALID)
    assert hb.get_msgbuf()[0] == mav.PROTOCOL_MARKER_V2
    # the streams we asked for, at the rates we asked for
    requested = {int(r.msg.param1): r.msg.param2 for r in ap.messages("COMMAND_LONG")
                 if r.msg.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert requested[mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == pytest.approx(50_000)
    assert requested[mav.MAVLINK_MSG_ID_ATTITUDE] == pytest.approx(50_000)
    ap.state.north_m, ap.state.yaw_rad = 3.5, 1.0
    assert wait_until(lambda: v.telemetry().north_m == 3.5 and v.telemetry().yaw_rad == 1.0)
    t = v.telemetry()
    assert t.origin_known and t.link_ok and t.position_age_s < 0.5 and t.heard_age_s < 0.5
    assert t.battery_voltage_v == pytest.approx(12.6)


def test_no_heartbeat_gives_a_clear_message(connect) -> None:
    with pytest.raises(ConnectTimeout, match=r"no autopilot heartbeat on udpin:127.0.0.1:\d+ "
                                             r"within 0.5 s; nothing was received"):
        connect("udpin:127.0.0.1:0", heartbeat_timeout_s=0.5)


def test_request_data_stream_fallback(fake, connect) -> None:
    ap = fake(message_interval=False)
    v = connect(ap.url)
    assert v.streams_requested_with == "REQUEST_DATA_STREAM"
    assert wait_until(lambda: {r.msg.req_stream_id for r in ap.messages(
        "REQUEST_DATA_STREAM")} == {mav.MAV_DATA_STREAM_POSITION, mav.MAV_DATA_STREAM_EXTRA1,
                                    mav.MAV_DATA_STREAM_EXTENDED_STATUS})
    assert wait_until(lambda: v.telemetry().position_known)
    assert any(e.kind == "stream_fallback" for e in v.events)


def test_a_step_with_yaw_is_executed_and_confirmed_from_telemetry(fake, connect) -> None:
    ap = fake()
    v = connect(ap.url)
    flying(v, ap)
    target = v.step(PositionStep(0.25, 0.0, math.pi / 2))
    assert target == PositionTarget(0.25, 0.0, -2.0, math.pi / 2)
    assert v.wait_settled(target, 0.01, 3.0, yaw_tol_rad=0.01)
    sent = setpoints(ap)[-1].msg
    assert (sent.type_mask, sent.coordinate_frame) == (2552, mav.MAV_FRAME_LOCAL_NED)
    assert (sent.x, sent.y, sent.z) == pytest.approx((0.25, 0.0, -2.0))
    assert sent.yaw == pytest.approx(math.pi / 2)
    # set_yaw turns in place at the last target, not at the (jittery) estimate
    turn = v.set_yaw(-0.5)
    assert (turn.north_m, turn.east_m, turn.yaw_rad) == (0.25, 0.0, -0.5)
    assert v.wait_settled(turn, 0.01, 2.0, yaw_tol_rad=0.01)
    # wait_settled says no when the vehicle is not there
    assert not v.wait_settled(PositionTarget(5, 5, -2, 0), 0.1, 0.3)


def test_refusals_outside_guided_and_disarmed(fake, connect, caplog) -> None:
    ap = fake()
    v = connect(ap.url)
    assert wait_until(lambda: v.telemetry().position_known)
    target = PositionTarget(0.1, 0.0, 0.0, 0.0)
    with pytest.raises(SafetyRefusal) as e:
        v.goto(target)
    assert e.value.code == "mode" and "STABILIZE" in e.value.reason
    assert v.set_mode("GUIDED").accepted
    with pytest.raises(SafetyRefusal) as e:
        v.goto(target)
    assert e.value.code == "disarmed"
    with pytest.raises(SafetyRefusal) as e:
        v.hold()
    assert e.value.code == "disarmed"
    assert setpoints(ap) == []
    assert "refused goto: vehicle is disarmed [disarmed]" in caplog.text


def test_step_limit_geofence_and_stale_link(fake, connect) -> None:
    ap = fake(speed_m_s=20.0)
    limits = SafetyLimits(max_distance_m=1.0, max_altitude_change_m=0.5, max_step_m=0.6)
    v = connect(ap.url, limits=limits)
    flying(v, ap)
    with pytest.raises(SafetyRefusal) as e:
        v.goto(PositionTarget(0.7, 0.0, -2.0, 0.0))
    assert e.value.code == "step_too_long"
    start = v.begin_homing()
    assert (start.north_m, start.east_m, start.down_m) == pytest.approx((0, 0, -2))
    for n in (0.5, 1.0):
        v.goto(PositionTarget(n, 0.0, -2.0, 0.0))
        assert v.wait_settled(PositionTarget(n, 0.0, -2.0, 0.0), 0.01, 2.0)
    with pytest.raises(SafetyRefusal) as e:
        v.goto(PositionTarget(1.2, 0.0, -2.0, 0.0))
    assert e.value.code == "geofence_distance"
    with pytest.raises(SafetyRefusal) as e:
        v.goto(PositionTarget(1.0, 0.0, -2.55, 0.0))
    assert e.value.code == "geofence_altitude"
    n_sent = len(setpoints(ap))
    ap.silent.set()
    time.sleep(1.6)
    with pytest.raises(SafetyRefusal) as e:
        v.goto(PositionTarget(0.9, 0.0, -2.0, 0.0))
    assert e.value.code == "stale_link"
    assert len(setpoints(ap)) == n_sent


def test_pilot_override_latches_and_the_bridge_never_takes_the_mode_back(fake, connect):
    ap = fake()
    events = []
    v = connect(ap.url, on_event=events.append)
    flying(v, ap)
    v.goto(PositionTarget(0.2, 0.0, -2.0, 0.0))
    assert wait_until(lambda: len(setpoints(ap)) == 1)
    t_pilot = time.monotonic()
    ap.pilot_sets_mode("LOITER")
    assert wait_until(lambda: v.pilot_override, 2.0)
    for call in (lambda: v.goto(PositionTarget(0.3, 0.0, -2.0, 0.0)), lambda: v.set_yaw(1.0),
                 v.hold, lambda: v.set_mode("GUIDED"), v.begin_homing):
        with pytest.raises(SafetyRefusal) as e:
            call()
        assert e.value.code == "pilot_override"
    time.sleep(0.3)
    assert setpoints(ap, t_pilot) == []
    mode_commands = [r for r in ap.messages("COMMAND_LONG") if r.t_s > t_pilot
                     and r.msg.command == mav.MAV_CMD_DO_SET_MODE]
    assert mode_commands == []
    assert ap.state.mode == "LOITER"
    assert wait_until(lambda: any(e.kind == "pilot_override" for e in events))
    # the pilot puts it back; only a new session clears the latch
    ap.pilot_sets_mode("GUIDED")
    assert wait_until(lambda: v.telemetry().mode == "GUIDED")
    with pytest.raises(SafetyRefusal):
        v.goto(PositionTarget(0.3, 0.0, -2.0, 0.0))
    v.begin_homing()
    assert not v.pilot_override
    v.goto(PositionTarget(0.3, 0.0, -2.0, 0.0))
    assert v.wait_settled(PositionTarget(0.3, 0.0, -2.0, 0.0), 0.01, 2.0)


def test_our_own_mode_change_is_not_an_override(fake, connect) -> None:
    ap = fake()
    v = connect(ap.url)
    flying(v, ap)
    v.goto(PositionTarget(0.1, 0.0, -2.0, 0.0))
    assert v.set_mode("LAND").accepted
    time.sleep(0.1)
    assert not v.pilot_override and not v.telemetry().homing_active


def test_link_loss_and_reconnect_are_reported(fake, connect) -> None:
    ap = fake()
    events = []
    v = connect(ap.url, on_event=events.append, link_lost_after_s=0.5)
    assert wait_until(lambda: v.telemetry().position_known)
    ap.silent.set()
    assert wait_until(lambda: not v.telemetry().link_ok, 2.0)
    assert v.telemetry().link_losses == 1
    n_requests = len(ap.messages("COMMAND_LONG"))
    ap.silent.clear()
    assert wait_until(lambda: v.telemetry().link_ok, 3.0)
    assert wait_until(lambda: [e.kind for e in events][-2:] == ["link_lost", "link_restored"]
                      or "link_restored" in [e.kind for e in events], 2.0)
    kinds = [e.kind for e in events]
    assert kinds.index("link_lost") < kinds.index("link_restored")
    # telemetry is requested again (the autopilot may have rebooted meanwhile)
    assert wait_until(lambda: len(ap.messages("COMMAND_LONG")) > n_requests, 2.0)
    assert wait_until(lambda: v.telemetry().position_age_s < 0.5)


def test_signing_accepted_with_the_key_dropped_without(fake, connect) -> None:
    ap = fake(key=KEY)
    v = connect(ap.url, signing_key=KEY, require_signed=True)
    assert wait_until(lambda: v.telemetry().position_known)
    assert v.set_mode("GUIDED").accepted          # the fake rejects unsigned commands
    assert ap.rejected == 0
    sent = ap.messages("HEARTBEAT")[-1].msg.get_msgbuf()
    assert sent[2] & 1, "outgoing frames are signed"

    wrong = hashlib.sha256(b"wrong").digest()
    ap2 = fake(key=KEY)
    with pytest.raises(ConnectTimeout, match="dropped for a bad signature"):
        connect(ap2.url, signing_key=wrong, heartbeat_timeout_s=1.0)
    assert ap2.rejected > 0                       # and it dropped ours

    ap3 = fake()                                  # an unsigned autopilot
    with pytest.raises(ConnectTimeout, match="unsigned frame.* dropped"):
        connect(ap3.url, signing_key=KEY, require_signed=True, heartbeat_timeout_s=1.0)


def test_other_systems_are_ignored(fake, connect) -> None:
    ap = fake()
    v = connect(ap.url)
    flying(v, ap)
    other = mav.MAVLink(None, srcSystem=2, srcComponent=1)
    gcs = mav.MAVLink(None, srcSystem=1, srcComponent=190)
    for _ in range(5):
        ap.send_raw(mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 5, 4, 3).pack(other))
        ap.send_raw(mav.MAVLink_local_position_ned_message(1, 50, 50, -9, 0, 0, 0).pack(other))
        ap.send_raw(mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 9, 4, 3).pack(gcs))
        time.sleep(0.02)
    assert wait_until(lambda: v.telemetry().ignored_other_sources >= 15)
    t = v.telemetry()
    assert t.mode == "GUIDED" and not v.pilot_override and abs(t.north_m) < 1.0


def test_ack_retries_then_timeout(fake, connect) -> None:
    ap = fake()
    v = connect(ap.url, command_timeout_s=0.2, command_retries=3)
    ap.ack_commands = False
    result = v.set_mode("GUIDED")
    assert (result.accepted, result.result_name) == (False, "TIMEOUT")
    tries = [r.msg.confirmation for r in ap.messages("COMMAND_LONG")
             if r.msg.command == mav.MAV_CMD_DO_SET_MODE]
    assert tries == [0, 1, 2]
    ap.ack_commands = True
    result = v._command_long(mav.MAV_CMD_DO_MOTOR_TEST, 1)
    assert (result.accepted, result.result_name) == (False, "UNSUPPORTED")


def test_px4_offboard_streams_setpoints_before_and_while_in_it(fake, connect) -> None:
    ap = fake(px4=True)
    v = connect(ap.url)
    assert v.telemetry().autopilot == "px4" and v.guided_mode == "OFFBOARD"
    assert wait_until(lambda: v.telemetry().position_known)
    t_ask = time.monotonic()
    assert v.set_mode("OFFBOARD").accepted        # the fake denies OFFBOARD without a stream
    mode_cmd = [r for r in ap.messages("COMMAND_LONG")
                if r.msg.command == mav.MAV_CMD_DO_SET_MODE][-1]
    before = [r for r in setpoints(ap, t_ask) if r.t_s < mode_cmd.t_s]
    assert len(before) >= 5                       # >= 2 Hz for a second before asking
    assert v.arm().accepted
    v.goto(PositionTarget(0.5, 0.0, 0.0, 0.0))
    t0 = time.monotonic()
    time.sleep(1.0)
    while_in = setpoints(ap, t0)
    assert len(while_in) >= 5 and all(r.mode == "OFFBOARD" for r in while_in)
    assert while_in[-1].msg.x == pytest.approx(0.5)
    ap.pilot_sets_mode("POSCTL")
    assert wait_until(lambda: v.pilot_override, 2.0)
    t1 = time.monotonic()
    time.sleep(0.5)
    assert setpoints(ap, t1) == []


def test_statustext_and_named_value_float(fake, connect) -> None:
    ap = fake()
    v = connect(ap.url)
    v.status_text("homing: step 3", "WARNING")
    v.status_text("x" * 120)
    v.named_value_float("hm_conf", 0.75)
    assert wait_until(lambda: len(ap.messages("STATUSTEXT")) == 4)
    texts = [r.msg for r in ap.messages("STATUSTEXT")]
    assert (texts[0].text, texts[0].severity, texts[0].id) == ("homing: step 3", 4, 0)
    assert [len(m.text) for m in texts[1:]] == [50, 50, 20]
    assert [m.chunk_seq for m in texts[1:]] == [0, 1, 2] and texts[1].id == texts[3].id != 0
    assert wait_until(lambda: len(ap.messages("NAMED_VALUE_FLOAT")) == 1)
    nvf = ap.messages("NAMED_VALUE_FLOAT")[0].msg
    assert (nvf.name, nvf.value) == ("hm_conf", 0.75)
    with pytest.raises(ValueError, match="1..10 ASCII"):
        v.named_value_float("much_too_long", 1.0)
    with pytest.raises(ValueError, match="severity"):
        v.status_text("x", "LOUD")


def test_tlog_holds_both_directions_and_mavlogdump_reads_it(fake, connect, tmp_path) -> None:
    ap = fake()
    path = tmp_path / "flight.tlog"
    v = connect(ap.url, tlog_path=str(path))
    assert wait_until(lambda: v.telemetry().position_known)
    v.close()
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    seen = set()
    while (m := log.recv_match()) is not None:
        seen.add((m.get_type(), m.get_srcSystem(), m.get_srcComponent()))
    assert ("HEARTBEAT", 1, 191) in seen and ("COMMAND_LONG", 1, 191) in seen
    assert ("HEARTBEAT", 1, 1) in seen and ("LOCAL_POSITION_NED", 1, 1) in seen
    tool = Path(sys.executable).parent / "mavlogdump.py"
    out = subprocess.run([sys.executable, str(tool), "--types", "HEARTBEAT", str(path)],
                         capture_output=True, text=True, timeout=60, check=True).stdout
    ours = [line for line in out.splitlines() if "MAV_TYPE_ONBOARD_CONTROLLER" in line
            or "type : 18," in line]
    assert ours and all("HEARTBEAT" in line for line in ours)


def test_a_frame_read_while_the_link_closes_sends_nothing(fake, connect) -> None:
    """close() stops the threads, marks the link down, then joins the threads (up to 2 s
    each) before it closes the port. A frame the receive thread reads in that window used to
    look like a restored link and re-request telemetry from a closing link."""
    ap = fake()
    v = connect(ap.url)
    assert wait_until(lambda: v.telemetry().position_known)
    # what a late frame finds inside close(): stopped and marked down, the port still open
    with v._state_lock:
        v._link_ok = False
    v._stop.set()
    writes: list[bytes] = []
    v._transport.write = writes.append
    beat = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                         mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0,
                                         mav.MAV_STATE_STANDBY, 3)
    v._ingest(beat.pack(mav.MAVLink(None, srcSystem=ap.sysid, srcComponent=ap.compid)),
              time.monotonic())
    assert "link_restored" not in [e.kind for e in v.events]
    assert not v._restream_pending and not v.telemetry().link_ok
    v._request_streams()           # and whatever still runs, nothing leaves any more
    v.status_text("after close")
    assert writes == []


def test_stand_by_is_a_no_op_on_ardupilot(fake, connect) -> None:
    """GUIDED needs no stream: the pilot can select it at any time."""
    ap = fake()
    v = connect(ap.url)
    assert wait_until(lambda: v.telemetry().position_known)
    t0 = time.monotonic()
    assert v.stand_by() is None
    time.sleep(0.3)
    assert setpoints(ap, t0) == []
