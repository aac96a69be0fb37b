"""`homing-sitl mission`: one whole mission in SITL, every part in its own process.

    homing-sitl mission --world forest --seed 1 --pattern spiral --out mission/
        [--outbound-m 50] [--preset paper|fast] [--int8|--fp32] [--max-steps 100] ...

Stages (docs/mission.md):
1. learning flight: the SITL vehicle (`homing-sitl run`, no drift: the learning flight's poses
   are the labels) flies the pattern in GUIDED, driven over MAVLink by a ground-station script
   (gcs_driver.py), first hovering over the nest until `homing-onboard record` has recorded
   the view there, then through the pattern's points, while the recorder records frames and
   telemetry poses; the frame nearest each point is kept as its view (the paper's 99 + 1
   locations; the nest's is taken from the hover).
2. `homing-train` (paper preset by default) and `homing-export` (int8 by default); with
   `--method view` (default) `homing-onboard memory` keeps the views as train/memory.npz.
3. outbound and inbound: a new SITL session at the nest with odometry drift (the paper's
   1.5 m * N(0, 1) per axis by default); fly `--outbound-m` in a seeded random direction and
   back by odometry, stopping where the estimate says the learning area's edge is
   (`--inbound-stop edge`, default) or home (`--inbound-stop home`).
4. visual homing: `homing-onboard --method view --memory train/memory.npz` (or `--method
   network|paper`) against the vehicle and its camera stream.
5. outcome from the SITL's truth file: success when the true position comes within 0.25 m of
   the nest; steps, final distance, path length, time -> summary.json and trajectory.png.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.formats.calib import calibration_hash, load_calibration
from homing.deploy.formats.homing_log import read_log
from homing.deploy.formats.learning_flight import (
    FlightError,
    FlightMeta,
    FlightPose,
    FlightWriter,
    read_flight,
)
from homing.deploy.formats.truth import TruthRecord, read_truth
from homing.sitl.conditions import CONDITIONS_HELP, add_conditions_argument, conditions_spec
from homing.sitl.gcs_driver import GcsDriver, GcsError, NedTarget
from homing.sitl.mission_external import relay_url, start_external
from homing.sitl.mission_tools import ToolError, ToolProcess, run_tool
from homing.sitl.patterns import grid_offsets, spiral_offsets
from homing.sitl.process import SitlError, SitlProcess
from homing.sitl.world import KINDS, World, build_world

PROG: Final = "homing-sitl mission"
ALTITUDE_M: Final = 1.89            # the paper's camera height
SUCCESS_RADIUS_M: Final = 0.25      # issue 9: home = the true position within 0.25 m of the nest
EDGE_M: Final = 5.0                 # the learning area's edge: half the 10 x 10 m grid
WAYPOINT_TOL_M: Final = 0.05        # hover this close to a learning point before moving on
VIEW_TOL_M: Final = 0.10            # a training view must be this close to its point
NEST_VIEW_WAIT_S: Final = 120.0     # wait at most this long for the recorder's frames
# homing-onboard's --method choices (deploy.options.METHODS; a test pins the two together)
METHODS: Final = ("view", "perfect-memory", "network", "paper")
MEMORY_METHODS: Final = ("view", "perfect-memory")   # ... that home with a view memory
STAGES: Final = ("learning flight", "train + export", "outbound + inbound", "visual homing",
                 "outcome")


class StageError(RuntimeError):
    """A stage failed; the message says which stage and why."""

    def __init__(self, stage: str, reason: str) -> None:
        super().__init__(f"stage '{stage}' failed: {reason}")
        self.stage = stage
        self.reason = reason


@dataclass(frozen=True)
class MissionConfig:
    out: Path
    world: str = "forest"
    seed: int = 1
    pattern: str = "spiral"
    outbound_m: float = 50.0
    direction_deg: float | None = None     # None: drawn from the seed
    inbound_stop: str = "edge"             # "edge" or "home"
    edge_m: float = EDGE_M
    drift: str = "paper"
    preset: str = "paper"
    int8: bool = True
    train_seed: int = 0
    learn_onboard: bool = False            # train with homing-onboard learn (no torch)
    learn_online: bool = False             # train while recording (homing-onboard record --learn)
    max_steps: int = 100
    camera_size: int = 480
    camera_fps: float = 15.0
    altitude_m: float = ALTITUDE_M
    keep_recording: bool = False
    learning_speed_mps: float = 0.8        # 0: hover at each point (a summary.json key)
    learning_conditions: str = "clear"     # a preset or a file (sitl/conditions.py)
    homing_conditions: str = "clear"
    quiet: bool = False
    onboard_args: tuple[str, ...] = ()     # passed through to homing-onboard
    # homing-onboard --method. view: the learning flight's views as a memory (train/memory.npz),
    # which needs a view at the nest; the flight has one, recorded while hovering over the nest
    # before the pattern (hover_for_nest_view). network and paper need no memory.
    method: str = "view"
    autopilot: str | None = None           # an external autopilot's udpin: URL (no stub)
    pattern_points: int | None = None      # fly only the pattern's first N points
    speedup: float = 1.0                   # homing-sitl run --speedup (docs/sitl.md)

    def __post_init__(self) -> None:
        checks = [
            (self.method in METHODS, f"--method {self.method!r}: one of {', '.join(METHODS)}"),
            (self.pattern in ("spiral", "grid"), f"--pattern {self.pattern!r}: spiral or grid"),
            (self.outbound_m >= 0 and math.isfinite(self.outbound_m),
             f"--outbound-m {self.outbound_m}: must be >= 0"),
            (self.inbound_stop in ("edge", "home"),
             f"--inbound-stop {self.inbound_stop!r}: edge or home"),
            (self.edge_m >= 0 and math.isfinite(self.edge_m),
             f"--edge-m {self.edge_m}: must be >= 0"),
            (self.preset in ("paper", "fast"), f"--preset {self.preset!r}: paper or fast"),
            (not (self.learn_online and self.learn_onboard),
             "--learn-online and --learn-onboard: choose one"),
            (self.max_steps >= 1, f"--max-steps {self.max_steps}: must be >= 1"),
            (self.camera_size >= 64, f"--camera-size {self.camera_size}: must be >= 64 px"),
            (self.camera_fps > 0, f"--camera-fps {self.camera_fps}: must be > 0"),
            (0.3 <= self.altitude_m <= 20, f"--altitude {self.altitude_m}: 0.3 to 20 m"),
            (0 <= self.learning_speed_mps <= 3,
             f"--learning-speed {self.learning_speed_mps}: 0 (hover) to 3 m/s"),
            (math.isfinite(self.speedup) and 0 < self.speedup <= 100,
             f"--speedup {self.speedup}: must be > 0 and at most 100"),
            (self.autopilot is None or self.speedup == 1.0,
             "--speedup with --autopilot: the external autopilot keeps its own clock"),
        ]
        if self.pattern_points is not None:
            checks.append((self.pattern_points >= 3,
                           f"--pattern-points {self.pattern_points}: must be >= 3"))
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        if self.autopilot is not None:
            relay_url(self.autopilot)   # a ValueError saying which URLs serve

    def direction_rad(self) -> float:
        """The outbound direction, NED yaw (seeded, so a mission is repeatable)."""
        if self.direction_deg is not None:
            return float(cv.wrap_angle(math.radians(self.direction_deg)))
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x0B7B0]))
        return float(cv.wrap_angle(rng.uniform(-math.pi, math.pi)))


# --- progress -------------------------------------------------------------------------------


class Progress:
    """One line per event on stderr, prefixed with the stage."""

    def __init__(self, prog: str = PROG, quiet: bool = False) -> None:
        self.prog, self.quiet = prog, quiet
        self.t0 = time.monotonic()
        self.stage = ""

    def __call__(self, text: str) -> None:
        if not self.quiet:
            where = f" [{self.stage}]" if self.stage else ""
            print(f"{self.prog}{where} {time.monotonic() - self.t0:6.0f} s: {text}",
                  file=sys.stderr, flush=True)

    @contextmanager
    def stage_of(self, name: str, times: dict[str, float]) -> Iterator[None]:
        """Time a stage; any failure inside becomes a StageError naming it."""
        self.stage = f"{STAGES.index(name) + 1}/{len(STAGES)} {name}" if name in STAGES else name
        t = time.monotonic()
        self("start")
        try:
            yield
        except StageError:
            raise
        except (GcsError, ToolError, SitlError, OSError, ValueError) as e:
            raise StageError(name, str(e)) from e
        finally:
            times[name] = round(time.monotonic() - t, 1)
        self(f"done in {times[name]:.0f} s")
        self.stage = ""


# --- files ----------------------------------------------------------------------------------


def write_json(path: Path, doc: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, default=_json_default) + "\n", encoding="utf-8")
    tmp.replace(path)


def _json_default(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


# --- the simulator process ----------------------------------------------------------------


@contextmanager
def start_sitl(folder: Path, cfg: MissionConfig, *, drift: str, start_enu_m: tuple[float, float]
            | None = None, yaw_deg: float = 0.0, world_file: Path | None = None,
            peers: int = 2, conditions: str = "clear") -> Iterator[SitlProcess]:
    """`homing-sitl run` with MAVLink peers (ground station, onboard tool, ...), the truth
    file and the calibration in `folder`, its camera under `conditions`; its stderr is kept
    in folder/sitl.log."""
    folder.mkdir(parents=True, exist_ok=True)
    sitl = SitlProcess("--truth", str(folder / "truth.jsonl"), "--calib-out",
                       str(folder / "calib.yaml"), "--drift", drift,
                       *(["--conditions", conditions] if conditions != "clear" else []),
                       *(["--speedup", f"{cfg.speedup:g}"] if cfg.speedup != 1.0 else []),
                       world=str(world_file) if world_file else cfg.world, seed=cfg.seed,
                       start=start_enu_m, yaw_deg=yaw_deg, peers=peers,
                       camera_size=cfg.camera_size, camera_fps=cfg.camera_fps, truth=False,
                       calib=False, ready_timeout_s=240.0)
    try:
        with sitl:
            yield sitl
    finally:
        (folder / "sitl.log").write_text(sitl.stderr, encoding="utf-8")


STUB_TRUTH: Final = {"source": "homing-sitl run --truth",
                     "note": "the simulated vehicle's true pose (the stub's own)"}


@contextmanager
def start_vehicle(folder: Path, cfg: MissionConfig, world: World, *, drift: str,
                  conditions: str) -> Iterator[Any]:
    """The vehicle of a stage: a `homing-sitl run` started here, or with `--autopilot` the
    external autopilot (never rebooted, its drift its own) with a follow camera. Either has
    `.peer_urls` (ground station, onboard tool), `.camera_url`, `.truth_path`, and
    folder/calib.yaml and folder/truth.jsonl."""
    if cfg.autopilot is None:
        with start_sitl(folder, cfg, drift=drift, conditions=conditions) as sitl:
            yield sitl
        return
    nest = (float(world.nest_enu_m[0]), float(world.nest_enu_m[1]))
    with start_external(cfg.autopilot, folder, world=cfg.world, seed=cfg.seed,
                        origin_enu_m=nest, camera_size=cfg.camera_size,
                        camera_fps=cfg.camera_fps, conditions=conditions) as vehicle:
        yield vehicle


def truth_info(vehicle: Any) -> dict[str, Any]:
    """Where a stage's truth.jsonl came from (the summary says it)."""
    info = getattr(vehicle, "truth_info", None)
    return info() if info is not None else dict(STUB_TRUTH)


