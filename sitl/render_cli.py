"""`homing-sitl render`: one raw frame or panorama of a world, or a contact sheet to judge.

    homing-sitl render --world forest --seed 1 --at 538,573 --yaw 0 --out frame.png
    homing-sitl render --panorama --out pano.png             # 201 x 1800 gray, as the CNN sees
    homing-sitl render --world-file w.json --out frame.png    # a saved world
    homing-sitl render --save-world w.json --out frame.png    # save the world it rendered
    homing-sitl render --sheet --out sheet.png                # poses around the nest + landmarks
    homing-sitl render --conditions field --at 538,569 --out f.png   # under field conditions
    homing-sitl render --conditions-sheet --at 538,569 --out presets.png  # the four presets

`--at` is east,north in world metres; `--yaw` is degrees clockwise from north (design.md).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy.formats.calib import CalibrationError, load_calibration
from homing.deploy.lens import LensError, LensModel
from homing.sitl.conditions import PRESETS, add_conditions_argument, load_conditions
from homing.sitl.render import DEFAULT_HEIGHT_M, CameraPose, Renderer, default_lens
from homing.sitl.world import KINDS, Sky, World, WorldError, build_world


class UsageError(ValueError):
    """Bad command-line input; printed as one line."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--world", choices=KINDS, default="forest", help="named world")
    parser.add_argument("--seed", type=int, default=1, help="world seed (default 1)")
    parser.add_argument("--world-file", type=Path, help="load this world JSON instead")
    parser.add_argument("--save-world", type=Path, help="also write the world as JSON here")
    parser.add_argument("--at", help="camera position east,north in world metres "
                                     "(default: the nest)")
    parser.add_argument("--yaw", type=float, default=0.0,
                        help="vehicle yaw, degrees clockwise from north (default 0)")
    parser.add_argument("--height", type=float, default=DEFAULT_HEIGHT_M,
                        help=f"camera height above the terrain, m (default {DEFAULT_HEIGHT_M})")
    parser.add_argument("--panorama", action="store_true",
                        help="write the unwarped panorama (gray) instead of the raw donut")
    parser.add_argument("--rgb", action="store_true", help="with --panorama: keep colour")
    parser.add_argument("--size", type=int, default=1080,
                        help="raw frame size in px for the default lens (default 1080)")
    parser.add_argument("--calib", type=Path, help="lens calibration YAML (overrides --size)")
    parser.add_argument("--sun", help="sun azimuth,elevation in degrees (azimuth clockwise "
                                      "from north)")
    parser.add_argument("--exposure", type=float, help="exposure gain (default: the world's)")
    parser.add_argument("--sheet", action="store_true",
                        help="write a contact sheet: poses around the nest and the landmark "
                             "worlds, raw and panorama")
    add_conditions_argument(parser)
    parser.add_argument("--conditions-sheet", action="store_true",
                        help="write a contact sheet of the condition presets at the pose: raw "
                             "donut and colour panorama per preset")
    parser.add_argument("--time", type=float, default=0.0, metavar="S",
                        help="time of the frame, s (drives the wind; default 0)")
    parser.add_argument("--frame-index", type=int, default=0, metavar="N",
                        help="frame number (seeds the sensor noise; default 0)")
    parser.add_argument("--out", type=Path, required=True, help="output PNG")


