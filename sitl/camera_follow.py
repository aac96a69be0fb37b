"""`homing-sitl camera --follow URL`: the simulated camera alone, following any MAVLink vehicle.

    homing-sitl camera --follow tcp:127.0.0.1:5762 --world forest --seed 1 [--origin E,N]
                       --camera-port 5600 --camera-size 480 [--calib-out calib.yaml]

It listens to the vehicle at URL (tcp:HOST:PORT, udpin:HOST:PORT or udp:HOST:PORT, a serial
device: pymavlink's mavlink_connection) and renders the world through the lens at the
vehicle's pose at each frame's capture time (sitl/pose_follow.py: the simulator's truth where
the autopilot streams it, SIMSTATE / HIL_STATE_QUATERNION, else LOCAL_POSITION_NED + ATTITUDE).
The autopilot's EKF origin sits at `--origin` (world ENU metres; default the nest).

It never sends anything: a passive listener on the link. So it cannot ask for telemetry; the
autopilot or the ground station in front of it must already stream LOCAL_POSITION_NED and
ATTITUDE, fast enough (docs/sitl.md: ArduPilot's SRn_POSITION / SRn_EXTRA1, MAVProxy's
--streamrate, PX4's onboard link). Without a pose younger than --max-pose-age there is no
frame: the stream pauses, /snapshot.jpg answers 503, a line on stderr says why (at most every
2 s) and the status lines count it.

The camera stream is `homing-sitl run`'s (sitl/camera_server.py, with capture stamps). stdout:
    {"event": "ready", "camera_url": ..., "follow": URL, ...}     once serving
    {"event": "status", "frames": N, "refused": {...}, "pose_rate_hz": {...}, ...}
                                                                  every --status-interval s
SIGTERM or SIGINT stops it (exit 0); a bad option exits 2.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import signal
import statistics
import sys
import threading
import time
from collections import deque
from typing import Any, Final, TextIO

from homing.deploy.conventions import enu_from_ned
from homing.deploy.formats.calib import save_calibration
from homing.deploy.lens import LensError
from homing.sitl.camera_server import CameraServer, FrameUnavailable
from homing.sitl.conditions import load_conditions
from homing.sitl.pose_follow import FollowedPose, PoseTracker, PoseUnavailable
from homing.sitl.run import (
    MIN_CAMERA_HEIGHT_M,
    RunError,
    _load_world,
    _pair,
    add_camera_arguments,
)

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402  (after MAVLINK20: MAVLink 2 framing)

FRAME_WAIT_S: Final = 0.5        # a frame waits this long for a fresh pose, then gives up
LOG_EVERY_S: Final = 2.0         # at most one "no frame" line on stderr this often
LAG_WINDOW: Final = 600          # the lag figures of a status line are over these frames


def add_arguments(p: argparse.ArgumentParser) -> None:
    f = p.add_argument_group("the vehicle followed")
    f.add_argument("--follow", required=True, metavar="URL",
                   help="the vehicle's MAVLink: tcp:HOST:PORT, udpin:HOST:PORT (udp:) or a "
                        "serial device; listened to, never written to")
    f.add_argument("--origin", metavar="E,N",
                   help="where the autopilot's EKF origin is in the world, ENU metres "
                        "(default: the world's nest)")
    f.add_argument("--system-id", type=int, metavar="N",
                   help="follow this MAVLink system (default: the first autopilot heard)")
    f.add_argument("--max-pose-age", type=float, default=0.2, metavar="S",
                   help="no frame when the newest pose is older than this (default 0.2)")
    f.add_argument("--pose-delay", type=float, default=0.0, metavar="S",
                   help="stamp each frame this far in the past, so that its pose is "
                        "interpolated between two samples rather than held (default 0)")
    f.add_argument("--estimate-only", action="store_true",
                   help="render at the EKF's LOCAL_POSITION_NED + ATTITUDE even where the "
                        "simulator's truth (SIMSTATE, HIL_STATE_QUATERNION) is streamed")
    f.add_argument("--status-interval", type=float, default=5.0, metavar="S",
                   help="a status JSON line on stdout this often (default 5)")
    v = p.add_argument_group("world")
    v.add_argument("--world", default="forest",
                   help="forest, landmarks, landmarks_rotated, or a world.json (default forest)")
    v.add_argument("--seed", type=int, default=1, help="world seed")
    add_camera_arguments(p)


class FrameStats:
    """What the camera served and refused, for the status lines (thread-safe)."""

    def __init__(self, log: TextIO) -> None:
        self.log = log
        self.frames = 0
        self.refused: dict[str, int] = {"no_pose": 0, "stale": 0}
        self.refused_s = 0.0
        self.lags_s: deque[float] = deque(maxlen=LAG_WINDOW)
        self.source: str | None = None
        self._refusing = False
        self._logged_s = -LOG_EVERY_S
        self._lock = threading.Lock()

    def served(self, pose: FollowedPose) -> None:
        with self._lock:
            self.frames += 1
            self.lags_s.append(pose.lag_s)
            if pose.source != self.source:
                self._say(f"pose from {pose.source}")
                self.source = pose.source
            if self._refusing:
                self._say("frames again")
                self._refusing = False

    def refused_one(self, e: PoseUnavailable, waited_s: float) -> None:
        with self._lock:
            self.refused[e.reason] = self.refused.get(e.reason, 0) + 1
            self.refused_s += waited_s
            self._refusing = True
            now = time.monotonic()
            if now - self._logged_s >= LOG_EVERY_S:
                self._logged_s = now
                self._say(f"no frame: {e} ({sum(self.refused.values())} refused so far)")

    def _say(self, text: str) -> None:
        print(f"homing-sitl camera: {text}", file=self.log, flush=True)

    def status(self) -> dict[str, Any]:
        with self._lock:
            lags = sorted(self.lags_s)
            out: dict[str, Any] = {"frames": self.frames, "refused": dict(self.refused),
                                   "refused_s": round(self.refused_s, 2),
                                   "pose_source": self.source}
        if lags:
            out["pose_lag_ms"] = {
                "median": round(1e3 * statistics.median(lags), 1),
                "p95": round(1e3 * lags[min(len(lags) - 1, int(0.95 * len(lags)))], 1),
                "p99": round(1e3 * lags[min(len(lags) - 1, int(0.99 * len(lags)))], 1),
                "max": round(1e3 * lags[-1], 1), "frames": len(lags)}
        return out


class Follower:
    """The link thread: every message heard goes to the tracker."""

    def __init__(self, url: str, tracker: PoseTracker) -> None:
        self.url = url
        self.tracker = tracker
        try:
            self.master = mavutil.mavlink_connection(url, dialect="ardupilotmega",
                                                     autoreconnect=url.startswith("tcp:"))
        except (OSError, ValueError) as e:
            raise RunError(f"--follow {url}: {getattr(e, 'strerror', None) or e}") from None
        self.messages = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, name="follow-rx", daemon=True)

    def start(self) -> Follower:
        self._thread.start()
        return self

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.master.recv_match(blocking=True, timeout=0.2)
            except (OSError, ValueError):
                self._stop.wait(0.2)
                continue
            if msg is not None and msg.get_type() != "BAD_DATA":
                self.messages += 1
                self.tracker.observe(msg, time.monotonic())

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.master.close()


def make_frame_function(renderer: Any, tracker: PoseTracker, origin_enu_m: tuple[float, float],
                        terrain: Any, stats: FrameStats, *, max_pose_age_s: float,
                        pose_delay_s: float) -> Any:
    """The camera server's frame function: the world at the vehicle's pose at capture time."""
    from homing.sitl.render import CameraPose

    ground0 = float(terrain(*origin_enu_m))  # the EKF origin is on the ground where it booted
    count = itertools.count()  # seeds the conditions' noise; the time since start, the wind
    t0 = time.monotonic()

    def frame() -> tuple[Any, float]:
        t_start = time.monotonic()
        while True:
            t_capture = time.monotonic() - pose_delay_s
            try:
                pose = tracker.pose_at(t_capture, max_pose_age_s)
                break
            except PoseUnavailable as e:
                waited = time.monotonic() - t_start
                if waited >= FRAME_WAIT_S:
                    stats.refused_one(e, waited)
                    raise FrameUnavailable(str(e)) from None
                tracker.wait_for_sample(min(0.1, FRAME_WAIT_S - waited))
        d_east, d_north = enu_from_ned([pose.north_m, pose.east_m])
        east, north = origin_enu_m[0] + float(d_east), origin_enu_m[1] + float(d_north)
        height = max(MIN_CAMERA_HEIGHT_M, ground0 - pose.down_m - float(terrain(east, north)))
        image = renderer.raw(CameraPose(east, north, pose.yaw_rad, height),
                             frame_index=next(count), time_s=t_capture - t0)
        stats.served(pose)
        return image, t_capture

    return frame


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except (RunError, LensError, ValueError, OSError) as e:
        print(f"homing-sitl camera: {e}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    from homing.sitl.render import CameraPose, Renderer, default_lens

    if args.follow.startswith("udpout:"):
        raise RunError(f"--follow {args.follow}: a listener that never sends hears nothing on "
                       "udpout: (use udpin:HOST:PORT where the vehicle sends to)")
    if args.camera_size < 16:
        raise RunError(f"--camera-size {args.camera_size}: must be at least 16 px")
    for name in ("max_pose_age", "pose_delay", "status_interval"):
        value = getattr(args, name)
        if not value >= 0 or (name != "pose_delay" and value == 0):
            raise RunError(f"--{name.replace('_', '-')} {value}: must be a positive number")
    world = _load_world(args.world, args.seed)
    origin = _pair(args.origin, "--origin") if args.origin else tuple(world.nest_enu_m)
    lens = default_lens(args.camera_size)
    if args.calib_out:
        save_calibration(lens, args.calib_out,
                         extra={"source": "homing-sitl camera --follow (simulated)"})
    renderer = Renderer(world, lens, conditions=load_conditions(args.conditions))
    renderer.raw(CameraPose(*origin, 0.0))  # compiles the kernel (or loads it) before "ready"
    tracker = PoseTracker(args.system_id, use_truth=not args.estimate_only)
    stats = FrameStats(sys.stderr)
    frame = make_frame_function(renderer, tracker, origin, world.terrain_height_m,
                                stats, max_pose_age_s=args.max_pose_age,
                                pose_delay_s=args.pose_delay)

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    follower = Follower(args.follow, tracker).start()
    try:
        try:
            camera = CameraServer(frame, host=args.camera_host, port=args.camera_port,
                                  fps=args.camera_fps, jpeg_quality=args.jpeg_quality).start()
        except OSError as e:
            raise RunError(f"--camera-port {args.camera_port}: {e.strerror or e}") from None
        try:
            ready = {"event": "ready", "camera_url": camera.url, "mavlink": [args.follow],
                     "peer_urls": [], "truth": None, "calib": args.calib_out,
                     "pid": os.getpid(), "start_enu_m": list(origin), "follow": args.follow,
                     "max_pose_age_s": args.max_pose_age, "pose_delay_s": args.pose_delay}
            print(json.dumps(ready), flush=True)
            while not stop.wait(args.status_interval):
                print(json.dumps(_status(stats, tracker, follower)), flush=True)
            print(json.dumps(_status(stats, tracker, follower)), flush=True)
        finally:
            camera.stop()
    finally:
        follower.stop()
    return 0


def _status(stats: FrameStats, tracker: PoseTracker, follower: Follower) -> dict[str, Any]:
    return {"event": "status", "t_s": round(time.monotonic(), 3), **stats.status(),
            "pose_rate_hz": tracker.rates_hz(time.monotonic()),
            "messages": follower.messages, "system_id": tracker.system_id,
            "other_systems_ignored": tracker.ignored_other_systems}