# --- stage 1: the learning flight -----------------------------------------------------------


def pattern_offsets_ne(pattern: str, points: int | None = None) -> NDArray[np.float64]:
    """The learning points, (north, east) metres from the nest (sitl/patterns.py); the
    first `points` of them when given (a short flight, for tests)."""
    offsets = spiral_offsets() if pattern == "spiral" else grid_offsets()
    return offsets if points is None else offsets[:points]


@dataclass(frozen=True)
class Waypoint:
    north_m: float
    east_m: float
    t_arrived_s: float     # host monotonic: settled at the point
    t_left_s: float        # the next setpoint was sent


def fly_learning_pattern(gcs: GcsDriver, offsets_ne: NDArray[np.float64], altitude_m: float,
                         dwell_s: float, say: Callable[[str], None]) -> list[Waypoint]:
    """Hover at each point (yaw north), long enough for the camera to deliver a settled
    frame (`dwell_s` on the wall: the caller divides simulated seconds by the speedup);
    returns when the vehicle arrived and left each point."""
    visited = []
    t0 = time.monotonic()
    for i, (north, east) in enumerate(offsets_ne):
        target = NedTarget(float(north), float(east), -altitude_m, 0.0)
        gcs.wait_arrived(target, WAYPOINT_TOL_M, timeout_s=30.0)
        t_arrived = time.monotonic()
        time.sleep(dwell_s)
        visited.append(Waypoint(float(north), float(east), t_arrived, time.monotonic()))
        if (i + 1) % 10 == 0 or i + 1 == len(offsets_ne):
            say(f"point {i + 1}/{len(offsets_ne)} ({time.monotonic() - t0:.0f} s)")
    return visited