def _pair(text: str, flag: str) -> tuple[float, float]:
    parts = text.split(",")
    try:
        a, b = (float(p) for p in parts)
    except ValueError:
        raise UsageError(f"{flag} wants two numbers a,b, got {text!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise UsageError(f"{flag} wants finite numbers, got {text!r}")
    return a, b


def _world(args: argparse.Namespace) -> World:
    world = World.from_json(args.world_file) if args.world_file else build_world(
        args.world, args.seed)
    if args.sun is not None or args.exposure is not None:
        sky = world.sky
        if args.sun is not None:
            az, el = _pair(args.sun, "--sun")
            sky = Sky(az, el, sky.exposure, sky.cloud_cover, sky.seed)
        if args.exposure is not None:
            sky = Sky(sky.sun_azimuth_deg, sky.sun_elevation_deg, args.exposure,
                      sky.cloud_cover, sky.seed)
        world = world.with_changes(sky=sky)
    return world


def _lens(args: argparse.Namespace) -> LensModel:
    if args.calib is not None:
        return load_calibration(args.calib)
    if not 64 <= args.size <= 8192:
        raise UsageError(f"--size must be 64..8192 px, got {args.size}")
    return default_lens(args.size)


def _write(path: Path, image: NDArray) -> None:
    if path.suffix.lower() not in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"):
        raise UsageError(f"--out {path}: use an image file name such as frame.png")
    if not path.parent.is_dir():
        raise UsageError(f"--out {path}: folder {path.parent} does not exist")
    if not cv2.imwrite(str(path), image):
        raise UsageError(f"--out {path}: could not write the image")


def run(args: argparse.Namespace) -> int:
    try:
        world = _world(args)
        lens = _lens(args)
        if args.save_world is not None:
            world.to_json(args.save_world)
        if args.sheet:
            _write(args.out, contact_sheet(world if args.world_file else None, lens))
            print(f"wrote {args.out}")
            return 0
        east, north = _pair(args.at, "--at") if args.at else world.nest_enu_m
        if not args.height > 0:
            raise UsageError(f"--height must be positive, got {args.height}")
        pose = CameraPose(east, north, math.radians(args.yaw), args.height)
        if args.conditions_sheet:
            _write(args.out, conditions_sheet(world, lens, pose, time_s=args.time))
            print(f"wrote {args.out}")
            return 0
        renderer = Renderer(world, lens, conditions=load_conditions(args.conditions))
        if args.panorama:
            image = (renderer.panorama_rgb(pose, time_s=args.time) if args.rgb
                     else renderer.panorama(pose, time_s=args.time))
        else:
            image = renderer.raw(pose, frame_index=args.frame_index, time_s=args.time)
        _write(args.out, image)
    except (UsageError, WorldError, CalibrationError, LensError, OSError) as e:
        print(f"homing-sitl render: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


# --- the contact sheet -----------------------------------------------------------------------

# (label, east offset from the nest, north offset, yaw deg): inside the learning area, at its
# corner, and at the clearing's edge
SHEET_POSES = (
    ("nest, yaw 0", 0.0, 0.0, 0.0),
    ("nest +2 E +3 N, yaw 90", 2.0, 3.0, 90.0),
    ("learning-area corner -5 E -5 N, yaw 45", -5.0, -5.0, 45.0),
    ("14 m north-east, yaw 225 (facing the nest)", 10.0, 10.0, 225.0),
    ("40 m west, in the forest, yaw 90", -40.0, 0.0, 90.0),
)
THUMB = 300
PANO_W = 1200


def _label(img: NDArray, text: str) -> None:
    cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1,
                cv2.LINE_AA)


def _sheet_row(renderer: Renderer, pose: CameraPose, label: str) -> NDArray[np.uint8]:
    raw = cv2.resize(renderer.raw(pose), (THUMB, THUMB), interpolation=cv2.INTER_AREA)
    rgb = renderer.panorama_rgb(pose)
    gray = cv2.cvtColor(renderer.panorama(pose), cv2.COLOR_GRAY2BGR)
    h = int(round(rgb.shape[0] * PANO_W / rgb.shape[1]))
    panos = np.vstack([cv2.resize(p, (PANO_W, h), interpolation=cv2.INTER_AREA)
                       for p in (rgb, gray)])
    right = np.full((THUMB, PANO_W, 3), 32, np.uint8)
    right[THUMB - panos.shape[0]:] = panos[-THUMB:]
    row = np.hstack([raw, np.full((THUMB, 8, 3), 32, np.uint8), right])
    _label(row[:, THUMB + 8:], f"{label}   (E {pose.east_m:.1f}, N {pose.north_m:.1f})")
    return row


def contact_sheet(world: World | None, lens: LensModel) -> NDArray[np.uint8]:
    """Rows of (raw donut, colour panorama, gray panorama): the forest (or `world`) at poses
    around its nest, then the landmark world and its rotated twin at the nest."""
    rows = []
    forest = world if world is not None else build_world("forest", 1)
    renderer = Renderer(forest, lens)
    ne, nn = forest.nest_enu_m
    for label, de, dn, yaw in SHEET_POSES:
        rows.append(_sheet_row(renderer, CameraPose(ne + de, nn + dn, math.radians(yaw)),
                               f"{forest.kind}: {label}"))
    for kind in ("landmarks", "landmarks_rotated"):
        lw = build_world(kind, 1)
        r = Renderer(lw, lens)
        rows.append(_sheet_row(r, CameraPose(*lw.nest_enu_m, 0.0), f"{kind}: nest, yaw 0"))
    return _stacked(rows)


def conditions_sheet(world: World, lens: LensModel, pose: CameraPose, *, time_s: float = 0.0,
                     names: tuple[str, ...] = tuple(PRESETS)) -> NDArray[np.uint8]:
    """One row per condition preset at `pose`: its raw donut (with the sensor effects) and
    its colour panorama (the scene's light and wind; what the unwarp sees, before the
    sensor)."""
    rows = []
    for name in names:
        renderer = Renderer(world, lens, conditions=load_conditions(name))
        raw = cv2.resize(renderer.raw(pose, time_s=time_s), (THUMB, THUMB),
                         interpolation=cv2.INTER_AREA)
        rgb = renderer.panorama_rgb(pose, time_s=time_s)
        h = int(round(rgb.shape[0] * PANO_W / rgb.shape[1]))
        right = np.full((THUMB, PANO_W, 3), 32, np.uint8)
        right[(THUMB - h) // 2:(THUMB - h) // 2 + h] = cv2.resize(
            rgb, (PANO_W, h), interpolation=cv2.INTER_AREA)
        row = np.hstack([raw, np.full((THUMB, 8, 3), 32, np.uint8), right])
        _label(row[:, THUMB + 8:], f"{name}: {world.kind} seed {world.seed}, "
                                   f"E {pose.east_m:.1f} N {pose.north_m:.1f}, "
                                   f"yaw {math.degrees(pose.yaw_rad):.0f}")
        rows.append(row)
    return _stacked(rows)


def _stacked(rows: list[NDArray[np.uint8]]) -> NDArray[np.uint8]:
    """Sheet rows one under the other with a thin dark gap."""
    gap = np.full((6, rows[0].shape[1], 3), 32, np.uint8)
    out = []
    for row in rows:
        out += [row, gap]
    return np.vstack(out[:-1])
