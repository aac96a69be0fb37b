"""`homing-onboard memory`: the learning flight's views as a view memory (memory.npz), for
homing by view (`homing-onboard --memory memory.npz`). Torch-free: it runs on the vehicle.

    homing-onboard memory flight/ --out memory.npz [--radius M]

Prints one JSON line: path, views, size_bytes, d1 (the nest difference 1 m out, the scale of
the arrival test) and calibration_hash.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from homing.deploy.formats.cli import ExitCode, UsageError
from homing.deploy.formats.learning_flight import FlightError, read_flight
from homing.deploy.formats.view_memory import ViewMemoryError, save_view_memory
from homing.deploy.refine import ViewHoming
from homing.deploy.view_memory import memory_from_flight

DESCRIPTION = ("Keep a learning flight's views as a view memory (memory.npz) for homing by "
               "view: the arrival test and the near-home descent.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("flight", type=Path, help="learning flight folder")
    p.add_argument("--out", type=Path, required=True, help="memory file to write (.npz)")
    p.add_argument("--radius", type=float, default=None, metavar="M",
                   help="keep only the views within M m of the nest (default: all; the "
                        "adaptive step's distance needs views far out)")


def run(args: argparse.Namespace) -> int:
    if args.radius is not None and not args.radius > 0:
        raise UsageError(f"--radius must be > 0 m, got {args.radius}")
    try:
        memory = memory_from_flight(read_flight(args.flight), args.radius)
        scale = ViewHoming.from_memory(memory).calibration   # what homing will use, checked
    except (FlightError, ViewMemoryError) as e:
        raise UsageError(str(e)) from None
    path = save_view_memory(memory, args.out)
    print(json.dumps({"path": str(path), "views": len(memory),
                      "size_bytes": path.stat().st_size, "d1": round(scale.d1, 4),
                      "calibration_hash": memory.calibration_hash}))
    return ExitCode.OK