def _path_speed_m_s(distance_from_nest_m: float, cruise_m_s: float) -> float:
    """Slow near the nest, where the pattern's points are dense and its turns tight: the
    vehicle lags its carrot by about speed * 0.45 s and cuts a turn of radius r by about
    lag^2 / 2r, which stays under 3 cm this way."""
    return float(np.clip(0.3 * distance_from_nest_m + 0.1, 0.15, cruise_m_s))


def fly_learning_path(gcs: GcsDriver, offsets_ne: NDArray[np.float64], altitude_m: float,
                      cruise_m_s: float, say: Callable[[str], None],
                      lookahead_m: float = 0.6, rate_hz: float = 10.0,
                      speedup: float = 1.0) -> list[Waypoint]:
    """Fly through the points without stopping (yaw north): a carrot moves along the
    polyline at the local speed, never more than `lookahead_m` ahead of the vehicle. Each
    point's window is when the vehicle was closest to it (for the view selection). Speeds,
    the rate and the window are per simulated second: `speedup` times the wall's."""
    pts = np.asarray(offsets_ne, dtype=np.float64)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])

    def at(s: float) -> NDArray[np.float64]:
        i = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1))
        f = 0.0 if seg[i] == 0 else (s - cum[i]) / seg[i]
        return pts[i] + np.clip(f, 0.0, 1.0) * (pts[i + 1] - pts[i])

    gcs.wait_arrived(NedTarget(*pts[0], -altitude_m, 0.0), WAYPOINT_TOL_M, timeout_s=30.0)
    best = [(math.inf, 0.0)] * len(pts)   # (distance, time) of the closest approach
    carrot = 0.0
    t0 = last = time.monotonic()
    next_report = 10
    while True:
        view = gcs.wait_view(2.0)
        here = np.array([view.north_m, view.east_m])
        now = time.monotonic()
        d_pts = np.hypot(*(pts - here).T)
        for k in np.flatnonzero(d_pts < 0.3):
            if d_pts[k] < best[k][0]:
                best[k] = (float(d_pts[k]), now)
        speed = _path_speed_m_s(float(np.hypot(*at(carrot))), cruise_m_s)
        ahead = float(np.hypot(*(at(carrot) - here)))
        if ahead < lookahead_m:
            carrot = min(total, carrot + speed * speedup * (now - last))
        last = now
        target = at(carrot)
        gcs.goto(NedTarget(float(target[0]), float(target[1]), -altitude_m, 0.0))
        done = int(np.searchsorted(cum, carrot, side="right"))
        if done >= next_report:
            say(f"point {min(done, len(pts))}/{len(pts)} ({now - t0:.0f} s)")
            next_report += 10
        if carrot >= total and ahead < WAYPOINT_TOL_M:
            break
        time.sleep(1.0 / (rate_hz * speedup))
    gcs.wait_arrived(NedTarget(*pts[-1], -altitude_m, 0.0), WAYPOINT_TOL_M, timeout_s=30.0)
    window_s = 0.5 / speedup
    return [Waypoint(float(n), float(e), t - window_s, t + window_s)
            for (n, e), (_, t) in zip(pts, best, strict=True)]


def recorded_poses(recorded: Path) -> tuple[FlightPose, ...]:
    """The poses `homing-onboard record` has written so far; none while it is starting (no
    folder, meta.json or header yet)."""
    try:
        return read_flight(recorded).poses
    except FlightError:
        return ()


def nest_frame_time(poses: Sequence[FlightPose], altitude_m: float,
                    tol_m: float = WAYPOINT_TOL_M) -> float | None:
    """The capture time of the first pose within `tol_m` (3-D) of the nest at flight altitude
    (None: none)."""
    return next((p.t_s for p in poses if math.dist((p.north_m, p.east_m, p.down_m),
                                                   (0.0, 0.0, -altitude_m)) <= tol_m), None)


def wait_recorded(recorder: ToolProcess, recorded: Path,
                  found: Callable[[Sequence[FlightPose]], float | None], what: str,
                  timeout_s: float = NEST_VIEW_WAIT_S, tick: Callable[[], None] = lambda: None
                  ) -> float:
    """Until the recorder has written a frame that `found` accepts (its capture time);
    `tick` runs while waiting."""
    t0 = time.monotonic()
    while (t := found(recorded_poses(recorded))) is None:
        if recorder.poll() is not None:
            raise ToolError(f"homing-onboard record stopped early: {recorder.tail()}")
        if time.monotonic() > t0 + timeout_s:
            raise ToolError(f"homing-onboard record wrote no {what} within {timeout_s:g} s "
                            f"({recorder.tail()})")
        tick()
        time.sleep(0.2)
    return t


def hover_for_nest_view(gcs: GcsDriver, recorder: ToolProcess, recorded: Path,
                        altitude_m: float, dwell_s: float = 1.0) -> Waypoint:
    """Hover over the nest (yaw north) until `homing-onboard record` has kept a frame there at
    flight altitude, and at least `dwell_s` after settling: the view at the nest that homing by
    view needs. Call it with the recorder already recording (`wait_recorded` before the
    takeoff): it keeps a frame per --min-spacing-m of motion, so its last one is within that
    of where the vehicle settled. The nest's window for the view selection: from the first
    frame within WAYPOINT_TOL_M of the nest (or the arrival) to the end of the hover.
    `dwell_s` on the wall (the caller divides simulated seconds by the speedup)."""
    target = NedTarget(0.0, 0.0, -altitude_m, 0.0)
    gcs.wait_arrived(target, WAYPOINT_TOL_M, timeout_s=30.0)
    t_arrived = time.monotonic()
    # the setpoint re-sent while waiting: a lost UDP datagram must not let the vehicle wander
    t_frame = wait_recorded(recorder, recorded, lambda poses: nest_frame_time(poses, altitude_m),
                            "frame at the nest", tick=lambda: gcs.goto(target))
    time.sleep(max(0.0, t_arrived + dwell_s - time.monotonic()))
    return Waypoint(0.0, 0.0, min(t_arrived, t_frame), time.monotonic())


