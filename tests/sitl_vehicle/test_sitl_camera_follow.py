"""`homing-sitl camera --follow URL`: the pose tracker (interpolation, holding, staleness, the
clock, truth sources) on hand-made messages, then the camera as a process following a
`homing-sitl run` vehicle it does not own, flown by a raw-pymavlink ground station whose link
the camera only hears (through a relay, as MAVProxy --out gives it)."""

from __future__ import annotations

import json
import math
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from homing.deploy.formats.calib import load_calibration
from homing.sitl import cli
from homing.sitl.autopilot_messages import LOCATION_SCALING_M_PER_E7
from homing.sitl.camera_server import jpeg_with_comment
from homing.sitl.follow_process import CameraFollowProcess, MavlinkRelay
from homing.sitl.pose_follow import (
    ESTIMATE,
    ClockSync,
    PoseTracker,
    PoseUnavailable,
    interpolate_yaw,
    ne_from_latlon_e7,
    yaw_from_quaternion,
)
from homing.sitl.process import SitlProcess

# --- the tracker, on hand-made messages ------------------------------------------------------


def wire(msg: Any, system_id: int = 1) -> Any:
    """`msg` as it arrives: encoded by system `system_id` and parsed again (header and all)."""
    out = bytearray()

    class Sink:
        def write(self, data: bytes) -> None:
            out.extend(data)

    M.MAVLink(Sink(), srcSystem=system_id, srcComponent=1).send(msg)
    return M.MAVLink(None).parse_buffer(bytes(out))[0]


def heartbeat(system_id: int = 1, autopilot: int = M.MAV_AUTOPILOT_ARDUPILOTMEGA) -> Any:
    return wire(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, autopilot, 0, 4, 4, 3),
                system_id)


def lpn(t_boot_s: float, n: float, e: float, d: float = -1.89, system_id: int = 1) -> Any:
    return wire(M.MAVLink_local_position_ned_message(int(round(t_boot_s * 1e3)), n, e, d,
                                                     0, 0, 0), system_id)


def att(t_boot_s: float, yaw_rad: float) -> Any:
    return wire(M.MAVLink_attitude_message(int(round(t_boot_s * 1e3)), 0, 0, yaw_rad, 0, 0, 0))


def tracker_with(*samples: tuple[float, Any]) -> PoseTracker:
    tracker = PoseTracker()
    tracker.observe(heartbeat(), 0.0)
    for t_rx, msg in samples:
        tracker.observe(msg, t_rx)
    return tracker


def test_yaw_interpolates_along_the_shorter_arc() -> None:
    assert interpolate_yaw(math.radians(170), math.radians(-170), 0.5) == pytest.approx(math.pi)
    assert interpolate_yaw(math.radians(-170), math.radians(170), 0.25) == pytest.approx(
        math.radians(-175))
    assert interpolate_yaw(math.radians(10), math.radians(-30), 0.5) == pytest.approx(
        math.radians(-10))
    # a quaternion of yaw 90 deg (east) about the down axis
    half = math.radians(90) / 2
    assert yaw_from_quaternion((math.cos(half), 0, 0, math.sin(half))) == pytest.approx(
        math.pi / 2)


def test_clock_sync_takes_the_least_delayed_message_and_resets_on_reboot() -> None:
    clock = ClockSync()
    assert clock.local_s(1.0, 101.030) == pytest.approx(101.030)
    assert clock.local_s(1.1, 101.105) == pytest.approx(101.105)   # less delayed: offset 100.005
    assert clock.local_s(1.2, 101.290) == pytest.approx(101.205)   # a late one keeps it
    assert clock.local_s(0.1, 300.0) == pytest.approx(300.0)       # rebooted: a new offset


