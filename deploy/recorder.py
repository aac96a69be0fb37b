"""`homing-onboard record`: a learning flight recorded on the vehicle.

Raw frames with their capture times, each with the telemetry pose at that time (position and
yaw interpolated between the autopilot's messages, which arrive at 20 Hz against a camera's
15-30), written through `FlightWriter`: append-only and crash-safe, so a SIGKILL loses at most
the frame being written and `homing-train` reads the flight up to its last complete record.
The recorder only listens: it sends no command to the vehicle.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

from homing.deploy.camera import CameraError, EndOfSource, StaleFrameError
from homing.deploy.formats.calib import CalibrationError, load_calibration
from homing.deploy.formats.cli import ExitCode, UsageError, stop_on_signals
from homing.deploy.formats.learning_flight import FlightError, FlightMeta, FlightPose, FlightWriter
from homing.deploy.options import add_source_arguments, link_config, parse_pair
from homing.deploy.pose_series import MAX_GAP_S, Sample, far_enough, interpolate
from homing.deploy.session import camera_for, connect, link_clock

if TYPE_CHECKING:
    from homing.firmware_bridge import LinkClock

PROG = "homing-onboard record"
DESCRIPTION = "Record a learning flight (frames + poses) in the folder format homing-train reads."

POSE_SOURCE = "ekf"   # LOCAL_POSITION_NED + ATTITUDE, interpolated to the capture time


class PoseHistory:
    """Position and yaw samples from the bridge's telemetry, each at the time the autopilot's
    message arrived (its `*_t_s`), kept for the last `keep_s` seconds. A thread polls the
    telemetry snapshot faster than the messages come. `clock`: the clock of those times (the
    link clock's now)."""

    def __init__(self, vehicle: Any, keep_s: float = 10.0, poll_s: float = 0.005,
                 max_gap_s: float = MAX_GAP_S, clock: LinkClock | None = None) -> None:
        self.vehicle = vehicle
        self._link_clock = clock
        self.keep_s = keep_s
        self.poll_s = poll_s
        self.max_gap_s = max_gap_s
        self.positions: deque[Sample] = deque()
        self.yaws: deque[Sample] = deque()
        self.last_tel: Any = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pose-history", daemon=True)

    def clock(self) -> float:
        """The clock of the samples' times: the link clock (or the host's, without one)."""
        return self._link_clock.now() if self._link_clock is not None else time.monotonic()

    def to_host(self, t_s: float) -> float:
        """A sample time on the host's time.monotonic()."""
        return self._link_clock.to_wall(t_s) if self._link_clock is not None else t_s

    def start(self) -> PoseHistory:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def add(self, tel: Any) -> None:
        with self._lock:
            self.last_tel = tel
            if tel.position_t_s is not None and tel.north_m is not None and (
                    not self.positions or tel.position_t_s > self.positions[-1].t_s):
                self.positions.append(Sample(tel.position_t_s,
                                             (tel.north_m, tel.east_m, tel.down_m)))
            if tel.attitude_t_s is not None and tel.yaw_rad is not None and (
                    not self.yaws or tel.attitude_t_s > self.yaws[-1].t_s):
                self.yaws.append(Sample(tel.attitude_t_s, (tel.yaw_rad,)))
            horizon = tel.t_s - self.keep_s
            for series in (self.positions, self.yaws):
                while series and series[0].t_s < horizon:
                    series.popleft()

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            self.add(self.vehicle.telemetry())

    def pose_at(self, t_s: float) -> FlightPose | None:
        with self._lock:
            pos = interpolate(list(self.positions), t_s, self.max_gap_s)
            yaw = interpolate(list(self.yaws), t_s, self.max_gap_s, angle_index=0)
        if pos is None or yaw is None:
            return None
        return FlightPose(t_s, pos[0], pos[1], pos[2], yaw[0], POSE_SOURCE)

    def wait_pose(self, t_s: float, timeout_s: float) -> FlightPose | None:
        """The pose at `t_s`, waiting for the message after it to arrive."""
        deadline = self.clock() + timeout_s
        while True:
            pose = self.pose_at(t_s)
            if pose is not None or self.clock() >= deadline:
                return pose
            time.sleep(self.poll_s)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_source_arguments(p)
    p.add_argument("--out", required=True, type=Path, help="new learning-flight folder")
    p.add_argument("--min-spacing-m", type=float, default=0.0,
                   help="keep a frame only this far from the last kept one (0: every frame)")
    p.add_argument("--nest", default=None, metavar="N,E",
                   help="the nest in local NED metres (default: where recording starts)")
    p.add_argument("--max-frames", type=int, default=0, help="stop after N frames (0: none)")
    p.add_argument("--color", action="store_true", help="keep BGR frames (default gray)")
    p.add_argument("--learn", type=Path, default=None, metavar="MODEL.onnx",
                   help="train the network on the views while recording (a low-priority "
                        "thread) and write MODEL.onnx and MODEL.summary.json after the "
                        "recording ends (deploy/online_learning.py)")
    p.add_argument("--learn-int8", action="store_true", help="an int8 model (with --learn)")
    p.add_argument("--learn-seed", type=int, default=0, help="weights and replay order (0)")
    p.add_argument("--learn-max-views", type=int, default=150, metavar="N",
                   help="views the learner keeps at most (150: 270 MB)")


def check_learn_args(args: argparse.Namespace) -> None:
    if args.learn is None:
        if args.learn_int8:
            raise UsageError("--learn-int8 needs --learn MODEL.onnx")
        return
    if args.learn_max_views < 1:
        raise UsageError(f"--learn-max-views must be >= 1, got {args.learn_max_views}")
    if args.learn.is_dir():
        raise UsageError(f"--learn {args.learn}: is a folder; it names the model file")
    if args.learn.resolve().is_relative_to(args.out.resolve()):
        raise UsageError(f"--learn {args.learn}: inside the flight folder {args.out}")
    if not args.learn.parent.is_dir():
        raise UsageError(f"--learn {args.learn}: no folder {args.learn.parent}")


def start_learner(args: argparse.Namespace, lens: Any, nest: tuple[float, float]) -> Any:
    """The online learner's thread (None without --learn)."""
    if args.learn is None:
        return None
    import math

    from homing.deploy.online_learning import (
        LearnerThread,
        OnlineConfig,
        OnlineLearner,
    )
    from homing.deploy.unwarp import Unwarper

    config = OnlineConfig(max_views=args.learn_max_views, seed=args.learn_seed)
    learner = OnlineLearner(nest, math.radians(lens.yaw_offset_deg), config)
    return LearnerThread(learner, Unwarper(lens), lens, args.learn, args.learn_int8,
                         PROG).start()


def run(args: argparse.Namespace) -> int:
    args.decode_reduce = "1"   # record full-size raw frames
    try:
        link_config(args)
        check_learn_args(args)
        if args.min_spacing_m < 0:
            raise UsageError(f"--min-spacing-m must be >= 0, got {args.min_spacing_m}")
        nest = None if args.nest is None else parse_pair(args.nest, "--nest")
        lens = load_calibration(args.calib)
        if args.out.exists() and any(args.out.iterdir()):
            raise UsageError(f"--out: {args.out} exists and is not empty (a flight is never "
                             "appended to or overwritten)")
        clock = link_clock()    # frames and poses on the autopilot's time
        camera, _ = camera_for(args, lens, gray=not args.color, clock=clock)
    except CalibrationError as e:
        raise UsageError(str(e)) from None
    learner: list[Any] = []
    with stop_on_signals() as stop:
        with camera:
            try:
                vehicle = connect(args, clock=clock)
            except Exception as e:
                print(f"{PROG}: cannot connect to {args.mavlink}: {e}", file=sys.stderr)
                return ExitCode.ERROR
            history = PoseHistory(vehicle, clock=clock).start()
            try:
                code = _record(args, lens, nest, camera, history, vehicle, stop, learner)
            finally:
                history.close()
                vehicle.close()
        # the flight is closed, the camera and the link released: the learner's turn
        return finish_learning(args, learner[0], code) if learner else code


def _record(args: argparse.Namespace, lens: Any, nest: tuple[float, float] | None,
            camera: Any, history: PoseHistory, vehicle: Any, stop: threading.Event,
            learner_out: list[Any]) -> int:
    """Record until the source ends or a signal; with --learn the learner's thread is started
    and put in `learner_out` (the caller finishes it once the camera is released)."""
    start = None
    while start is None and not stop.is_set():
        start = history.pose_at(history.clock() - 0.1)
        stop.wait(0.05)
    if start is None:
        return ExitCode.OK
    tel = history.last_tel
    meta = FlightMeta(lens=lens, nest_ned_m=nest or (start.north_m, start.east_m),
                      camera={"source": args.camera, "gray": not args.color},
                      vehicle={"autopilot": tel.autopilot, "system_id": tel.system_id,
                               "mavlink": args.mavlink},
                      notes="recorded by homing-onboard record")
    try:
        writer = FlightWriter(args.out, meta)
    except (FlightError, OSError) as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return ExitCode.USAGE
    learner = start_learner(args, lens, meta.nest_ned_m)
    if learner is not None:
        learner_out.append(learner)
    return _record_frames(args, camera, history, writer, stop, learner)


def finish_learning(args: argparse.Namespace, learner: Any, code: int) -> int:
    """After the flight is closed and complete: the learner tops up and writes the model."""
    print(f"{PROG}: learning: topping up and writing {args.learn}", file=sys.stderr)
    summary = learner.finish()
    if summary is None:
        return ExitCode.ERROR if code == ExitCode.OK else code
    print(f"{PROG}: {args.learn}: {summary['views_kept']} views, "
          f"{summary['steps_in_flight']} steps in flight + {summary['steps_after_landing']} "
          f"after, train error {summary['train_error_deg_mean']:.2f} deg, "
          f"{summary['landing_to_model_s']:.1f} s from the end of the recording",
          file=sys.stderr)
    return code


def _record_frames(args: argparse.Namespace, camera: Any, history: PoseHistory,
                   writer: FlightWriter, stop: threading.Event, learner: Any) -> int:
    kept = skipped = stale = 0
    last_t: float | None = None
    last_host_t = -math.inf
    last_kept: FlightPose | None = None
    with writer:
        while not stop.is_set() and not (args.max_frames and kept >= args.max_frames):
            try:
                frame = camera.read_latest(1.0, newer_than_s=last_t, timeout_s=0.5)
            except EndOfSource:
                break
            except StaleFrameError:
                stale += 1
                continue
            except CameraError as e:
                print(f"{PROG}: {e}", file=sys.stderr)
                continue
            last_t = frame.t_capture_s
            pose = history.wait_pose(frame.t_capture_s, timeout_s=0.5)
            if pose is None or not far_enough(pose, last_kept, args.min_spacing_m):
                skipped += 1
                continue
            # poses.csv on the host's clock (as the mission's waypoint times): the link
            # clock is this process's own
            last_host_t = max(last_host_t, history.to_host(pose.t_s))
            pose = dataclasses.replace(pose, t_s=last_host_t)
            try:
                writer.append(frame.image, pose)
            except FlightError as e:  # e.g. the camera's size is not the calibration's
                print(f"{PROG}: {e}", file=sys.stderr)
                return ExitCode.USAGE
            if learner is not None:  # never waits: a busy learner drops the frame
                learner.offer(frame.image, pose, kept)
            last_kept = pose
            kept += 1
    print(f"{PROG}: {kept} frames in {args.out} ({skipped} skipped, "
          f"{stale} stale waits)", file=sys.stderr)
    return ExitCode.OK
