"""The onboard programs' options (`homing-onboard` and its record, replay, install-service,
--check): the link and camera options, the flight's options, and their checked values.

    add_source_arguments(parser)              # --mavlink ..., --camera, --calib, ...
    config = controller_config(args)          # UsageError naming the flag

Every conversion raises `homing.deploy.formats.cli.UsageError` naming the flag, so that the
command line layer prints it as one line with exit code 2.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from homing.deploy.controller import ControllerConfig
from homing.deploy.conventions import DEFAULT_STEP_M
from homing.deploy.decisions import ArrivalTest
from homing.deploy.formats.calib import calibration_hash
from homing.deploy.formats.cli import UsageError
from homing.deploy.formats.view_memory import ViewMemory, ViewMemoryError, load_view_memory
from homing.deploy.lens import LensModel
from homing.deploy.refine import RefineConfig, ViewHoming
from homing.deploy.status import parse_address
from homing.firmware_bridge.args import add_link_arguments, link_config_from_args


def parse_pair(text: str, what: str) -> tuple[float, float]:
    """'N,E' -> (north_m, east_m)."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        a, b = float(parts[0]), float(parts[1])
    except ValueError:
        raise UsageError(f"{what}: expected two numbers N,E (metres), got {text!r}") from None
    if not all(map(lambda v: abs(v) < 1e6, (a, b))):
        raise UsageError(f"{what}: {text!r} is not a finite position in metres")
    return a, b


def add_source_arguments(p: argparse.ArgumentParser) -> None:
    """The bridge's link options (firmware_bridge.args) and the camera's."""
    add_link_arguments(p)
    g = p.add_argument_group("camera")
    g.add_argument("--camera", required=True, metavar="SRC",
                   help="0 or /dev/video0 (V4L2), a video file, an image folder or glob, "
                        "or a stream URL (http MJPEG, rtsp)")
    g.add_argument("--calib", required=True, type=Path, help="calib.yaml of the lens")
    g.add_argument("--camera-stall", type=float, default=2.0, metavar="S",
                   help="reopen the camera after S s without a frame (2)")
    g.add_argument("--camera-loop", action="store_true",
                   help="an image folder or video file: start again at the end (a bench "
                        "stand-in for a live camera); without it, the end is camera_lost")
    g.add_argument("--camera-fps", type=float, default=None, metavar="FPS",
                   help="an image folder or video file: deliver FPS frames a second (folder "
                        "15, video its own rate)")
    g.add_argument("--decode-reduce", default="auto", choices=("auto", "1", "2", "4", "8"),
                   help="decode JPEG frames at 1/N size when the calibration allows (auto)")


