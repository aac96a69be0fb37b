"""`homing-sitl run`: the simulated vehicle, an ArduCopter-like (or, with `--autopilot px4`,
PX4-like) MAVLink autopilot + camera stream.

    homing-sitl run --mavlink udpout:127.0.0.1:14550 [--mavlink tcpin:127.0.0.1:5760 ...]
                    [--autopilot ardupilot|px4]
                    --camera-port 5600 --world forest --seed 1 --start 538,566 [--yaw 0]
                    [--drift paper] [--truth truth.jsonl] [--calib-out calib.yaml]
                    [--speedup N]

Once every endpoint and the camera serve, one JSON line goes to stdout:
    {"event": "ready", "camera_url": "http://127.0.0.1:5600/stream.mjpg", "mavlink": [...], ...}
SIGTERM or SIGINT stops it cleanly (exit 0). Options and file formats: docs/sitl.md.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from homing.deploy.conventions import enu_from_ned
from homing.deploy.formats.calib import save_calibration
from homing.deploy.formats.truth import TruthRecord, TruthWriter
from homing.deploy.lens import LensError
from homing.sitl._mavlink_io import EndpointError, MavlinkHub, load_signing_key, parse_endpoint
from homing.sitl.autopilot import Autopilot, AutopilotConfig, serve
from homing.sitl.conditions import add_conditions_argument, load_conditions
from homing.sitl.drift import DriftError, OdometryDrift, parse_drift
from homing.sitl.dynamics import VEHICLE_MODELS, PointMassCopter, VehicleState, vehicle_model
from homing.sitl.px4 import Px4
from homing.sitl.sim_clock import SimClock

DEFAULT_MAVLINK = "udpout:127.0.0.1:14550"  # where ArduPilot's sim_vehicle.py sends by default
AUTOPILOTS = ("ardupilot", "px4")
# the SITL homes: ArduPilot's CMAC (Tools/autotest/locations.txt) and PX4's PX4_HOME_LAT/LON/ALT
DEFAULT_ORIGINS = {"ardupilot": "-35.363262,149.165237,584", "px4": "47.397742,8.545594,488"}
MIN_CAMERA_HEIGHT_M = 0.05
MAX_SPEEDUP = 100.0
CAMERA_LEAD_FRAMES = 1.5   # simulated time runs at most this many frames past the camera's


class RunError(Exception):
    """A bad option or file; printed as one line."""


def add_camera_arguments(p: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    """The camera stream's options, shared by `homing-sitl run` and `homing-sitl camera`."""
    c = p.add_argument_group("camera")
    c.add_argument("--camera-port", type=int, default=5600, help="HTTP port (0: any free one)")
    c.add_argument("--camera-host", default="127.0.0.1")
    c.add_argument("--camera-size", type=int, default=1080, metavar="PX",
                   help="square raw frame size (default 1080)")
    c.add_argument("--camera-fps", type=float, default=15.0,
                   help="frame rate (0: as fast as rendering allows; default 15)")
    c.add_argument("--jpeg-quality", type=int, default=90)
    c.add_argument("--calib-out", metavar="FILE",
                   help="write the calibration matching the simulated lens")
    add_conditions_argument(c)
    return c


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("MAVLink")
    g.add_argument("--autopilot", choices=AUTOPILOTS, default="ardupilot",
                   help="the flight stack the stub speaks as: ardupilot (ArduCopter, GUIDED) or "
                        "px4 (OFFBOARD, PX4 custom modes); default ardupilot (docs/sitl.md)")
    g.add_argument("--mavlink", action="append", metavar="URL",
                   help="endpoint, repeatable: udpout:HOST:PORT, udpin:HOST:PORT, tcpin:HOST:PORT "
                        f"(default {DEFAULT_MAVLINK})")
    g.add_argument("--signing-key-file", metavar="FILE",
                   help="MAVLink 2 signing key (64 hex digits or 32 raw bytes): sign everything")
    g.add_argument("--require-signed", action="store_true",
                   help="drop unsigned incoming messages (needs --signing-key-file)")
    g.add_argument("--origin-delay", type=float, default=1.0, metavar="S",
                   help="seconds from boot until the EKF has an origin (real: 20-40; default 1)")
    g.add_argument("--origin", default=None, metavar="LAT,LON,ALT",
                   help="geodetic EKF origin = home (default: the SITL home of the autopilot: "
                        "ArduPilot's CMAC, PX4's Zurich)")
    g.add_argument("--speedup", type=float, default=1.0, metavar="N",
                   help="simulated time runs N times faster than the wall, as ArduPilot SITL's "
                        "--speedup: dynamics, stream rates, delays, time_boot_ms, the camera's "
                        "rate and stamps (default 1: the wall; docs/sitl.md)")
    g.add_argument("--disarm-delay", type=float, default=10.0, metavar="S",
                   help="ArduPilot: armed on the ground this long: disarm (DISARM_DELAY, "
                        "default 10); PX4 uses COM_DISARM_PRFLT / COM_DISARM_LAND")
    v = p.add_argument_group("vehicle and world")
    v.add_argument("--world", default="forest",
                   help="forest, landmarks, landmarks_rotated, or a world.json (default forest)")
    v.add_argument("--seed", type=int, default=1, help="world, vehicle and drift seed")
    v.add_argument("--start", metavar="E,N", help="start = EKF origin, world metres "
                                                  "(default: the world's nest)")
    v.add_argument("--yaw", type=float, default=0.0, metavar="DEG",
                   help="initial heading, NED degrees (0 north, clockwise +)")
    v.add_argument("--drift", default="none", metavar="SPEC",
                   help="odometry drift: none, paper, or offset=M,ramp=M,bias=M/M,walk=M/sqrt(M)"
                        ",seed=N (default none)")
    v.add_argument("--truth", metavar="FILE", help="write the true pose as JSON lines")
    v.add_argument("--vehicle-model", default="default", choices=tuple(VEHICLE_MODELS),
                   help="the position controller's step response: default, or slow (the "
                        "measured ArduCopter 4.8 GUIDED step's creep into the target; "
                        "docs/sitl.md)")
    c = add_camera_arguments(p)
    c.add_argument("--no-camera", action="store_true", help="autopilot only, no camera stream")
    c.add_argument("--camera-attitude", action=argparse.BooleanOptionalAction, default=False,
                   help="the camera tilts with the vehicle's roll and pitch (which follow its "
                        "acceleration), as ATTITUDE reports them (default: a level camera)")
    f = p.add_argument_group("fault injection (docs/faults.md)")
    f.add_argument("--faults", metavar="FILE", help="a seeded, timed fault schedule (YAML)")
    f.add_argument("--fault-log", metavar="FILE",
                   help="write the faults injected and the setpoint judgements as JSON lines")