def test_position_is_interpolated_held_and_refused_when_stale() -> None:
    # boot 1.000 s arrives at 101.000, boot 1.100 at 101.100: offset 100 s
    tracker = tracker_with((101.0, lpn(1.0, 0.0, 0.0)), (101.0, att(1.0, math.radians(179))),
                           (101.1, lpn(1.1, 1.0, -2.0)), (101.1, att(1.1, math.radians(-179))))
    mid = tracker.pose_at(101.05, max_age_s=0.2)
    assert (mid.north_m, mid.east_m, mid.lag_s) == pytest.approx((0.5, -1.0, 0.0))
    assert abs(mid.yaw_rad) == pytest.approx(math.pi)      # through south, not through north
    assert mid.source == ESTIMATE
    held = tracker.pose_at(101.25, max_age_s=0.2)
    assert (held.north_m, held.east_m, held.lag_s) == pytest.approx((1.0, -2.0, 0.15))
    with pytest.raises(PoseUnavailable) as e:
        tracker.pose_at(101.35, max_age_s=0.2)
    assert e.value.reason == "stale" and "0.25 s old" in str(e.value)


def test_no_pose_before_any_and_none_across_a_gap_in_the_stream() -> None:
    with pytest.raises(PoseUnavailable) as e:
        tracker_with().pose_at(5.0, max_age_s=0.2)
    assert e.value.reason == "no_pose"
    tracker = tracker_with((101.0, lpn(1.0, 0.0, 0.0)), (101.0, att(1.0, 0.0)),
                           (102.0, lpn(2.0, 1.0, 0.0)), (102.0, att(2.0, 0.0)))
    with pytest.raises(PoseUnavailable, match="gap"):
        tracker.pose_at(101.5, max_age_s=0.2)


def test_other_systems_and_ground_stations_are_not_followed() -> None:
    tracker = PoseTracker()
    tracker.observe(heartbeat(255, M.MAV_AUTOPILOT_INVALID), 0.0)   # a GCS first: not it
    tracker.observe(heartbeat(1), 0.0)
    tracker.observe(lpn(1.0, 5.0, 5.0, system_id=2), 101.0)
    tracker.observe(lpn(1.0, 1.0, 1.0), 101.0)
    tracker.observe(att(1.0, 0.0), 101.0)
    assert tracker.system_id == 1 and tracker.ignored_other_systems == 1
    assert tracker.pose_at(101.0, 0.2).north_m == pytest.approx(1.0)


def test_the_simulators_truth_is_preferred_relative_to_the_derived_origin() -> None:
    lat0, lon0 = -353632620, 1491652370
    origin_lat = lat0 - 2.0 / LOCATION_SCALING_M_PER_E7     # the EKF is 2 m north of it
    n, e = ne_from_latlon_e7(lat0, lon0, origin_lat, lon0)
    assert (n, e) == pytest.approx((2.0, 0.0))
    def gpi(t_boot_s: float) -> Any:
        return wire(M.MAVLink_global_position_int_message(int(round(t_boot_s * 1e3)), lat0,
                                                          lon0, 0, 0, 0, 0, 0, 0))

    # as ArduPilot sends them: GLOBAL_POSITION_INT just before LOCAL_POSITION_NED of one instant
    tracker = tracker_with((100.95, lpn(0.95, 5.0, 5.0)), (101.0, gpi(1.0)),
                           (101.0, lpn(1.0, 2.0, 0.0)), (101.0, att(1.0, 0.1)))
    assert tracker.origin_e7 == pytest.approx((origin_lat, lon0), abs=1e-3)
    # the simulator has the vehicle 0.3 m further north and 0.5 m east, facing east
    lat = lat0 + 0.3 / LOCATION_SCALING_M_PER_E7
    lon = lon0 + 0.5 / (LOCATION_SCALING_M_PER_E7 * math.cos(math.radians(origin_lat * 1e-7)))
    tracker.observe(wire(M.MAVLink_simstate_message(0, 0, math.pi / 2, 0, 0, 0, 0, 0, 0,
                                                    int(round(lat)), int(round(lon)))), 101.0)
    pose = tracker.pose_at(101.0, 0.2)
    assert pose.source == "SIMSTATE"
    assert (pose.north_m, pose.east_m, pose.yaw_rad) == pytest.approx((2.3, 0.5, math.pi / 2),
                                                                      abs=0.02)
    assert pose.down_m == pytest.approx(-1.89)      # the height stays the EKF's
    no_truth = PoseTracker(use_truth=False)
    no_truth.observe(heartbeat(), 0.0)
    for msg in (lpn(1.0, 2.0, 0.0), att(1.0, 0.1)):
        no_truth.observe(msg, 101.0)
    assert no_truth.pose_at(101.0, 0.2).source == ESTIMATE