def add_flight_arguments(p: argparse.ArgumentParser) -> None:
    """Everything `homing-onboard` (homing, or --check) takes besides the link and camera."""
    p.add_argument("--model", required=True, type=Path, help="model.onnx (fp32 or int8)")
    p.add_argument("--log", type=Path, default=Path("homing.jsonl"),
                   help="flight log, one JSON line per step (homing.jsonl)")
    p.add_argument("--dry-run", action="store_true",
                   help="infer and log, but send no setpoint, mode change or arming")
    p.add_argument("--step-m", type=float, default=None,
                   help="a fixed homing step length (default 0.25 m; homing by view adapts "
                        "the step to the view's distance from home unless this is given)")
    p.add_argument("--method", choices=METHODS, default=None,
                   help="view: the network's bearing far from home, the stored views near "
                        "it and for arrival (needs --memory; the default with it); "
                        "perfect-memory: as view, but far out the best-matching stored "
                        "view's home direction instead of the network's (needs --memory); "
                        "network: the network's bearing and arrival test (the default "
                        "without --memory); paper: the paper's method, one gaze and fixed "
                        "0.25 m steps")
    p.add_argument("--memory", type=Path, default=None, metavar="NPZ",
                   help="the learning flight's views (homing-onboard memory FLIGHT --out "
                        "memory.npz), for --method view or perfect-memory")
    p.add_argument("--max-steps", type=int, default=200, help="stop after N steps (200)")
    p.add_argument("--on-arrival", choices=("loiter", "land"), default="loiter",
                   help="what to do at home (loiter)")
    p.add_argument("--takeoff", type=float, default=None, metavar="ALT",
                   help="set GUIDED, arm and take off to ALT m first (otherwise the pilot "
                        "does; homing never arms without this)")
    p.add_argument("--inbound", default=None, metavar="N,E",
                   help="first fly to this local NED home estimate (odometry), then home "
                        "visually")
    p.add_argument("--inbound-speed", type=float, default=1.0, metavar="M_S",
                   help="inbound speed (1 m/s)")
    p.add_argument("--min-confidence", type=float, default=0.3,
                   help="hold and look again below this |(x, y)| (0.3)")
    p.add_argument("--max-frame-age", type=float, default=0.5, metavar="S",
                   help="never use a frame older than S s (0.5)")
    p.add_argument("--camera-lost", type=float, default=10.0, metavar="S",
                   help="stop homing after S s without a usable frame (10)")
    p.add_argument("--settle-tol", type=float, default=0.05, metavar="M",
                   help="settled when within M m of the step's target (0.05)")
    p.add_argument("--settle-speed", type=float, default=0.05, metavar="M_S",
                   help="...and slower than M_S m/s (0.05)")
    p.add_argument("--step-origin-tol", type=float, default=0.1, metavar="M",
                   help="start the next step at the last target when the estimate is within "
                        "M m of it, else where the vehicle is (0.1)")
    p.add_argument("--settle-yaw", type=float, default=None, metavar="DEG",
                   help="...and within DEG of the step's yaw (default: the position alone; a "
                        "look may then come while the vehicle still turns)")
    p.add_argument("--settle-timeout", type=float, default=8.0, metavar="S",
                   help="look anyway after S s without settling (8)")
    p.add_argument("--arrival-window", type=int, default=6, metavar="K",
                   help="arrival test over the last K looks (6)")
    p.add_argument("--arrival-radius", type=float, default=0.5, metavar="M",
                   help="...that lie within M m of their centroid (0.5)")
    p.add_argument("--arrival-vector", type=float, default=0.3, metavar="V",
                   help="...and whose mean home vector (confidence-weighted) is at most V "
                        "long (0.3)")
    p.add_argument("--max-distance", type=float, default=15.0, metavar="M",
                   help="geofence radius around where homing starts (15 m)")
    p.add_argument("--threads", type=int, default=1, help="inference threads (1)")
    f = p.add_argument_group("field kit (docs/fieldkit.md)")
    f.add_argument("--check", action="store_true",
                   help="pre-flight check: camera, calibration + model, autopilot, disk; one "
                        "line each, exit 1 if any fails; flies nothing")
    f.add_argument("--check-timeout", type=float, default=5.0, metavar="S",
                   help="--check: wait at most S s for a frame and for the heartbeat (5)")
    f.add_argument("--min-free-mb", type=float, default=500.0, metavar="MB",
                   help="--check: free disk space needed for the log and frames (500)")
    f.add_argument("--status-http", default=None, metavar="[HOST:]PORT",
                   help="serve the live status page (JSON at /status.json, HTML at /) on "
                        "127.0.0.1:PORT, or on HOST:PORT (0.0.0.0: every interface)")
    f.add_argument("--status-rate", type=float, default=1.0, metavar="HZ",
                   help="NAMED_VALUE_FLOAT status to the GCS at HZ (1; 0: off)")
    f.add_argument("--gazes", type=int, default=1, metavar="K",
                   help="gaze rolls per look, averaged as vectors (1: the paper's single "
                        "gaze; K must divide 90, e.g. 9 = every 40 deg)")
    f.add_argument("--attitude-unwarp", action="store_true", default=False,
                   help="unwarp each look through maps compensated for the vehicle's roll and "
                        "pitch at the frame's capture time (ATTITUDE), the level view the "
                        "network learned (default: off; docs/onboard.md says when to use it)")
    f.add_argument("--no-attitude-unwarp", dest="attitude_unwarp", action="store_false",
                   default=argparse.SUPPRESS,
                   help="unwarp level, whatever the attitude (as before issue 17)")
    f.add_argument("--save-frames", type=Path, default=None, metavar="DIR",
                   help="save the raw frame of every look (PNG) here, named in its log "
                        "line (for homing-onboard replay and homing-eval flight)")


