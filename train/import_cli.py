"""`homing-train import`: outside data -> a learning-flight folder (the command of homing-train's
table in train/cli.py; the sources are train/importer.py and train/import_log.py).

    homing-train import --images DIR --positions poses.csv --calib calib.yaml --nest N,E
                        --out flight/
    homing-train import --video v.mp4 --log flight.tlog|.bin --sync-offset S|auto [--every-m 0.1]
                        --calib calib.yaml [--nest N,E] --out flight/
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from homing.deploy.formats.cli import ExitCode, UsageError

PROG = "homing-train import"
DESCRIPTION = ("Import outside data as a learning-flight folder that homing-train reads: a folder "
               "of raw images with a positions CSV (file,north_m,east_m[,yaw_deg][,down_m]"
               "[,t_s]; local NED metres, yaw clockwise from north in degrees), or a video with "
               "the autopilot's log (LOCAL_POSITION_NED and ATTITUDE of a .tlog, or XKF1 and ATT "
               "of an ArduPilot DataFlash .bin).")
DEFAULT_EVERY_M = 0.1


def add_arguments(p: argparse.ArgumentParser) -> None:
    images = p.add_argument_group("an image folder and a positions CSV")
    images.add_argument("--images", type=Path, metavar="DIR",
                        help="folder of raw frames (any format OpenCV reads); the CSV's file "
                             "column is relative to it")
    images.add_argument("--positions", type=Path, metavar="CSV",
                        help="file,north_m,east_m[,yaw_deg][,down_m][,t_s] per frame")
    video = p.add_argument_group("a video and a telemetry log")
    video.add_argument("--video", type=Path, help="the raw camera video")
    video.add_argument("--log", type=Path, metavar="LOG",
                       help="the autopilot's log of the same flight: a telemetry log (.tlog) "
                            "or a DataFlash log (.bin)")
    video.add_argument("--sync-offset", metavar="S|auto",
                       help="the autopilot's boot clock (s, time_boot_ms / 1000) at the video's "
                            "t = 0: t_log = t_video + S; auto: found from the yaw (or the "
                            "motion) seen in both, with the residual reported")
    video.add_argument("--every-m", type=float, default=DEFAULT_EVERY_M, metavar="M",
                       help=f"keep a frame only M metres (3-D) from the last kept one (default "
                            f"{DEFAULT_EVERY_M}; 0 keeps every frame with a pose)")
    video.add_argument("--color", action="store_true", help="keep BGR frames (default gray)")
    p.add_argument("--calib", type=Path, required=True, metavar="CALIB",
                   help="calib.yaml of the camera (homing-calibrate); goes into meta.json")
    p.add_argument("--nest", metavar="N,E",
                   help="the nest: north,east metres in the positions' frame (required for "
                        "images; for a video, default: where the vehicle is at its start)")
    p.add_argument("--out", type=Path, required=True, help="flight folder to write (new)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def source_of(args: argparse.Namespace) -> str:
    """'images' or 'video'; a UsageError names what is missing or mixed."""
    images = {"--images": args.images, "--positions": args.positions}
    video = {"--video": args.video, "--log": args.log}
    given = {name for name, value in {**images, **video}.items() if value is not None}
    if given & set(images) and given & set(video):
        raise UsageError("give one source: --images and --positions, or --video and --log")
    for name, group in (("images", images), ("video", video)):
        if given & set(group):
            missing = [flag for flag, value in group.items() if value is None]
            if missing:
                raise UsageError(f"{' and '.join(missing)} missing: the {name} source needs "
                                 f"{' and '.join(group)}")
            return name
    raise UsageError("give a source: --images DIR --positions CSV, or --video V --log LOG")


def run(args: argparse.Namespace) -> int:
    from homing.deploy.formats.calib import CalibrationError, load_calibration
    from homing.deploy.formats.learning_flight import FlightError, finite_number
    from homing.deploy.options import parse_pair
    from homing.train.import_log import import_video
    from homing.train.importer import FlightImportError, import_images

    source = source_of(args)
    if source == "images" and args.nest is None:
        raise UsageError("--nest N,E is required with --images (the CSV does not say where the "
                         "nest is)")
    if source == "video" and args.sync_offset is None:
        raise UsageError("--sync-offset S|auto is required with --video: the autopilot's boot "
                         "time in seconds at the video's first frame, or auto to find it from "
                         "the motion seen in both")
    sync = None if args.sync_offset in (None, "auto") else finite_number(
        args.sync_offset, "value", "--sync-offset (seconds or auto)", UsageError)
    nest = None if args.nest is None else parse_pair(args.nest, "--nest")
    try:
        lens = load_calibration(args.calib)
        if source == "images":
            assert nest is not None
            report: dict[str, object] = {"frames": import_images(
                args.images, args.positions, lens, nest, args.out, progress=not args.quiet)}
        else:
            report = import_video(args.video, args.log, lens, args.out,
                                  sync_offset_s=sync, every_m=args.every_m,
                                  nest_ned_m=nest, color=args.color,
                                  progress=not args.quiet).as_dict()
    except (FlightImportError, FlightError, CalibrationError, OSError) as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return ExitCode.USAGE
    print(json.dumps({"out": str(args.out), **report}))
    return ExitCode.OK