def test_frames_are_placed_at_the_origin_in_the_world_and_refused_without_a_pose() -> None:
    import io

    from homing.sitl.camera_follow import FrameStats, make_frame_function
    from homing.sitl.camera_server import FrameUnavailable

    class Recorder:  # stands in for the renderer: keeps the pose asked for
        def __init__(self) -> None:
            self.poses: list[Any] = []

        def raw(self, pose: Any, **_: Any) -> np.ndarray:  # (frame_index, time_s)
            self.poses.append(pose)
            return np.zeros((4, 4, 3), np.uint8)

    def terrain(east: Any, north: Any) -> Any:  # a slope: 0.1 m up per metre east
        return 0.1 * (np.asarray(east) - 100.0)

    now = time.monotonic()
    tracker = tracker_with((now, lpn(1.0, 2.0, -1.0, d=-1.5)), (now, att(1.0, 0.3)))
    log = io.StringIO()
    stats, renderer = FrameStats(log), Recorder()
    frame = make_frame_function(renderer, tracker, (100.0, 50.0), terrain, stats,
                                max_pose_age_s=5.0, pose_delay_s=0.0)
    image, t_capture = frame()
    pose = renderer.poses[-1]
    # NED (2 north, -1 east) from the origin at world (100 E, 50 N); the origin's ground is 0,
    # the ground here 0.1 m lower: 1.5 m up + 0.1 m
    assert (pose.east_m, pose.north_m, pose.yaw_rad) == pytest.approx((99.0, 52.0, 0.3))
    assert pose.height_above_terrain_m == pytest.approx(1.6)
    assert time.monotonic() - 1.0 < t_capture <= time.monotonic() and image.shape == (4, 4, 3)
    assert stats.status()["frames"] == 1 and "pose from LOCAL_POSITION_NED" in log.getvalue()

    stale = make_frame_function(renderer, tracker, (100.0, 50.0), terrain, stats,
                                max_pose_age_s=0.001, pose_delay_s=0.0)
    time.sleep(0.01)
    t0 = time.monotonic()
    with pytest.raises(FrameUnavailable, match="old"):
        stale()
    assert time.monotonic() - t0 >= 0.45    # it waited for a fresh pose first
    assert stats.status()["refused"]["stale"] == 1 and "no frame: newest" in log.getvalue()


def test_the_camera_server_sends_nothing_for_an_unavailable_frame() -> None:
    from homing.sitl.camera_server import CameraServer, FrameUnavailable

    def frame() -> tuple[np.ndarray, float]:
        time.sleep(0.05)
        raise FrameUnavailable("no pose for it")

    with CameraServer(frame, port=0) as server:
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(server.url.replace("stream.mjpg", "snapshot.jpg"),
                                   timeout=5)
        assert e.value.code == 503 and b"no pose for it" in e.value.read()
        with urllib.request.urlopen(server.url, timeout=1.0) as stream:
            with pytest.raises(TimeoutError):
                while True:
                    assert b"--homingframe" not in stream.readline()
        assert server.frames_rendered == 0 and server.error is None


