"""`homing-sitl mission --autopilot URL`, the fast parts: which URLs serve, the truth records
made from the link (and which source they say), and the ground-station script's refusal to
take a vehicle that a pilot has or that is not ArduPilot (no autopilot process here)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from homing.deploy.formats.truth import read_truth
from homing.sitl.autopilot_messages import LOCATION_SCALING_M_PER_E7
from homing.sitl.gcs_driver import GcsDriver, GcsError
from homing.sitl.mission import MissionConfig, pattern_offsets_ne
from homing.sitl.mission_external import LinkTruth, relay_url
from homing.sitl.pose_follow import ESTIMATE
from homing.sitl.process import free_port

ARMED = mav2.MAV_MODE_FLAG_SAFETY_ARMED | mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def from_vehicle(msg: Any, system: int = 1) -> Any:
    msg._header.srcSystem, msg._header.srcComponent = system, 1
    return msg


def heartbeat(custom_mode: int, armed: bool, autopilot: int = mav2.MAV_AUTOPILOT_ARDUPILOTMEGA
              ) -> Any:
    base = ARMED if armed else mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    return from_vehicle(mav2.MAVLink_heartbeat_message(
        mav2.MAV_TYPE_QUADROTOR, autopilot, base, custom_mode, mav2.MAV_STATE_ACTIVE, 3))


@pytest.mark.parametrize(("url", "relay"), [
    ("udpin:127.0.0.1:14551", "udpout:127.0.0.1:14551"),
    ("udp:0.0.0.0:14540", "udpout:0.0.0.0:14540"),
    ("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5760"),
])
def test_the_relay_end_of_an_autopilot_url(url: str, relay: str) -> None:
    assert relay_url(url) == relay


@pytest.mark.parametrize("url", ["udpout:127.0.0.1:14550", "udpin:14550", "/dev/ttyACM0",
                                 "tcp:5760"])
def test_other_urls_are_refused_saying_what_serves(url: str) -> None:
    with pytest.raises(ValueError, match=r"--autopilot .*udpin:HOST:PORT.*tcp:HOST:PORT"):
        relay_url(url)
    with pytest.raises(ValueError, match="--autopilot"):
        MissionConfig(out=Path("m"), autopilot=url)


def test_cli_refuses_a_udpout_autopilot_in_one_line(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "homing.sitl.cli", "mission", "--out", "m",
                        "--autopilot", "udpout:127.0.0.1:14550"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "--autopilot" in r.stderr
    assert not (tmp_path / "m").exists()


def test_the_relay_shares_an_autopilots_tcp_server(tmp_path: Path) -> None:
    """ArduPilot SITL's tcp:5760 takes one client: the relay is it, and fans the stream out.
    A heartbeat split over two TCP segments reaches both peers whole; what the talking peer
    sends reaches the server; the listening peer's datagrams do not."""
    import socket
    import time

    from pymavlink import mavutil

    from homing.sitl.follow_process import MavlinkRelay

    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(10)
    mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = mav.heartbeat_encode(mavutil.mavlink.MAV_TYPE_QUADROTOR,
                              mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 4, 0).pack(mav)
    with MavlinkRelay(f"tcp:127.0.0.1:{server.getsockname()[1]}") as relay:
        conn, _ = server.accept()
        talker_url, listener_url = relay.add_output(talks_back=True), relay.add_output()
        talker = mavutil.mavlink_connection(talker_url, source_system=255)
        listener = mavutil.mavlink_connection(listener_url, source_system=254)
        try:
            got = []
            deadline = time.monotonic() + 10
            while len(got) < 2 and time.monotonic() < deadline:
                conn.sendall(hb[:7])
                time.sleep(0.05)
                conn.sendall(hb[7:])
                got = [p.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
                       for p in (talker, listener)]
                got = [m for m in got if m is not None]
            assert [m.get_srcSystem() for m in got] == [1, 1]
            talker.mav.named_value_float_send(0, b"from_gcs", 1.5)
            listener.mav.named_value_float_send(0, b"listener", 2.5)
            conn.settimeout(5)
            parser = mavutil.mavlink.MAVLink(None)
            names: list[str] = []
            deadline = time.monotonic() + 5
            while "from_gcs" not in names and time.monotonic() < deadline:
                for m in parser.parse_buffer(conn.recv(4096)) or []:
                    names.append(m.name)
            time.sleep(0.3)   # the listener's datagram, had it been forwarded, is here now
            conn.setblocking(False)
            try:
                for m in parser.parse_buffer(conn.recv(4096)) or []:
                    names.append(m.name)
            except BlockingIOError:
                pass
            assert names == ["from_gcs"]
            conn.close()
            deadline = time.monotonic() + 5
            while not relay.autopilot_closed and time.monotonic() < deadline:
                time.sleep(0.05)
            assert relay.autopilot_closed
        finally:
            talker.close()
            listener.close()
            server.close()