def with_nest_view(waypoints: list[Waypoint], nest: Waypoint) -> list[Waypoint]:
    """The learning points with the nest's window from the hover over it before the pattern
    (`hover_for_nest_view`); a pattern without the nest (the grid's first N points) gets the
    nest first."""
    at_nest = [w.north_m == 0.0 and w.east_m == 0.0 for w in waypoints]
    if not any(at_nest):
        return [nest, *waypoints]
    return [nest if here else w for w, here in zip(waypoints, at_nest, strict=True)]


def _distances_m(ned: NDArray[np.float64], north_m: float, east_m: float,
                 altitude_m: float | None) -> NDArray[np.float64]:
    """Distances of (N, 3) NED poses from a learning point; given the flight altitude, the
    height error counts too (a frame taken while climbing over the nest is not its view)."""
    dz = np.zeros(len(ned)) if altitude_m is None else ned[:, 2] + altitude_m
    return np.sqrt((ned[:, 0] - north_m) ** 2 + (ned[:, 1] - east_m) ** 2 + dz ** 2)


def select_views(recorded: Path, waypoints: list[Waypoint], out: Path, meta_extra: dict[str, Any],
                 world: World, nest_enu_m: tuple[float, float], altitude_m: float | None = None
                 ) -> dict[str, Any]:
    """The training flight: per learning point, the recorded frame nearest to it (preferring
    frames captured while hovering there), within VIEW_TOL_M (3-D when `altitude_m` is
    given); written as a flight folder."""
    flight = read_flight(recorded)
    if len(flight) == 0:
        raise ValueError(f"{recorded}: the recorder wrote no frames")
    times = np.array([p.t_s for p in flight.poses])
    ned = np.array([[p.north_m, p.east_m, p.down_m] for p in flight.poses], dtype=np.float64)
    chosen: list[int] = []
    missed = []
    for k, wp in enumerate(waypoints):
        d = _distances_m(ned, wp.north_m, wp.east_m, altitude_m)
        hovering = (times >= wp.t_arrived_s) & (times <= wp.t_left_s)
        pool = np.flatnonzero(hovering) if hovering.any() else np.arange(len(times))
        best = int(pool[np.argmin(d[pool])])
        if d[best] > VIEW_TOL_M:
            missed.append(k)
            continue
        if best not in chosen:
            chosen.append(best)
    if len(chosen) < max(3, len(waypoints) // 2):
        raise ValueError(f"only {len(chosen)} of {len(waypoints)} learning points have a "
                         f"recorded frame within {VIEW_TOL_M} m ({recorded})")
    meta = flight.meta
    new_meta = FlightMeta(lens=meta.lens, nest_ned_m=meta.nest_ned_m,
                          camera={**meta.camera, "selected_from": str(recorded)},
                          vehicle={**meta.vehicle, **meta_extra},
                          origin_enu_m=nest_enu_m, world=world.to_dict(),
                          notes="views at the learning points, selected from a flight "
                                "recorded by homing-onboard record in SITL")
    errors = []
    with FlightWriter(out, new_meta) as writer:
        for i in sorted(chosen):
            p = flight.poses[i]
            writer.append(flight.frame(i), FlightPose(p.t_s, p.north_m, p.east_m, p.down_m,
                                                      p.yaw_rad, p.source))
            errors.append(min(float(_distances_m(ned[i:i + 1], w.north_m, w.east_m,
                                                 altitude_m)[0]) for w in waypoints))
    nest_m = float(_distances_m(ned[sorted(chosen)], 0.0, 0.0, altitude_m).min())
    return {"recorded_frames": len(flight), "views": len(chosen), "points": len(waypoints),
            "points_without_view": missed,
            "view_offset_m_max": round(float(max(errors)), 4),
            "view_offset_m_mean": round(float(np.mean(errors)), 4),
            "nest_view_m": round(nest_m, 4)}


def model_path(cfg: MissionConfig) -> Path:
    return cfg.out / "train" / ("model-int8.onnx" if cfg.int8 else "model.onnx")


def recorder_args(cfg: MissionConfig, mavlink: str, camera: str, folder: Path) -> list[Any]:
    """homing-onboard record's arguments; with --learn-online it also trains the model while
    recording (deploy/online_learning.py), into train/."""
    args: list[Any] = ["record", "--mavlink", mavlink, "--camera", camera,
                       "--calib", folder / "calib.yaml", "--out", folder / "recorded",
                       "--nest", "0,0", "--min-spacing-m", "0.03"]
    if cfg.learn_online:
        model_path(cfg).parent.mkdir(parents=True, exist_ok=True)
        args += ["--learn", model_path(cfg), "--learn-seed", cfg.train_seed,
                 *(["--learn-int8"] if cfg.int8 else [])]
    return args


def stage_learning(cfg: MissionConfig, world: World, say: Progress) -> dict[str, Any]:
    folder = cfg.out / "learning"
    if (folder / "flight" / "poses.csv").exists():
        say("reusing learning/flight (delete it to fly again)")
        return json.loads((folder / "learning.json").read_text())
    for stale in ("recorded", "flight"):
        shutil.rmtree(folder / stale, ignore_errors=True)
    offsets = pattern_offsets_ne(cfg.pattern, cfg.pattern_points)
    nest = tuple(float(v) for v in world.nest_enu_m)
    say(f"starting the vehicle at the nest {nest} ({cfg.world}, seed {cfg.seed})"
        if cfg.autopilot is None else
        f"the autopilot at {cfg.autopilot}, its EKF origin at the nest {nest}")
    with start_vehicle(folder, cfg, world, drift="none",
                       conditions=cfg.learning_conditions) as sitl:
        recorder = ToolProcess("homing-onboard", recorder_args(cfg, sitl.peer_urls[1],
                                                               sitl.camera_url, folder),
                               folder / "recorder.log")
        try:
            with GcsDriver.connect(sitl.peer_urls[0], timeout_s=30.0) as gcs:
                # the recorder is its own process: on a loaded machine it started recording
                # 1.5 m into the spiral; the nest's view needs it recording from the takeoff
                wait_recorded(recorder, folder / "recorded",
                              lambda poses: poses[0].t_s if poses else None, "first frame")
                say("recording; taking off")
                gcs.guided_takeoff(cfg.altitude_m)
                nest_wp = hover_for_nest_view(gcs, recorder, folder / "recorded",
                                              cfg.altitude_m,
                                              dwell_s=1.0 / cfg.speedup)
                say(f"the nest's view recorded ({nest_wp.t_left_s - nest_wp.t_arrived_s:.0f} s"
                    f" over the nest); flying the {cfg.pattern} ({len(offsets)} points)")
                t_start = time.monotonic()
                if cfg.learning_speed_mps > 0:
                    flown = fly_learning_path(gcs, offsets, cfg.altitude_m,
                                              cfg.learning_speed_mps, say,
                                              speedup=cfg.speedup)
                else:
                    flown = fly_learning_pattern(
                        gcs, offsets, cfg.altitude_m,
                        dwell_s=1.5 / cfg.camera_fps / cfg.speedup, say=say)
                t_end = time.monotonic()
                waypoints = with_nest_view(flown, nest_wp)
                gcs.goto(NedTarget(0.0, 0.0, -cfg.altitude_m, 0.0))
            if recorder.poll() is not None:
                raise ToolError(f"homing-onboard record stopped early: {recorder.tail()}")
        finally:
            # with --learn-online the recorder exits once the model is written
            code = recorder.stop(timeout_s=3600.0 if cfg.learn_online else 10.0)
        truth = truth_info(sitl)
        if code != 0:
            raise ToolError(f"homing-onboard record exited with {code}: {recorder.tail()}")
    write_json(folder / "waypoints.json", [asdict(w) for w in waypoints])
    say("selecting the views at the learning points")
    info = select_views(folder / "recorded", waypoints, folder / "flight",
                        {"pattern": cfg.pattern, "altitude_m": cfg.altitude_m,
                         "flown_in": (f"the autopilot at {cfg.autopilot}" if cfg.autopilot
                                      else "homing-sitl run") + " (GUIDED, homing-sitl mission)"},
                        world, nest, altitude_m=cfg.altitude_m)
    info.update(t_start_s=t_start, t_end_s=t_end, flight_time_s=round(t_end - t_start, 1),
                nest_hover_s=round(nest_wp.t_left_s - nest_wp.t_arrived_s, 1),
                truth=truth,
                calibration_hash=calibration_hash(load_calibration(folder / "calib.yaml")))
    if not cfg.keep_recording:
        shutil.rmtree(folder / "recorded")
    write_json(folder / "learning.json", info)
    say(f"{info['views']} views from {info['recorded_frames']} recorded frames "
        f"(nearest {info['view_offset_m_mean']:.3f} m from their points on average; "
        f"the nearest to the nest {info['nest_view_m']:.3f} m from it)")
    return info


# --- stage 2: training and export -----------------------------------------------------------


def stage_train(cfg: MissionConfig, flight: Path, say: Progress) -> Path:
    folder = cfg.out / "train"
    model = model_path(cfg)
    if model.exists():
        say(f"reusing {model} (delete it to train again)" if not cfg.learn_online else
            f"{model}: trained during the learning flight (homing-onboard record --learn)")
        return model
    if cfg.learn_online:
        raise ToolError(f"homing-onboard record --learn wrote no {model} (see "
                        f"{cfg.out / 'learning' / 'recorder.log'}; delete learning/flight to "
                        "fly again)")
    int8 = ["--int8"] if cfg.int8 else []
    if cfg.learn_onboard:
        # What the companion does with no laptop: train, quantize and export, torch-free.
        say(f"homing-onboard learn --preset {cfg.preset}{' --int8' if cfg.int8 else ''} "
            f"(log: {folder / 'learn.log'})")
        run_tool("homing-onboard", ["learn", flight, "--out", model, "--preset", cfg.preset,
                                    "--seed", cfg.train_seed, "--force", *int8],
                 folder / "learn.log", timeout_s=4 * 3600, echo=not cfg.quiet)
        return model
    run_dir = folder / "run"
    say(f"homing-train --preset {cfg.preset} (log: {folder / 'train.log'})")
    run_tool("homing-train", [flight, "--out", run_dir, "--preset", cfg.preset,
                              "--seed", cfg.train_seed, "--force"],
             folder / "train.log", timeout_s=4 * 3600, echo=not cfg.quiet)
    say(f"homing-export{' --int8' if cfg.int8 else ''}")
    run_tool("homing-export", [run_dir, "--out", model, *int8],
             folder / "export.log", timeout_s=3600)
    return model


# --- stages 3 and 4: out, back, and home ------------------------------------------------------


def fly_out_and_back(gcs: GcsDriver, cfg: MissionConfig, say: Progress) -> dict[str, float]:
    """Out along the seeded direction and back by odometry (the estimate, with drift)."""
    phi = cfg.direction_rad()
    times = {"t_outbound_s": time.monotonic()}
    far = NedTarget(cfg.outbound_m * math.cos(phi), cfg.outbound_m * math.sin(phi),
                    -cfg.altitude_m, phi)
    say(f"outbound {cfg.outbound_m:g} m towards {math.degrees(phi):.0f} deg")
    gcs.fly_to(far, tol_m=0.5)
    times["t_inbound_s"] = time.monotonic()
    stop_m = cfg.edge_m if cfg.inbound_stop == "edge" else 0.0
    stop_m = min(stop_m, cfg.outbound_m)
    home_yaw = float(cv.wrap_angle(phi + math.pi))
    back = NedTarget(stop_m * math.cos(phi), stop_m * math.sin(phi), -cfg.altitude_m, home_yaw)
    say(f"inbound by odometry to {stop_m:g} m from where it believes home is")
    gcs.fly_to(back, tol_m=WAYPOINT_TOL_M)
    times["t_homing_s"] = time.monotonic()
    return times


def build_memory(flight: Path, memory: Path) -> Path:
    """`homing-onboard memory`: the learning flight's views for homing by view (reused when
    the file is there)."""
    if not memory.exists():
        run_tool("homing-onboard", ["memory", flight, "--out", memory],
                 memory.with_suffix(".log"), timeout_s=600)
    return memory


def method_args(method: str, memory: Path | None) -> list[str]:
    """homing-onboard's --method (and --memory for homing by view or perfect memory)."""
    if method in MEMORY_METHODS:
        if memory is None:
            raise ValueError(f"--method {method} needs the learning flight's view memory")
        return ["--method", method, "--memory", str(memory)]
    return ["--method", method]


def visual_homing(sitl: SitlProcess, model: Path, calib: Path, folder: Path, max_steps: int,
                  nest_enu_m: tuple[float, float], say: Callable[[str], None],
                  extra: tuple[str, ...] = (), method: str = "network",
                  memory: Path | None = None) -> dict[str, Any]:
    """`homing-onboard` on the vehicle's second endpoint until it stops; progress from its
    flight log and the truth file."""
    log = folder / "homing.jsonl"
    log.unlink(missing_ok=True)
    t0 = time.monotonic()
    args = ["--mavlink", sitl.peer_urls[1], "--camera", sitl.camera_url, "--model", model,
            "--calib", calib, "--log", log, "--max-steps", str(max_steps),
            *method_args(method, memory), *extra]
    timeout_s = 60.0 + 15.0 * max_steps
    with ToolProcess("homing-onboard", args, folder / "onboard.log") as onboard:
        next_report = t0 + 10.0
        while onboard.poll() is None:
            time.sleep(0.2)
            if time.monotonic() > t0 + timeout_s:
                onboard.stop()
                raise ToolError(f"homing-onboard still running after {timeout_s:.0f} s")
            if time.monotonic() >= next_report:
                next_report += 10.0
                steps = sum(1 for r in read_log(log, missing_ok=True)
                            if r.get("event") == "step")
                truth = read_truth(Path(sitl.truth_path or folder / "truth.jsonl"),
                                   missing_ok=True)
                where = (f", {_distance(truth[-1], nest_enu_m):.2f} m from the nest"
                         if truth else "")
                say(f"{steps} looks{where}")
        code = onboard.wait(10.0)
    records = read_log(log, missing_ok=True)
    summary = next((r for r in reversed(records) if r.get("event") == "summary"), None)
    if summary is None:
        raise ToolError(f"homing-onboard exited with {code} without a summary: "
                        f"{onboard.tail()}")
    if code not in (0, 3):
        raise ToolError(f"homing-onboard exited with {code} ({summary.get('outcome')}: "
                        f"{summary.get('reason')})")
    return {"exit_code": code, "t_start_s": t0, "t_end_s": time.monotonic(),
            "onboard_outcome": summary.get("outcome"), "onboard_reason": summary.get("reason"),
            "onboard_steps": summary.get("steps"), "step_times_s": [
                r["t_s"] for r in records if r.get("event") == "step" and r.get("command")]}


# --- stage 5: the outcome -------------------------------------------------------------------


def _distance(rec: TruthRecord, nest_enu_m: tuple[float, float]) -> float:
    return math.hypot(rec.east_m - nest_enu_m[0], rec.north_m - nest_enu_m[1])


def truth_track(records: Sequence[TruthRecord], t_from_s: float = -math.inf,
                t_to_s: float = math.inf) -> NDArray[np.float64]:
    """(N, 3) t_s, east_m, north_m of the true pose in [t_from_s, t_to_s]."""
    rows = [(r.t_s, r.east_m, r.north_m) for r in records if t_from_s <= r.t_s <= t_to_s]
    return np.array(rows, dtype=np.float64).reshape(-1, 3)


@dataclass(frozen=True)
class HomingOutcome:
    """Visual homing judged on the truth (the onboard side never sees it)."""

    success: bool                   # the true position came within success_radius_m
    steps: int | None               # homing steps sent until then (None: never)
    steps_total: int                # every step sent
    start_distance_m: float
    final_distance_m: float
    min_distance_m: float
    path_length_m: float            # true horizontal path while homing
    time_s: float                   # homing start to the onboard process's exit
    time_to_home_s: float | None
    success_radius_m: float = SUCCESS_RADIUS_M


def homing_outcome(track: NDArray[np.float64], nest_enu_m: tuple[float, float],
                   step_times_s: list[float], t_start_s: float, t_end_s: float,
                   success_radius_m: float = SUCCESS_RADIUS_M) -> HomingOutcome:
    """Pure: the truth track (t, east, north) of the homing phase -> the outcome."""
    if len(track) == 0:
        raise ValueError("no truth records in the homing phase")
    d = np.hypot(track[:, 1] - nest_enu_m[0], track[:, 2] - nest_enu_m[1])
    inside = np.flatnonzero(d <= success_radius_m)
    t_home = float(track[inside[0], 0]) if len(inside) else None
    steps = None if t_home is None else sum(1 for t in step_times_s if t <= t_home)
    path = float(np.sum(np.hypot(np.diff(track[:, 1]), np.diff(track[:, 2]))))
    return HomingOutcome(
        success=t_home is not None, steps=steps, steps_total=len(step_times_s),
        start_distance_m=round(float(d[0]), 4), final_distance_m=round(float(d[-1]), 4),
        min_distance_m=round(float(d.min()), 4), path_length_m=round(path, 3),
        time_s=round(t_end_s - t_start_s, 2),
        time_to_home_s=None if t_home is None else round(t_home - t_start_s, 2),
        success_radius_m=success_radius_m)


def stage_homing(cfg: MissionConfig, world: World, model: Path, learning: dict[str, Any],
                 say: Progress, times: dict[str, float], memory: Path | None = None
                 ) -> dict[str, Any]:
    """Stages 3 and 4 in one SITL session: the vehicle boots at the nest with drift."""
    folder = cfg.out / "homing"
    nest = (float(world.nest_enu_m[0]), float(world.nest_enu_m[1]))
    with ExitStack() as stack:
        with say.stage_of(STAGES[2], times):
            sitl = stack.enter_context(start_vehicle(folder, cfg, world, drift=cfg.drift,
                                                     conditions=cfg.homing_conditions))
            calib = folder / "calib.yaml"
            if calibration_hash(load_calibration(calib)) != learning["calibration_hash"]:
                raise ValueError(f"{calib}: the vehicle's camera calibration differs from the "
                                 "learning flight's")
            gcs = stack.enter_context(GcsDriver.connect(sitl.peer_urls[0], 30.0))
            gcs.guided_takeoff(cfg.altitude_m)
            legs: dict[str, Any] = fly_out_and_back(gcs, cfg, say)
            view = gcs.wait_view(2.0)
            legs["estimate_ne_m"] = (view.north_m, view.east_m)
        with say.stage_of(STAGES[3], times):
            run = visual_homing(sitl, model, calib, folder, cfg.max_steps, nest, say,
                                cfg.onboard_args, cfg.method, memory)
        run["truth"] = truth_info(sitl)
    return {**legs, **run}


# --- the whole mission ----------------------------------------------------------------------


@dataclass
class MissionResult:
    summary: dict[str, Any]
    exit_code: int
    files: dict[str, str] = field(default_factory=dict)


def run_mission(cfg: MissionConfig) -> MissionResult:
    cfg.out.mkdir(parents=True, exist_ok=True)
    say = Progress(quiet=cfg.quiet)
    times: dict[str, float] = {}
    t0 = time.monotonic()
    summary: dict[str, Any] = {"config": asdict(cfg), "stage_times_s": times, "status": "running"}
    write_json(cfg.out / "summary.json", summary)
    world = build_world(cfg.world, cfg.seed)
    nest = (float(world.nest_enu_m[0]), float(world.nest_enu_m[1]))
    try:
        with say.stage_of(STAGES[0], times):
            learning = stage_learning(cfg, world, say)
        summary["learning"] = learning
        with say.stage_of(STAGES[1], times):
            flight = cfg.out / "learning" / "flight"
            model = stage_train(cfg, flight, say)
            memory = (build_memory(flight, cfg.out / "train" / "memory.npz")
                      if cfg.method in MEMORY_METHODS else None)
        summary["model"] = str(model)
        online = model.with_name(model.stem + ".summary.json")  # record --learn's figures
        if cfg.learn_online and online.exists():
            summary["online_learning"] = json.loads(online.read_text())
        homing = stage_homing(cfg, world, model, learning, say, times, memory)
        with say.stage_of(STAGES[4], times):
            outcome = mission_outcome(cfg, world, homing)
        summary.update(outcome)
        summary["status"] = "done"
        code = 0 if outcome["outcome"]["success"] else 1
    except StageError as e:
        summary.update(status="failed", failed_stage=e.stage, reason=e.reason)
        say.stage = ""
        say(str(e))
        code = 3
    summary["time_s"] = round(time.monotonic() - t0, 1)
    summary["nest_enu_m"] = nest
    write_json(cfg.out / "summary.json", summary)
    return MissionResult(summary, code)


def mission_outcome(cfg: MissionConfig, world: World, homing: dict[str, Any]) -> dict[str, Any]:
    from homing.sitl.mission_plot import plot_mission

    nest = (float(world.nest_enu_m[0]), float(world.nest_enu_m[1]))
    truth = read_truth(cfg.out / "homing" / "truth.jsonl", missing_ok=True)
    track = truth_track(truth, homing["t_start_s"], homing["t_end_s"])
    outcome = homing_outcome(track, nest, homing["step_times_s"], homing["t_start_s"],
                             homing["t_end_s"])
    learning_truth = read_truth(cfg.out / "learning" / "truth.jsonl", missing_ok=True)
    phases = {
        "learning": truth_track(learning_truth)[:, 1:],
        "outbound": truth_track(truth, homing["t_outbound_s"], homing["t_inbound_s"])[:, 1:],
        "inbound": truth_track(truth, homing["t_inbound_s"], homing["t_homing_s"])[:, 1:],
        "visual homing": track[:, 1:],
    }
    flight = read_flight(cfg.out / "learning" / "flight")
    views_enu = np.asarray(nest) + cv.enu_from_ned(flight.positions_ned_m())
    est = homing["estimate_ne_m"]
    start_true = track[0, 1:]
    start_est = np.asarray(nest) + cv.enu_from_ned(np.asarray(est))
    plot = cfg.out / "trajectory.png"
    title = (f"{cfg.world} seed {cfg.seed}, {cfg.pattern}-trained: "
             f"{'home' if outcome.success else 'not home'} "
             f"({outcome.steps if outcome.success else outcome.steps_total} steps, "
             f"final {outcome.final_distance_m:.2f} m)")
    plot_mission(plot, world, phases, views_enu, title=title,
                 success_radius_m=outcome.success_radius_m)
    return {
        "outcome": asdict(outcome),
        "onboard": {k: homing[k] for k in ("onboard_outcome", "onboard_reason",
                                           "onboard_steps", "exit_code")},
        "homing_start": {"true_enu_m": start_true.round(4).tolist(),
                         "believed_enu_m": start_est.round(4).tolist(),
                         "odometry_error_m": round(float(np.hypot(*(start_est - start_true))),
                                                   4)},
        "outbound_direction_deg": round(math.degrees(cfg.direction_rad()), 2),
        "truth": {"homing": homing.get("truth", STUB_TRUTH),
                  "learning": _learning_truth(cfg.out / "learning" / "learning.json")},
        "autopilot": cfg.autopilot or "homing-sitl run (started by the mission)",
        "plot": str(plot),
    }


def _learning_truth(learning_json: Path) -> dict[str, Any]:
    try:
        return dict(json.loads(learning_json.read_text()).get("truth", STUB_TRUTH))
    except (OSError, ValueError):
        return dict(STUB_TRUTH)


# --- CLI ------------------------------------------------------------------------------------


def add_mission_arguments(p: argparse.ArgumentParser, method: str = "view") -> None:
    """Options shared by the mission and the campaign."""
    p.add_argument("--world", choices=KINDS, default="forest", help="world kind (forest)")
    p.add_argument("--seed", type=int, default=1, help="world, vehicle and drift seed (1)")
    p.add_argument("--pattern", choices=("spiral", "grid"), default="spiral",
                   help="learning flight pattern (spiral)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--preset", choices=("paper", "fast"), default="paper",
                   help="homing-train preset (paper)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--int8", dest="int8", action="store_true", default=True,
                   help="export the model int8-quantized (default)")
    g.add_argument("--fp32", dest="int8", action="store_false", help="export fp32")
    p.add_argument("--max-steps", type=int, default=100, help="homing step budget (100)")
    p.add_argument("--camera-size", type=int, default=480, metavar="PX",
                   help="raw camera frame size of the SITL lens (480)")
    p.add_argument("--camera-fps", type=float, default=15.0, help="SITL camera rate (15)")
    p.add_argument("--speedup", type=float, default=1.0, metavar="N",
                   help="the SITL runs N times faster than the wall (homing-sitl run "
                        "--speedup; the ground-station script's speeds and dwells follow; "
                        "default 1)")
    p.add_argument("--drift", default="paper", metavar="SPEC",
                   help="odometry drift of the homing flight (homing-sitl run --drift; paper)")
    p.add_argument("--train-seed", type=int, default=0, help="homing-train --seed (0)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--method", choices=METHODS, default=method,
                   help=f"homing-onboard --method ({method}): view (the learning flight's views "
                        "kept as a memory; needs a view at the nest), perfect-memory (as view, "
                        "the best-matching view's home direction far out), network, or paper")
    c = p.add_argument_group("field conditions (docs/world.md)")
    add_conditions_argument(c, help="the conditions of both the learning flight and the "
                            f"homing: {CONDITIONS_HELP}")
    for flag, what in (("--learning-conditions", "the learning flight"),
                       ("--homing-conditions", "the homing camera stream")):
        c.add_argument(flag, type=conditions_spec, default=None, metavar="NAME|FILE",
                       help=f"the conditions of {what} (default: --conditions)")


def conditions_pair(args: argparse.Namespace) -> tuple[str, str]:
    """(learning, homing) conditions: each its own option, else --conditions."""
    return (args.learning_conditions or args.conditions,
            args.homing_conditions or args.conditions)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_mission_arguments(p)
    p.add_argument("--outbound-m", type=float, default=50.0, help="outbound distance (50 m)")
    p.add_argument("--direction-deg", type=float, default=None,
                   help="outbound direction, NED degrees (default: drawn from --seed)")
    p.add_argument("--inbound-stop", choices=("edge", "home"), default="edge",
                   help="inbound by odometry to the learning area's edge (default) or to home")
    p.add_argument("--edge-m", type=float, default=EDGE_M,
                   help=f"the learning area's edge: distance from home ({EDGE_M} m)")
    p.add_argument("--altitude", type=float, default=ALTITUDE_M,
                   help=f"flight altitude above the nest's ground ({ALTITUDE_M} m)")
    p.add_argument("--learning-speed", type=float, default=0.8, metavar="M_S",
                   help="fly through the learning points at up to this speed, slower near the "
                        "nest (0.8); 0: stop and hover at each point (slower, about 4 min)")
    p.add_argument("--keep-recording", action="store_true",
                   help="keep the raw recorded learning flight (learning/recorded)")
    p.add_argument("--learn-onboard", action="store_true",
                   help="train with homing-onboard learn (numpy, as on the companion, no "
                        "torch) instead of homing-train and homing-export")
    p.add_argument("--learn-online", action="store_true",
                   help="train while the learning flight is recorded (homing-onboard record "
                        "--learn: a low-priority thread with a replay of the views), and "
                        "use that model")
    p.add_argument("--pattern-points", type=int, default=None, metavar="N",
                   help="fly only the pattern's first N points (a short flight; default all)")
    p.add_argument("--autopilot", default=None, metavar="URL",
                   help="fly an autopilot started elsewhere (ArduPilot SITL, PX4 SITL, "
                        "homing-sitl run) whose MAVLink arrives at udpin:HOST:PORT, with a "
                        "follow camera, instead of starting homing-sitl run; --drift is then "
                        "the autopilot's own (docs/mission.md)")


def config_from_args(args: argparse.Namespace) -> MissionConfig:
    return MissionConfig(
        out=args.out, world=args.world, seed=args.seed, pattern=args.pattern,
        outbound_m=args.outbound_m, direction_deg=args.direction_deg,
        inbound_stop=args.inbound_stop, edge_m=args.edge_m,
        drift=args.drift if args.autopilot is None else "the autopilot's own",
        preset=args.preset, int8=args.int8, train_seed=args.train_seed,
        learn_onboard=args.learn_onboard, learn_online=args.learn_online, max_steps=args.max_steps,
        camera_size=args.camera_size, camera_fps=args.camera_fps,
        altitude_m=args.altitude, keep_recording=args.keep_recording,
        learning_speed_mps=args.learning_speed, quiet=args.quiet, method=args.method,
        autopilot=args.autopilot, pattern_points=args.pattern_points, speedup=args.speedup,
        learning_conditions=conditions_pair(args)[0], homing_conditions=conditions_pair(args)[1])


def print_outcome(summary: dict[str, Any], out: Path) -> None:
    if summary.get("status") != "done":
        print(f"{PROG}: failed in stage '{summary.get('failed_stage')}': {summary.get('reason')}"
              f" (what it made is in {out})", file=sys.stderr)
        return
    o = summary["outcome"]
    verdict = "HOME" if o["success"] else "NOT HOME"
    steps = o["steps"] if o["success"] else o["steps_total"]
    print(f"{verdict}: {steps} steps, final distance {o['final_distance_m']:.2f} m "
          f"(closest {o['min_distance_m']:.2f} m), path {o['path_length_m']:.1f} m, "
          f"homing {o['time_s']:.0f} s, mission {summary['time_s']:.0f} s")
    truth = summary.get("truth", {}).get("homing", {})
    print(f"truth: {truth.get('source')} ({truth.get('note')})")
    print(f"summary: {out / 'summary.json'}\nplot: {summary['plot']}")


def run(args: argparse.Namespace) -> int:
    try:
        cfg = config_from_args(args)
    except ValueError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 2
    result = run_mission(cfg)
    print_outcome(result.summary, cfg.out)
    return result.exit_code