def controller_config(args: argparse.Namespace) -> ControllerConfig:
    """The controller's settings from add_flight_arguments' options; UsageError."""
    try:
        return ControllerConfig(
            step_m=DEFAULT_STEP_M if args.step_m is None else args.step_m,
            max_steps=args.max_steps, min_confidence=args.min_confidence,
            on_arrival=args.on_arrival, dry_run=args.dry_run, takeoff_alt_m=args.takeoff,
            inbound_ne=None if args.inbound is None else parse_pair(args.inbound, "--inbound"),
            inbound_speed_m_s=args.inbound_speed, max_frame_age_s=args.max_frame_age,
            camera_lost_s=args.camera_lost, settle_tol_m=args.settle_tol,
            settle_speed_m_s=args.settle_speed, settle_timeout_s=args.settle_timeout,
            settle_yaw_tol_deg=args.settle_yaw,
            step_origin_tol_m=args.step_origin_tol,
            arrival=ArrivalTest(window=args.arrival_window, radius_m=args.arrival_radius,
                                max_mean_vector=args.arrival_vector),
        )
    except UsageError:
        raise
    except ValueError as e:
        raise UsageError(str(e)) from None


PAPER: Final = "paper"
NETWORK: Final = "network"
VIEW: Final = "view"
PERFECT_MEMORY: Final = "perfect-memory"    # issue 19: the best match's direction far out
METHODS: Final = (VIEW, PERFECT_MEMORY, NETWORK, PAPER)
MEMORY_METHODS: Final = (VIEW, PERFECT_MEMORY)  # the methods that home with a view memory


@dataclass(frozen=True)
class Method:
    name: str                       # one of METHODS
    view: ViewHoming | None         # MEMORY_METHODS: the memory, its scale and the rules


def view_homing(memory: ViewMemory, method: str, adaptive_step: bool = True,
                config: RefineConfig | None = None) -> ViewHoming:
    """The rules of a method that homes with a view memory (MEMORY_METHODS)."""
    if method not in MEMORY_METHODS:
        raise ValueError(f"--method {method} does not home with a view memory")
    return ViewHoming.from_memory(memory, config, adaptive_step=adaptive_step,
                                  far_by_memory=method == PERFECT_MEMORY)


def homing_method(args: argparse.Namespace, lens: LensModel) -> Method:
    """--method and --memory, checked (the memory against the calibration); UsageError."""
    name = args.method or (VIEW if args.memory is not None else NETWORK)
    if name == PAPER:
        if args.gazes != 1 or args.step_m not in (None, DEFAULT_STEP_M):
            raise UsageError("--method paper: one gaze and 0.25 m steps (drop --gazes/--step-m)")
        return Method(name, None)
    if name not in MEMORY_METHODS:
        if args.memory is not None:
            raise UsageError(f"--memory is for --method view or perfect-memory, not --method "
                             f"{name}")
        return Method(name, None)
    if args.memory is None:
        raise UsageError(f"--method {name} needs --memory (homing-onboard memory FLIGHT --out "
                         "memory.npz)")
    try:
        memory = load_view_memory(args.memory)
        if memory.calibration_hash != calibration_hash(lens):
            raise UsageError(f"--memory {args.memory}: made with calibration "
                             f"{memory.calibration_hash[:12]}, not {args.calib}'s "
                             f"{calibration_hash(lens)[:12]}")
        return Method(name, view_homing(memory, name, adaptive_step=args.step_m is None))
    except ViewMemoryError as e:
        raise UsageError(str(e)) from None


def gazes(args: argparse.Namespace) -> int:
    """--gazes, checked against the multi-gaze looks the engine makes; UsageError."""
    from homing.deploy.engine import gaze_offsets_deg

    try:
        gaze_offsets_deg(args.gazes)
    except ValueError as e:
        raise UsageError(f"--gazes: {e}") from None
    return int(args.gazes)


def camera_playback(args: argparse.Namespace) -> tuple[float | None, bool]:
    """(--camera-fps or None, --camera-loop); UsageError naming the flag."""
    fps = getattr(args, "camera_fps", None)
    if fps is not None and not 0 < fps <= 1000:
        raise UsageError(f"--camera-fps must be in (0, 1000] frames a second, got {fps}")
    return fps, bool(getattr(args, "camera_loop", False))


def link_config(args: argparse.Namespace) -> Any:
    """The bridge's LinkConfig from the shared link options; UsageError naming the flag."""
    try:
        return link_config_from_args(args)
    except ValueError as e:
        raise UsageError(str(e)) from None


def status_options(args: argparse.Namespace) -> tuple[tuple[str, int] | None, float]:
    """(--status-http address or None, --status-rate in Hz); UsageError naming the flag."""
    try:
        address = parse_address(args.status_http) if args.status_http else None
    except ValueError as e:
        raise UsageError(str(e)) from None
    if not (0 <= args.status_rate <= 50):
        raise UsageError(f"--status-rate must be in [0, 50] Hz, got {args.status_rate}")
    return address, args.status_rate
