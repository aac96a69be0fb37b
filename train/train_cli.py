"""`homing-train FLIGHT --out RUN`: the command (add_arguments, run) of homing-train's table in
train/cli.py; the training itself is train/training.py."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from homing.deploy.formats.cli import ExitCode

DESCRIPTION = ("Train the paper's BearingNet on a learning flight folder (meta.json, raw frames, "
               "poses.csv): every frame unwarped once, 360 gaze rolls per location.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from homing.deploy.dataset import DEFAULT_EXCLUDE_RADIUS_M
    from homing.train.training import ENGINES, PRESETS

    p.add_argument("flight", type=Path, help="learning flight folder")
    p.add_argument("--out", type=Path, required=True, help="run folder to write")
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper",
                   help="paper: Adam 9e-4, batch 1, one epoch (default); fast: batched")
    p.add_argument("--seed", type=int, default=0, help="weights, shuffling and label noise")
    p.add_argument("--label-noise-deg", type=float, default=0.0, metavar="SIGMA",
                   help="Gaussian label noise in degrees (the paper's runs use 10)")
    p.add_argument("--epochs", type=float, default=None,
                   help="override the preset's passes over the samples (fractions allowed)")
    p.add_argument("--exclude-radius", type=float, default=DEFAULT_EXCLUDE_RADIUS_M,
                   metavar="M", help="leave out locations this close to the nest (default "
                                     f"{DEFAULT_EXCLUDE_RADIUS_M} m: the nest only)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1: fastest for this tiny network)")
    p.add_argument("--engine", choices=ENGINES, default="patches",
                   help="patches (default, fast) or autograd (the plain reference loop)")
    p.add_argument("--augment", default=None, metavar="SPEC",
                   help="train on altered copies too: field, light, or key=value,... of "
                        "brightness, contrast, gamma, noise, tilt (deg), copies (docs/train.md;"
                        " default: none, the paper's recipe)")
    p.add_argument("--force", action="store_true", help="overwrite an existing run folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from homing.deploy.dataset import DatasetError
    from homing.deploy.formats.calib import CalibrationError
    from homing.deploy.formats.learning_flight import FlightError
    from homing.deploy.unwarp import FrameError
    from homing.train.augment import AugmentError, parse_augment
    from homing.train.training import RunError, TrainError, train_run

    try:
        augment = None if args.augment is None else parse_augment(args.augment)
    except AugmentError as e:
        print(f"homing-train: {e}", file=sys.stderr)
        return ExitCode.USAGE
    try:
        summary = train_run(args.flight, args.out, preset=args.preset, seed=args.seed,
                            label_noise_deg=args.label_noise_deg, epochs=args.epochs,
                            exclude_radius_m=args.exclude_radius, threads=args.threads,
                            engine=args.engine, force=args.force, progress=not args.quiet,
                            augment=augment)
    except (FlightError, DatasetError, TrainError, RunError, CalibrationError, FrameError,
            OSError) as e:
        print(f"homing-train: {e}", file=sys.stderr)
        return ExitCode.USAGE
    keys = ("samples", "final_loss", "train_error_deg_mean", "train_error_north_deg_mean",
            "time_s")
    print(json.dumps({"out": str(args.out), **{k: summary[k] for k in keys}}))
    return ExitCode.OK