def test_pattern_points_fly_the_first_points_only() -> None:
    full = pattern_offsets_ne("spiral")
    assert len(full) == 100
    assert (pattern_offsets_ne("spiral", 24) == full[:24]).all()
    with pytest.raises(ValueError, match="--pattern-points 2"):
        MissionConfig(out=Path("m"), pattern_points=2)


# --- the truth from the link ----------------------------------------------------------------


def make_truth(tmp_path: Path) -> LinkTruth:
    return LinkTruth(f"udpin:127.0.0.1:{free_port(2)}", tmp_path / "truth.jsonl",
                     origin_enu_m=(500.0, 400.0))


def test_link_truth_from_the_estimate_in_world_enu(tmp_path: Path) -> None:
    truth = make_truth(tmp_path)   # not started: fed by hand, on a clock of our own
    try:
        truth._observe(heartbeat(4, armed=True), 10.0)
        truth._observe(from_vehicle(mav2.MAVLink_local_position_ned_message(
            10_000, 2.0, -1.0, -1.89, 0, 0, 0)), 10.0)
        truth._observe(from_vehicle(mav2.MAVLink_attitude_message(
            10_000, 0, 0, 1.5708, 0, 0, 0)), 10.0)
        truth._write(10.05)
    finally:
        truth.close()
    (rec,) = read_truth(tmp_path / "truth.jsonl")
    # 2 m north, 1 m west of the EKF origin, which is the world's (500, 400) ENU
    assert (rec.t_s, rec.east_m, rec.north_m, rec.up_m) == (10.05, 499.0, 402.0, 1.89)
    assert rec.yaw_deg == pytest.approx(90.0, abs=1e-3)
    assert (rec.est_north_m, rec.est_east_m, rec.armed, rec.mode) == (2.0, -1.0, True,
                                                                      "GUIDED")
    info = truth.info()
    assert info["source"] == ESTIMATE and info["records_by_source"] == {ESTIMATE: 1}
    assert "no odometry drift" in info["note"]


def test_link_truth_prefers_the_simulator_state(tmp_path: Path) -> None:
    truth = make_truth(tmp_path)
    lat0, lon0 = 520_000_000, 43_000_000
    try:
        truth._observe(heartbeat(4, armed=True), 10.0)
        truth._observe(from_vehicle(mav2.MAVLink_gps_global_origin_message(lat0, lon0, 0)),
                       10.0)
        # the estimate says the origin; the simulator says 3 m north (the estimate drifted)
        truth._observe(from_vehicle(mav2.MAVLink_local_position_ned_message(
            10_000, 0.0, 0.0, -1.89, 0, 0, 0)), 10.0)
        truth._observe(from_vehicle(mav2.MAVLink_attitude_message(
            10_000, 0, 0, 0.0, 0, 0, 0)), 10.0)
        truth._observe(from_vehicle(mav2.MAVLink_simstate_message(
            0, 0, 0.5, 0, 0, 0, 0, 0, 0, lat0 + round(3.0 / LOCATION_SCALING_M_PER_E7),
            lon0)), 10.0)
        truth._write(10.02)
    finally:
        truth.close()
    (rec,) = read_truth(tmp_path / "truth.jsonl")
    assert rec.north_m == pytest.approx(403.0, abs=0.01) and rec.east_m == pytest.approx(500.0)
    assert rec.est_north_m == 0.0 and rec.yaw_deg == pytest.approx(28.648, abs=1e-3)
    assert truth.info()["source"] == "SIMSTATE"


