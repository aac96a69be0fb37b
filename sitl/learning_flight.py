"""`homing-sitl learning-flight`: a simulated learning flight, written as a real one is.

    homing-sitl learning-flight --world forest --seed 1 --pattern grid|spiral --out flight/
        [--spacing 1] [--grid-size 10] [--size 1080] [--yaw north|path|DEG]
        [--mount-yaw-deg 0] [--nest-ned 0,0] [--world-file W.json]

Renders a raw donut frame (`Renderer.raw`, the simulated lens) at each of the pattern's
locations and writes the folder through
`homing.deploy.formats.learning_flight.FlightWriter`, with the same columns as the onboard
recorder. The EKF origin (local NED 0, 0) is the nest unless
`--nest-ned` puts the nest elsewhere; meta.json records origin_enu_m and the world (world.json)
so that an evaluation renders in the same world. The camera flies `height_above_terrain_m`
(the paper's 1.89 m) over the terrain; down_m is relative to the terrain at the origin.
Timestamps model a flight at 1 m/s with a 1 s hover per view.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.formats.learning_flight import FlightError, FlightMeta, FlightPose, FlightWriter
from homing.deploy.formats.progress import Progress
from homing.sitl.conditions import Conditions, add_conditions_argument, load_conditions
from homing.sitl.patterns import grid_offsets, spiral_offsets
from homing.sitl.render import DEFAULT_HEIGHT_M, CameraPose, Renderer, default_lens
from homing.sitl.world import KINDS, World, WorldError, build_world

SPEED_M_S: Final = 1.0
HOVER_S: Final = 1.0
SOURCE: Final = "sitl-truth"


def _pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers 'N,E', got {text!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return a, b


def _yaw(text: str) -> str | float:
    if text in ("north", "path"):
        return text
    try:
        return math.radians(float(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--yaw: 'north', 'path' or degrees, got {text!r}"
                                         ) from None


def add_pattern_arguments(p: argparse.ArgumentParser, pattern: str | None = None) -> None:
    """--world, --seed and the learning pattern (`pattern`: its default; None: required), as
    pattern_offsets takes them; shared by learning-flight and recording."""
    p.add_argument("--world", choices=KINDS, default="forest", help="world kind (default forest)")
    p.add_argument("--seed", type=int, default=1, help="world seed (default 1)")
    p.add_argument("--pattern", choices=("grid", "spiral"), required=pattern is None,
                   default=pattern)
    p.add_argument("--spacing", type=float, default=1.0, metavar="M",
                   help="grid spacing in metres (default 1)")
    p.add_argument("--grid-size", type=float, default=10.0, metavar="M",
                   help="grid side in metres (default 10: 10 x 10 points at 1 m)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_pattern_arguments(p)
    p.add_argument("--world-file", type=Path, default=None,
                   help="fly in this saved world instead of --world/--seed")
    p.add_argument("--out", type=Path, required=True, help="flight folder to create")
    p.add_argument("--size", type=int, default=1080, metavar="PX",
                   help="raw frame size of the simulated lens (default 1080)")
    p.add_argument("--yaw", type=_yaw, default="north",
                   help="vehicle yaw at each view: 'north' (default), 'path' (towards the next "
                        "view) or fixed degrees")
    p.add_argument("--mount-yaw-deg", type=float, default=0.0,
                   help="camera mounting yaw offset of the simulated lens (default 0)")
    p.add_argument("--nest-ned", type=_pair, default=(0.0, 0.0), metavar="N,E",
                   help="the nest in local NED metres (default 0,0: the EKF origin is the nest)")
    p.add_argument("--height", type=float, default=DEFAULT_HEIGHT_M, metavar="M",
                   help=f"camera height above the terrain (default {DEFAULT_HEIGHT_M})")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    add_conditions_argument(p)


def pattern_offsets(pattern: str, spacing_m: float, grid_size_m: float) -> NDArray[np.float64]:
    if pattern == "grid":
        return grid_offsets(grid_size_m, spacing_m)
    return spiral_offsets()


def yaws_for(offsets: NDArray[np.float64], mode: str | float) -> NDArray[np.float64]:
    """NED yaw per view: fixed, or the direction of travel to the next view (the last view
    keeps the previous heading)."""
    if not isinstance(mode, str):
        return np.full(len(offsets), float(cv.wrap_angle(mode)))
    if mode == "north" or len(offsets) < 2:
        return np.zeros(len(offsets))
    d = np.diff(offsets, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    return np.append(heading, heading[-1])


def timestamps_s(offsets: NDArray[np.float64]) -> NDArray[np.float64]:
    legs = np.hypot(*np.diff(offsets, axis=0).T) if len(offsets) > 1 else np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(legs / SPEED_M_S + HOVER_S)])


def fly(world: World, out: Path, offsets_ne: NDArray[np.float64], *, size_px: int = 1080,
        yaw: str | float = "north", mount_yaw_deg: float = 0.0,
        nest_ned_m: tuple[float, float] = (0.0, 0.0), height_m: float = DEFAULT_HEIGHT_M,
        progress: bool = False, extra_vehicle: dict | None = None,
        conditions: Conditions | None = None) -> int:
    """Render and write a learning flight at nest + offsets under `conditions` (default
    clear); returns the number of frames. Other conditions are recorded in meta.json."""
    lens = default_lens(size_px).with_changes(yaw_offset_deg=float(mount_yaw_deg))
    nest_enu = np.asarray(world.nest_enu_m, dtype=np.float64)
    origin_enu = nest_enu - cv.enu_from_ned(np.asarray(nest_ned_m, dtype=np.float64))
    positions_enu = nest_enu + cv.enu_from_ned(offsets_ne)
    yaws = yaws_for(offsets_ne, yaw)
    times = timestamps_s(offsets_ne)
    ground0 = float(world.terrain_height_m(*origin_enu))
    meta = FlightMeta(
        lens=lens, nest_ned_m=(float(nest_ned_m[0]), float(nest_ned_m[1])),
        camera={"model": "simulated Kogeto-Dot-style lens", "size_px": [size_px, size_px],
                **({"conditions": conditions.to_dict()} if conditions is not None else {})},
        vehicle={"type": "sitl", "height_above_terrain_m": height_m, **(extra_vehicle or {})},
        origin_enu_m=(float(origin_enu[0]), float(origin_enu[1])), world=world.to_dict(),
    )
    renderer = Renderer(world, lens, conditions=conditions)
    with FlightWriter(out, meta) as writer, \
            Progress(len(positions_enu), "learning flight", unit="frames",
                     enabled=progress) as bar:
        for i, ((east, north), yaw_rad, t_s) in enumerate(
                zip(positions_enu, yaws, times, strict=True)):
            pose = CameraPose(float(east), float(north), float(yaw_rad), height_m)
            frame = renderer.raw(pose, frame_index=i, time_s=float(t_s))
            ned = cv.ned_from_enu(np.array([east, north]) - origin_enu)
            down = -(renderer.camera_height_m(pose) - ground0)
            writer.append(frame, FlightPose(float(t_s), float(ned[0]), float(ned[1]), down,
                                            float(yaw_rad), SOURCE))
            bar.update()
    return len(positions_enu)


def run(args: argparse.Namespace) -> int:
    prog = "homing-sitl learning-flight"
    try:
        world = (World.from_json(args.world_file) if args.world_file is not None
                 else build_world(args.world, args.seed))
        offsets = pattern_offsets(args.pattern, args.spacing, args.grid_size)
        if args.size < 64:
            raise ValueError(f"--size must be at least 64 px, got {args.size}")
        if not args.height > 0:
            raise ValueError(f"--height must be positive, got {args.height}")
        n = fly(world, args.out, offsets, size_px=args.size, yaw=args.yaw,
                mount_yaw_deg=args.mount_yaw_deg, nest_ned_m=args.nest_ned,
                height_m=args.height, progress=not args.quiet,
                conditions=None if args.conditions == "clear"
                else load_conditions(args.conditions),
                extra_vehicle={"pattern": args.pattern,
                               **({"spacing_m": args.spacing, "grid_size_m": args.grid_size}
                                  if args.pattern == "grid" else {})})
    except (WorldError, FlightError, ValueError, OSError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    print(f"{prog}: wrote {n} frames to {args.out}")
    return 0
