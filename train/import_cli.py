"""`homing-train import`: outside data -> a learning-flight folder (the command of homing-train's
table in train/cli.py; the parsing and writing are train/importer.py).

    homing-train import --images DIR --positions poses.csv --calib calib.yaml --nest N,E
                        --out flight/
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from homing.deploy.formats.cli import ExitCode

DESCRIPTION = ("Import outside data as a learning-flight folder that homing-train reads: a folder "
               "of raw images with a positions CSV (file,north_m,east_m[,yaw_deg][,down_m]"
               "[,t_s]; local NED metres, yaw clockwise from north in degrees).")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--images", type=Path, required=True, metavar="DIR",
                   help="folder of raw frames (any format OpenCV reads); the CSV's file column "
                        "is relative to it")
    p.add_argument("--positions", type=Path, required=True, metavar="CSV",
                   help="file,north_m,east_m[,yaw_deg][,down_m][,t_s] per frame")
    p.add_argument("--calib", type=Path, required=True, metavar="CALIB",
                   help="calib.yaml of the camera (homing-calibrate); goes into meta.json")
    p.add_argument("--nest", required=True, metavar="N,E",
                   help="the nest in the CSV's frame: north,east metres")
    p.add_argument("--out", type=Path, required=True, help="flight folder to write (new)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from homing.deploy.formats.calib import CalibrationError, load_calibration
    from homing.deploy.formats.learning_flight import FlightError
    from homing.train.importer import FlightImportError, import_images, parse_pair

    prog = "homing-train import"
    try:
        nest = parse_pair(args.nest, "--nest")
        lens = load_calibration(args.calib)
        frames = import_images(args.images, args.positions, lens, nest, args.out,
                               progress=not args.quiet)
    except (FlightImportError, FlightError, CalibrationError, OSError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return ExitCode.USAGE
    print(json.dumps({"out": str(args.out), "frames": frames}))
    return ExitCode.OK