# --- the ground-station script takes only the vehicle it expects -----------------------------


class FakeMaster:
    """pymavlink's connection as GcsDriver uses it; records what would be sent."""

    def __init__(self, first_heartbeat: Any) -> None:
        self.first = first_heartbeat
        self.target_system = self.target_component = 1
        self.sent: list[Any] = []
        master = self

        class Mav:
            def __getattr__(self, name: str) -> Any:
                return lambda *args: master.sent.append((name, args))

        self.mav = Mav()

    def wait_heartbeat(self, timeout: float) -> Any:
        return self.first

    def recv_match(self, blocking: bool, timeout: float) -> None:
        return None

    def close(self) -> None:
        pass


def driver_seeing(hb: Any, height_m: float) -> tuple[GcsDriver, FakeMaster]:
    master = FakeMaster(hb)
    gcs = GcsDriver(master, timeout_s=1.0)
    gcs._handle(from_vehicle(mav2.MAVLink_local_position_ned_message(
        1000, 0.0, 0.0, -height_m, 0, 0, 0)))
    gcs._handle(from_vehicle(mav2.MAVLink_attitude_message(1000, 0, 0, 0, 0, 0, 0)))
    return gcs, master


def commands(master: FakeMaster) -> list[int]:
    return [args[2] for name, args in master.sent if name == "command_long_send"]


@pytest.mark.parametrize(("hb", "height_m", "message"), [
    (heartbeat(5, armed=True), 1.9, "armed in LOITER: a pilot has it"),
    (heartbeat(5, armed=True), 0.0, "armed in LOITER: a pilot has it"),
    (heartbeat(0, armed=False, autopilot=mav2.MAV_AUTOPILOT_PX4), 0.0, "the vehicle is PX4"),
])
def test_never_takes_a_vehicle_it_does_not_expect(hb: Any, height_m: float,
                                                  message: str) -> None:
    gcs, master = driver_seeing(hb, height_m)
    try:
        with pytest.raises(GcsError, match=message):
            gcs.guided_takeoff(1.89, timeout_s=1.0)
    finally:
        gcs.close()
    # nothing but the telemetry rates asked at connection: no mode, no arming, no setpoint
    assert commands(master) == [mav2.MAV_CMD_SET_MESSAGE_INTERVAL] * 2
    assert not [n for n, _ in master.sent if n == "set_position_target_local_ned_send"]


def test_an_airborne_guided_vehicle_is_flown_without_arming_or_takeoff() -> None:
    gcs, master = driver_seeing(heartbeat(4, armed=True), 1.89)
    try:
        view = gcs.guided_takeoff(1.89, timeout_s=1.0)
    finally:
        gcs.close()
    assert view.mode == "GUIDED" and view.armed
    assert commands(master) == [mav2.MAV_CMD_SET_MESSAGE_INTERVAL] * 2
    setpoints = [a for n, a in master.sent if n == "set_position_target_local_ned_send"]
    assert setpoints and setpoints[0][5:8] == (0.0, 0.0, -1.89)   # hold where it is


@pytest.mark.parametrize(("options", "message"), [
    ({"jobs": 2}, "--autopilot with --jobs 2 --executor local: one vehicle"),
    ({"executor": "ray"}, "--autopilot with --jobs 1 --executor ray: one vehicle"),
    ({"autopilot": "udpout:127.0.0.1:14550"}, "--autopilot 'udpout:127.0.0.1:14550'"),
])
def test_campaign_on_one_external_vehicle_runs_in_turn(options: dict, message: str) -> None:
    from homing.sitl.campaign import CampaignConfig

    with pytest.raises(ValueError, match=message):
        CampaignConfig(out=Path("c"), **{"autopilot": "udpin:127.0.0.1:14551", **options})
    cfg = CampaignConfig(out=Path("c"), autopilot="udpin:127.0.0.1:14551")
    assert cfg.mission(Path("c/runs/00")).autopilot == "udpin:127.0.0.1:14551"
