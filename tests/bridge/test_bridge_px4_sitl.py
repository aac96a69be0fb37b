"""Acceptance: the bridge's PX4 flavour against `homing-sitl run --autopilot px4` (the stub in
its PX4 personality, sitl/px4.py) in a subprocess on loopback. The stub is raw pymavlink with
its own code; a raw pymavlink peer plays the pilot's ground station; our tlog and the truth
file show what happened on each side.

The flow is PX4's offboard ritual (MAVSDK's offboard examples): arm in Hold, NAV_TAKEOFF
(AUTO.TAKEOFF, then Hold), stream setpoints, OFFBOARD, steps. Offboard loss (no setpoint for
COM_OF_LOSS_T) and a pilot's mode change are both changes the bridge did not ask for: the
pilot-override latch closes and the bridge sends nothing more.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
from bridge_fake_autopilot import wait_until
from bridge_sitl_support import sitl, step_north_east_and_confirm, tlog, truth
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from homing.firmware_bridge import PositionStep, SafetyRefusal

pytestmark = pytest.mark.slow

ALT_M = 3.0                 # above PX4's MIS_TAKEOFF_ALT (2.5 m), so it is flown as asked
OFFBOARD = 6 << 16
AUTO_LOITER = (3 << 24) | (4 << 16)
PX4_ORIGIN_ALT_M = 488.0    # PX4 SITL's home (PX4_HOME_ALT), the stub's default for px4


def px4_sitl(*args: str, **kwargs):
    return sitl("--autopilot", "px4", *args, **kwargs)


def sent(path: Path, kind: str) -> list:
    """What the bridge (component 191) sent, by message type."""
    return [m for m in tlog(path) if m.get_srcComponent() == 191 and m.get_type() == kind]


def airborne_in_offboard(v) -> None:
    """Hold -> arm -> NAV_TAKEOFF (AUTO.TAKEOFF, then Hold at ALT_M) -> OFFBOARD."""
    assert wait_until(lambda: v.telemetry().position_known, 10.0)
    assert v.telemetry().mode == "LOITER"          # PX4 boots in Hold (COM_FLTMODE_BOOT)
    assert v.arm().accepted
    assert v.takeoff(ALT_M).accepted
    assert wait_until(lambda: v.telemetry().mode == "TAKEOFF", 3.0)
    assert wait_until(lambda: v.telemetry().mode == "LOITER"
                      and -v.telemetry().down_m > ALT_M - 0.1, 20.0)
    assert not v.pilot_override                    # not engaged yet: PX4's own mode changes
    result = v.set_mode("OFFBOARD")
    assert result.accepted, result


def gcs(url: str):
    """A raw pymavlink ground station (system 255, QGroundControl's component 190)."""
    master = mavutil.mavlink_connection(url, source_system=255, source_component=190,
                                        dialect="ardupilotmega")
    master.mav = mav.MAVLink(master, srcSystem=255, srcComponent=190)   # MAVLink 2
    master.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    assert master.wait_heartbeat(timeout=5) is not None
    return master


def drain(master) -> None:
    """Read what queued up while the test slept: PX4 streams ~400 messages a second on this
    link, and a full socket buffer would drop the next ack."""
    while master.recv_match(blocking=False) is not None:
        pass


def gcs_ack(master, command: int, timeout_s: float = 3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = master.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if m is not None and m.command == command:
            return m
    return None


def test_px4_recognised_offboard_after_streaming_and_steps(connect, tmp_path) -> None:
    with px4_sitl() as s:
        log_path = tmp_path / "bridge.tlog"
        v = connect(s.mavlink_url_for_peer, tlog_path=str(log_path))
        t = v.telemetry()
        assert (t.autopilot, v.guided_mode, t.armed) == ("px4", "OFFBOARD", False)
        assert v.streams_requested_with == "SET_MESSAGE_INTERVAL"
        # takeoff took param7 as AMSL: the stub flew to ALT_M above its home
        airborne_in_offboard(v)
        last = truth(s)[-1]
        assert last["mode"] == "OFFBOARD" and last["up_m"] == pytest.approx(ALT_M, abs=0.1)
        step_north_east_and_confirm(v, s, 8.0)
        second = v.step(PositionStep(0.25, 0.0, math.pi / 2))
        assert v.wait_settled(second, 0.05, 8.0)
        time.sleep(1.0)
        assert truth(s)[-1]["mode"] == "OFFBOARD" and not v.pilot_override
        v.close()
        records = tlog(log_path)
        ours = [m for m in records if m.get_srcComponent() == 191]
        mode_cmds = [m for m in ours if m.get_type() == "COMMAND_LONG"
                     and m.command == mav.MAV_CMD_DO_SET_MODE]
        assert len(mode_cmds) == 1 and (mode_cmds[0].param2, mode_cmds[0].param3) == (6, 0)
        takeoff = [m for m in ours if m.get_type() == "COMMAND_LONG"
                   and m.command == mav.MAV_CMD_NAV_TAKEOFF]
        assert takeoff[0].param7 == pytest.approx(PX4_ORIGIN_ALT_M + ALT_M, abs=0.2)
        spt = [m for m in ours if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        t_mode = mode_cmds[0]._timestamp
        primed = [m for m in spt if t_mode - 1.2 <= m._timestamp < t_mode]
        assert len(primed) >= 5                     # > 2 Hz for a second before OFFBOARD
        # streamed at 10 Hz in OFFBOARD: no gap near COM_OF_LOSS_T
        stamps = [m._timestamp for m in spt if m._timestamp >= t_mode]
        assert max(b - a for a, b in zip(stamps, stamps[1:], strict=False)) < 0.5
        assert {m.coordinate_frame for m in spt} == {mav.MAV_FRAME_LOCAL_NED}
        heard = [m for m in records if m.get_srcComponent() == 1]
        beats = [m for m in heard if m.get_type() == "HEARTBEAT"]
        assert {m.autopilot for m in beats} == {mav.MAV_AUTOPILOT_PX4}
        assert OFFBOARD in {m.custom_mode for m in beats}


def test_offboard_loss_fails_safe_and_latches_the_pilot_override(connect, tmp_path,
                                                                 monkeypatch) -> None:
    with px4_sitl() as s:
        log_path = tmp_path / "bridge.tlog"
        v = connect(s.mavlink_url_for_peer, tlog_path=str(log_path))
        airborne_in_offboard(v)
        target = v.step(PositionStep(0.25, 0.0, 0.0))
        assert v.wait_settled(target, 0.05, 8.0)
        # the setpoint stream stalls (the companion's sender, not the link: heartbeats and
        # telemetry still flow); nothing else changes on the bridge's side
        send = v._send
        monkeypatch.setattr(v, "_send", lambda msg: None if msg.get_type()
                            == "SET_POSITION_TARGET_LOCAL_NED" else send(msg))
        t_stall = time.time()
        assert wait_until(lambda: v.pilot_override, 4.0)
        t_override = time.time()
        # PX4 left OFFBOARD after COM_OF_LOSS_T (1 s; the heartbeat says so within 1 s more);
        # without sticks the Position fallback is NAV_RCL_ACT's Return
        assert 0.9 <= t_override - t_stall <= 2.6
        assert v.telemetry().mode == "RTL"
        assert truth(s)[-1]["mode"] == "AUTO.RTL"
        monkeypatch.setattr(v, "_send", send)       # the sender recovers: still nothing goes
        for call in (lambda: v.step(PositionStep(0.25, 0.0, 0.0)), lambda: v.set_yaw(1.0),
                     v.hold, lambda: v.set_mode("OFFBOARD")):
            with pytest.raises(SafetyRefusal) as e:
                call()
            assert e.value.code == "pilot_override"
        time.sleep(1.5)
        assert v.telemetry().mode == "RTL" and truth(s)[-1]["mode"] == "AUTO.RTL"
        v.close()
        after = [m for m in sent(log_path, "SET_POSITION_TARGET_LOCAL_NED")
                 if m._timestamp >= t_stall]
        assert after == []
        modes = [m for m in sent(log_path, "COMMAND_LONG")
                 if m.command == mav.MAV_CMD_DO_SET_MODE and m._timestamp >= t_stall]
        assert modes == []


def test_a_pilot_mode_change_is_honoured_and_offboard_needs_a_stream_again(connect,
                                                                           tmp_path) -> None:
    with px4_sitl(peers=2) as s:
        log_path = tmp_path / "bridge.tlog"
        v = connect(s.peer_urls[0], tlog_path=str(log_path))
        airborne_in_offboard(v)
        first = v.step(PositionStep(0.25, 0.0, 0.0))
        assert v.wait_settled(first, 0.05, 8.0)
        pilot = gcs(s.peer_urls[1])
        drain(pilot)
        pilot.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, AUTO_LOITER)
        ack = gcs_ack(pilot, mav.MAV_CMD_DO_SET_MODE)   # PX4 acks SET_MODE as DO_SET_MODE
        assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
        assert wait_until(lambda: v.pilot_override, 3.0)
        t_override = time.time()
        still = truth(s)[-1]
        with pytest.raises(SafetyRefusal) as e:
            v.step(PositionStep(0.25, 0.0, 0.0))
        assert e.value.code == "pilot_override"
        time.sleep(1.5)
        last = truth(s)[-1]
        assert last["mode"] == "AUTO.LOITER" and v.telemetry().mode == "LOITER"
        assert math.dist((last["north_m"], last["east_m"]),
                         (still["north_m"], still["east_m"])) < 0.05
        # the pilot wants OFFBOARD back, but the bridge streams nothing while latched, so PX4
        # refuses it (armed: OFFBOARD's requirement is a setpoint stream), and tells QGC why
        drain(pilot)
        pilot.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0,
                                    mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0)
        ack = gcs_ack(pilot, mav.MAV_CMD_DO_SET_MODE)
        assert ack is not None and ack.result == mav.MAV_RESULT_TEMPORARILY_REJECTED
        time.sleep(1.2)
        assert v.telemetry().mode == "LOITER"
        v.close()       # nothing leaves while it closes either (no telemetry re-request)
        ours = [m for m in tlog(log_path) if m.get_srcComponent() == 191
                and m.get_type() in ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG")
                and m._timestamp >= t_override]
        assert ours == []
        pilot.close()


def test_after_an_override_offboard_comes_back_only_by_the_pilots_switch(connect,
                                                                         tmp_path) -> None:
    """The policy: after a pilot override the bridge never re-enters OFFBOARD by itself. The
    caller may stand by (a hold stream, no mode command) so that PX4 takes the pilot's own
    switch to OFFBOARD; nothing moves the vehicle until begin_homing() after that switch."""
    with px4_sitl(peers=2) as s:
        log_path = tmp_path / "bridge.tlog"
        v = connect(s.peer_urls[0], tlog_path=str(log_path))
        airborne_in_offboard(v)
        assert v.wait_settled(v.step(PositionStep(0.25, 0.0, 0.0)), 0.05, 8.0)
        pilot = gcs(s.peer_urls[1])
        drain(pilot)
        pilot.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, AUTO_LOITER)
        assert wait_until(lambda: v.pilot_override, 3.0)
        t_override = time.time()
        time.sleep(1.5)
        assert v.telemetry().mode == "LOITER"            # not by itself, and not refused:
        with pytest.raises(SafetyRefusal) as e:          # the bridge will not ask for it
            v.set_mode("OFFBOARD")
        assert e.value.code == "pilot_override"
        with pytest.raises(SafetyRefusal) as e:
            v.begin_homing()                             # the pilot must put it back first
        assert e.value.code == "pilot_override"
        t_standby = time.time()
        held = v.stand_by()
        assert held is not None and v.pilot_override
        time.sleep(0.5)
        drain(pilot)
        pilot.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0,
                                    mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0)
        ack = gcs_ack(pilot, mav.MAV_CMD_DO_SET_MODE)
        assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED   # the stream is there
        assert wait_until(lambda: v.telemetry().mode == "OFFBOARD", 3.0)
        still = truth(s)[-1]
        time.sleep(1.5)                                  # > COM_OF_LOSS_T: it stays, and holds
        last = truth(s)[-1]
        assert last["mode"] == "OFFBOARD" and v.telemetry().mode == "OFFBOARD"
        assert math.dist((last["north_m"], last["east_m"]),
                         (still["north_m"], still["east_m"])) < 0.05
        with pytest.raises(SafetyRefusal) as e:          # still the pilot's until a new session
            v.step(PositionStep(0.25, 0.0, 0.0))
        assert e.value.code == "pilot_override"
        v.begin_homing()
        assert not v.pilot_override
        step_north_east_and_confirm(v, s, 8.0)
        pilot.close()
        v.close()
    ours = [m for m in tlog(log_path) if m.get_srcComponent() == 191
            and m._timestamp >= t_override]
    assert not [m for m in ours if m.get_type() == "COMMAND_LONG"
                and m.command == mav.MAV_CMD_DO_SET_MODE]
    spt = [m for m in ours if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert spt and spt[0]._timestamp >= t_standby      # nothing between the override and it
    standing = [m for m in spt if m._timestamp < t_standby + 0.5]
    assert all(abs(m.z - held.down_m) < 0.1 for m in standing)


def test_offboard_first_then_takeoff_as_homing_onboard_orders_it(connect, tmp_path) -> None:
    """homing-onboard --takeoff's order: OFFBOARD on the ground, arm, takeoff, steps. The
    stream lives on while disarmed (PX4 arms in OFFBOARD only with it), the takeoff is an
    OFFBOARD setpoint (no NAV_TAKEOFF, so no AUTO.TAKEOFF and no Hold afterwards), and the
    mode is OFFBOARD from the request to the end."""
    with px4_sitl() as s:
        log_path = tmp_path / "bridge.tlog"
        v = connect(s.mavlink_url_for_peer, tlog_path=str(log_path))
        assert wait_until(lambda: v.telemetry().position_known, 10.0)
        ground_down_m = v.telemetry().down_m
        assert v.set_mode("OFFBOARD").accepted
        from_request = len(truth(s))
        time.sleep(1.5)        # longer than COM_OF_LOSS_T, disarmed in OFFBOARD
        assert v.telemetry().mode == "OFFBOARD" and not v.telemetry().armed
        assert v.arm().accepted
        assert v.takeoff(ALT_M).accepted
        assert wait_until(lambda: -v.telemetry().down_m > ALT_M - 0.05, 20.0)
        assert not v.pilot_override and v.telemetry().mode == "OFFBOARD"
        v.begin_homing()
        step_north_east_and_confirm(v, s, 8.0)
        assert {r["mode"] for r in truth(s)[from_request:]} == {"OFFBOARD"}
        assert truth(s)[-1]["up_m"] == pytest.approx(ALT_M, abs=0.1)
        v.close()
    commands = sent(log_path, "COMMAND_LONG")
    assert not [m for m in commands if m.command == mav.MAV_CMD_NAV_TAKEOFF]
    t_mode = next(m._timestamp for m in commands if m.command == mav.MAV_CMD_DO_SET_MODE)
    t_arm = next(m._timestamp for m in commands
                 if m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM)
    spt = [m for m in sent(log_path, "SET_POSITION_TARGET_LOCAL_NED") if m._timestamp >= t_mode]
    stamps = [m._timestamp for m in spt]
    assert max(b - a for a, b in zip(stamps, stamps[1:], strict=False)) < 0.5
    disarmed = [m for m in spt if m._timestamp < t_arm]
    assert len(disarmed) >= 10                     # 10 Hz for the 1.5 s disarmed in OFFBOARD
    assert all(abs(m.z - ground_down_m) < 0.1 for m in disarmed)   # a hold where it stands
    assert min(m.z for m in spt) == pytest.approx(ground_down_m - ALT_M, abs=0.1)