def test_bad_options_give_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["camera", "--follow", "udpin:127.0.0.1:1", "--camera-size", "8"]) == 2
    assert "--camera-size 8" in capsys.readouterr().err
    assert cli.main(["camera", "--follow", "udpin:127.0.0.1:1", "--max-pose-age", "0"]) == 2
    assert "--max-pose-age 0" in capsys.readouterr().err
    assert cli.main(["camera", "--follow", "udpin:127.0.0.1:1", "--origin", "1"]) == 2
    assert "--origin '1'" in capsys.readouterr().err
    assert cli.main(["camera", "--follow", "udpout:127.0.0.1:14550"]) == 2
    assert "hears nothing on udpout:" in capsys.readouterr().err


# --- the camera following a vehicle it does not own ------------------------------------------

SIZE = 160


@pytest.fixture(scope="module")
def rig() -> Iterator[tuple[SitlProcess, MavlinkRelay, str, CameraFollowProcess, Any]]:
    from homing.sitl.gcs_driver import GcsDriver

    with SitlProcess(world="landmarks", peers=1, camera=False) as sitl, \
            MavlinkRelay(sitl.mavlink_urls[0]) as relay:
        gcs_url = relay.add_output(talks_back=True)
        camera_url = relay.add_output()
        with CameraFollowProcess(camera_url, "--status-interval", "0.5", world="landmarks",
                                 camera_size=SIZE) as camera, \
                GcsDriver.connect(gcs_url, 30.0) as gcs:
            yield sitl, relay, camera_url, camera, gcs
            assert camera.stop() == 0


def truth_lines(sitl: SitlProcess) -> list[dict]:
    assert sitl.truth_path is not None
    return [json.loads(line) for line in sitl.truth_path.read_text().splitlines()]


def snapshot(url: str) -> tuple[float, np.ndarray]:
    with urllib.request.urlopen(url.replace("stream.mjpg", "snapshot.jpg"), timeout=10) as r:
        stamp = float(r.headers["X-Capture-Time-Monotonic"])
        image = cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR)
    return stamp, image


@pytest.mark.timeout(120)
def test_frames_match_the_pose_of_a_vehicle_it_does_not_own(rig: Any) -> None:
    from homing.sitl.gcs_driver import NedTarget
    from homing.sitl.render import CameraPose, Renderer
    from homing.sitl.world import build_world

    sitl, _, _, camera, gcs = rig
    lens = load_calibration(camera.calib_path)
    renderer = Renderer(build_world("landmarks", seed=1), lens)

    def error(image: np.ndarray, truth: dict, d_yaw_deg: float = 0.0, d_east_m: float = 0.0,
              d_north_m: float = 0.0) -> float:
        """Mean abs difference from the frame the camera serves at that pose (the render,
        JPEG-encoded as the server does it), grey levels."""
        pose = CameraPose(truth["east_m"] + d_east_m, truth["north_m"] + d_north_m,
                          math.radians(truth["yaw_deg"] + d_yaw_deg),
                          truth["height_above_terrain_m"])
        jpeg = jpeg_with_comment(renderer.raw(pose), "", 90)
        expected = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        return float(np.abs(image.astype(np.float64) - expected).mean())

    gcs.guided_takeoff(1.89)
    for target in (NedTarget(0.0, 0.0, -1.89, 0.0),
                   NedTarget(1.5, -1.0, -1.89, math.radians(120.0))):
        gcs.wait_arrived(target, tol_m=0.03, timeout_s=30.0)
        time.sleep(1.0)  # the yaw settles too
        stamp, image = snapshot(camera.camera_url)
        truth = [t for t in truth_lines(sitl) if t["t_s"] <= stamp][-1]
        assert truth["east_m"] - sitl.ready["start_enu_m"][0] == pytest.approx(
            target.east_m, abs=0.05)
        err = error(image, truth)
        # the hover wanders by millimetres and the pose is held up to a sample period, so
        # the frame is not byte-identical (a few mm already cost ~0.5 grey levels); it is
        # clearly nearer the true pose than any pose 0.2 m or 2 deg beside it
        near = {f"{name} {d:+g}": error(image, truth, **{name: d}) for name, d in (
            ("d_yaw_deg", 2.0), ("d_yaw_deg", -2.0), ("d_east_m", 0.2), ("d_east_m", -0.2),
            ("d_north_m", 0.2), ("d_north_m", -0.2))}
        print(f"at {target}: mean abs error {err:.2f}; beside it: "
              + ", ".join(f"{k} {v:.2f}" for k, v in near.items()))
        assert err < 1.5
        assert min(near.values()) > 1.5 * err

    status = camera.wait_status(lambda s: s["frames"] >= 2, 5.0)
    assert status["pose_source"] == ESTIMATE and status["system_id"] == 1
    assert status["other_systems_ignored"] == 0
    # the camera hears both streams the ground station asked for (their rates are wall-clock
    # figures of a stub on a shared machine: measured in bench_follow_camera, not asserted)
    assert status["pose_rate_hz"]["LOCAL_POSITION_NED"] > 0
    assert status["pose_rate_hz"]["ATTITUDE"] > 0