def _pair(text: str, option: str, n: int = 2) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise RunError(f"{option} {text!r}: expected {n} comma-separated numbers") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise RunError(f"{option} {text!r}: expected {n} comma-separated finite numbers")
    return values


def _load_world(spec: str, seed: int) -> Any:
    from homing.sitl.world import KINDS, World, WorldError, build_world

    try:
        if spec in KINDS:
            return build_world(spec, seed=seed)
        path = Path(spec)
        if not path.exists():
            raise RunError(f"--world {spec!r}: not one of {', '.join(KINDS)} nor a file")
        return World.from_json(path)
    except WorldError as e:
        raise RunError(str(e)) from None


class TruthRecorder:
    """The true pose to truth.jsonl as it changes (at most 20 a simulated second). `t_s` is the
    host's monotonic clock (the clock of the mission's own times), `t_boot_s` simulated."""

    MIN_INTERVAL_S = 0.05

    def __init__(self, out: TruthWriter, start_enu_m: tuple[float, float],
                 height_fn: Any, clock: SimClock | None = None) -> None:
        self.out = out
        self.clock = clock or SimClock()
        self.start = start_enu_m
        self.height_fn = height_fn
        self._last: tuple[float, ...] | None = None
        self._last_t = -math.inf

    def __call__(self, autopilot: Autopilot) -> None:
        now = autopilot.now_s
        if now - self._last_t < self.MIN_INTERVAL_S:
            return
        s = autopilot.truth()
        key = (round(s.north_m, 3), round(s.east_m, 3), round(s.down_m, 3),
               round(math.degrees(s.yaw_rad), 2), autopilot.armed, autopilot.mode)
        if key == self._last:
            return
        self._last, self._last_t = key, now
        east, north = self.world_enu(s)
        est = autopilot.estimate_ned()
        self.out.write(TruthRecord(
            t_s=round(self.clock.wall_at(now), 6), t_unix_s=round(time.time(), 6),
            t_boot_s=round(now - autopilot.boot_s, 6),
            east_m=round(east, 4), north_m=round(north, 4), up_m=round(-s.down_m, 4) + 0.0,
            height_above_terrain_m=round(self.height_fn(s), 4),
            yaw_deg=round(math.degrees(s.yaw_rad), 3),
            est_north_m=round(est[0], 4), est_east_m=round(est[1], 4),
            est_down_m=round(est[2], 4),
            armed=autopilot.armed, mode=autopilot.mode_name, flying=s.flying,
        ))

    def world_enu(self, s: VehicleState) -> tuple[float, float]:
        d_east, d_north = enu_from_ned([s.north_m, s.east_m])
        return self.start[0] + float(d_east), self.start[1] + float(d_north)


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except (RunError, EndpointError, DriftError, LensError, ValueError, OSError) as e:
        # FaultError is a ValueError: a bad faults file is one line too
        print(f"homing-sitl run: {e}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    specs = [parse_endpoint(u) for u in (args.mavlink or [DEFAULT_MAVLINK])]
    drift_params = parse_drift(args.drift)
    autopilot_kind = getattr(args, "autopilot", "ardupilot")
    lat, lon, alt = _pair(args.origin or DEFAULT_ORIGINS[autopilot_kind], "--origin", 3)
    if args.camera_size < 16:
        raise RunError(f"--camera-size {args.camera_size}: must be at least 16 px")
    speedup = getattr(args, "speedup", 1.0)
    if not (math.isfinite(speedup) and 0 < speedup <= MAX_SPEEDUP):
        raise RunError(f"--speedup {speedup:g}: must be > 0 and at most {MAX_SPEEDUP:g}")
    if speedup != 1.0 and (args.faults or args.fault_log):
        raise RunError("--faults/--fault-log run on the wall clock: not with --speedup")
    config = AutopilotConfig(origin_delay_s=args.origin_delay, origin_lat_deg=lat,
                             origin_lon_deg=lon, origin_alt_m=alt,
                             disarm_delay_s=args.disarm_delay)
    key = load_signing_key(args.signing_key_file) if args.signing_key_file else None
    if args.require_signed and key is None:
        raise RunError("--require-signed needs --signing-key-file")

    world = _load_world(args.world, args.seed) if not args.no_camera or args.start is None \
        else None
    start = _pair(args.start, "--start") if args.start else tuple(world.nest_enu_m)
    terrain = world.terrain_height_m if world is not None else (lambda e, n: 0.0)
    ground0 = float(terrain(*start))

    clock = SimClock(speedup)
    boot = clock.now()
    vehicle = PointMassCopter(vehicle_model(args.vehicle_model), yaw_rad=math.radians(args.yaw),
                              seed=args.seed, t_s=boot)
    autopilot = Autopilot(config, vehicle, OdometryDrift(drift_params, seed=args.seed),
                          boot_s=boot, personality=Px4() if autopilot_kind == "px4" else None)

    def height_above_terrain(s: VehicleState) -> float:
        east, north = truth_enu(s)
        return max(MIN_CAMERA_HEIGHT_M, ground0 - s.down_m - float(terrain(east, north)))

    def truth_enu(s: VehicleState) -> tuple[float, float]:
        d_east, d_north = enu_from_ned([s.north_m, s.east_m])
        return start[0] + float(d_east), start[1] + float(d_north)

    faults = None
    if (args.faults or args.fault_log) and autopilot_kind == "px4":
        # the schedule's pilot modes and its setpoint judgement are ArduCopter's (GUIDED)
        raise RunError("--faults/--fault-log speak ArduCopter's modes: not with --autopilot px4")
    if args.faults or args.fault_log:
        from homing.sitl.fault_schedule import FaultSchedule, load_schedule
        from homing.sitl.faults import FaultSession

        schedule = load_schedule(args.faults, len(specs)) if args.faults else FaultSchedule()
        faults = FaultSession(schedule, autopilot, open(args.fault_log, "w", encoding="utf-8")
                              if args.fault_log else None)  # noqa: SIM115 (closed by it)

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    camera = None
    truth_out = TruthWriter(args.truth) if args.truth else None
    hub = (faults.hub if faults else MavlinkHub)(
        specs, system_id=config.system_id, component_id=config.component_id, signing_key=key,
        require_signed=args.require_signed, on_link_added=autopilot.add_link,
        on_link_removed=autopilot.remove_link)
    try:
        if not args.no_camera:
            camera = _start_camera(args, world, autopilot, truth_enu, height_above_terrain,
                                   clock, faults)
        writer = (TruthRecorder(truth_out, start, height_above_terrain, clock) if truth_out
                  else None)
        if writer is not None:
            writer(autopilot)
        ready = {"event": "ready", "camera_url": camera.url if camera else None,
                 "mavlink": [s.url for s in specs], "peer_urls": [s.peer_url for s in specs],
                 "truth": args.truth, "calib": args.calib_out, "pid": os.getpid(),
                 "start_enu_m": list(start), "speedup": speedup}
        print(json.dumps(ready), flush=True)
        on_tick = writer
        if faults is not None:
            def on_tick(ap: Autopilot, session: Any = faults) -> None:
                session.tick(ap)
                if writer is not None:
                    writer(ap)
        serve(hub, autopilot, stop, on_tick=on_tick, clock=clock)
    finally:
        if camera is not None:
            camera.stop()
        hub.close()
        if truth_out is not None:
            truth_out.close()
        if faults is not None:
            faults.close()
    return 0


class SimFrameTimes:
    """The camera's capture times are simulated seconds: stamped on the wall and on the
    autopilot's boot clock (camera_server.FrameTimes)."""

    def __init__(self, clock: SimClock, autopilot: Autopilot) -> None:
        self.clock, self.autopilot = clock, autopilot

    def wall_s(self, t_s: float) -> float:
        return self.clock.wall_at(t_s)

    def boot_s(self, t_s: float) -> float:
        return t_s - self.autopilot.boot_s


def _start_camera(args: argparse.Namespace, world: Any, autopilot: Autopilot, truth_enu: Any,
                  height_fn: Any, clock: SimClock, faults: Any = None) -> Any:
    from homing.sitl.camera_server import CameraServer
    from homing.sitl.render import CameraPose, Renderer, default_lens

    lens = default_lens(args.camera_size)
    if args.calib_out:
        save_calibration(lens, args.calib_out, extra={"source": "homing-sitl run (simulated)"})
    renderer = Renderer(world, lens, conditions=load_conditions(args.conditions))
    count = itertools.count()

    def frame() -> tuple[Any, float]:
        with autopilot.lock:  # the pose and its (simulated) time, sampled together
            s = autopilot.truth()
            t = autopilot.vehicle.t_s
        if args.camera_fps > 0:   # the camera keeps step at --speedup (sim_clock.py)
            clock.hold_at(t + CAMERA_LEAD_FRAMES / args.camera_fps)
        east, north = truth_enu(s)
        # noise seeded by the frame's number, wind by the time since boot
        tilt = (s.roll_rad, s.pitch_rad) if args.camera_attitude else (0.0, 0.0)
        return renderer.raw(CameraPose(east, north, s.yaw_rad, height_fn(s), *tilt),
                            frame_index=next(count), time_s=t - autopilot.boot_s,
                            yaw_rate_rad_s=s.yaw_rate_rad_s), t

    try:
        server_class = faults.camera_server_class() if faults is not None else CameraServer
        # the frame rate is per simulated second: N times the wall's at --speedup N
        server = server_class(frame, host=args.camera_host, port=args.camera_port,
                              fps=args.camera_fps * clock.speedup,
                              jpeg_quality=args.jpeg_quality,
                              times=SimFrameTimes(clock, autopilot))
    except OSError as e:
        raise RunError(f"--camera-port {args.camera_port}: {e.strerror or e}") from None
    return server.start()