@pytest.mark.timeout(90)
def test_a_silent_vehicle_gives_no_frames_and_says_so(rig: Any) -> None:
    sitl, relay, camera_url, camera, gcs = rig
    snapshot(camera.camera_url)          # frames now
    before = camera.wait_status(lambda s: True, 5.0)["refused"]["stale"]
    relay.muted.add(camera_url)          # the vehicle goes quiet for the camera
    try:
        time.sleep(0.5)
        with pytest.raises(urllib.error.HTTPError) as e:
            snapshot(camera.camera_url)
        assert e.value.code == 503 and b"old" in e.value.read()
        status = camera.wait_status(lambda s: s["refused"]["stale"] > before, 5.0)
        assert status["refused_s"] > 0
        assert "homing-sitl camera: no frame: newest" in camera.stderr
        # the stream sends nothing while the pose is stale
        with urllib.request.urlopen(camera.camera_url, timeout=1.5) as stream:
            with pytest.raises(TimeoutError):
                while True:
                    assert b"--homingframe" not in stream.readline()
    finally:
        relay.muted.discard(camera_url)
    stamp, _ = snapshot(camera.camera_url)  # and frames again once it speaks
    assert time.monotonic() - stamp < 0.5
    deadline = time.monotonic() + 2.0
    while "frames again" not in camera.stderr and time.monotonic() < deadline:
        time.sleep(0.05)
    assert "frames again" in camera.stderr


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_the_mavproxy_recipe_streams_enough_for_the_camera(tmp_path: Path) -> None:
    """docs/sitl.md's ArduPilot recipe with the stub in the autopilot's place: MAVProxy as the
    ground station (--streamrate 20) and its --out udp: to the camera."""
    import os
    import socket
    import subprocess

    from homing.sitl.process import free_port

    mavproxy = Path(__file__).resolve().parents[2] / ".venv" / "bin" / "mavproxy.py"
    if not mavproxy.exists():
        pytest.skip(f"MAVProxy is not installed ({mavproxy})")
    port = free_port(socket.SOCK_DGRAM)
    with SitlProcess(world="landmarks", peers=1, transport="tcpin", camera=False) as sitl:
        proc = subprocess.Popen(
            [str(mavproxy), f"--master={sitl.peer_urls[0]}", "--streamrate", "20",
             f"--out=udp:127.0.0.1:{port}", f"--state-basedir={tmp_path}",
             "--default-modules=link", "--daemon"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            cwd=tmp_path, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            with CameraFollowProcess(f"udpin:127.0.0.1:{port}", "--status-interval", "1",
                                     world="landmarks", camera_size=SIZE) as camera:
                status = camera.wait_status(
                    lambda s: s["pose_rate_hz"].get("LOCAL_POSITION_NED", 0) > 0
                    and s["pose_rate_hz"].get("ATTITUDE", 0) > 0, 60.0)
                stamp, _ = snapshot(camera.camera_url)
                assert time.monotonic() - stamp < 1.0
                assert status["system_id"] == 1        # the vehicle, not MAVProxy
        finally:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
