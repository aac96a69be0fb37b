"""`make demo` (`homing-sitl demo --out demo-out`): one spiral mission end to end.

Embedded defaults, nothing to configure: the forest world (seed 1); the spiral learning flight
flown by the SITL vehicle in GUIDED and recorded by `homing-onboard record`; `homing-train`
with the paper preset; `homing-export --int8`; `homing-onboard memory` (the flight's views);
50 m out and back by drifting odometry to the learning area's edge; visual homing by view
(`homing-onboard --method view`, docs/homing.md) against the vehicle's camera stream.
Prints the outcome and where the plots are. Exit code 0 when the vehicle got home, 1 when it
did not, 3 when a stage failed (it says which and why).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from homing.deploy.formats.cli import run_module
from homing.sitl.mission import MissionConfig, print_outcome, run_mission

STAGE_FOLDERS = ("learning", "train", "homing")
PROG = "homing-sitl demo"
DESCRIPTION = __doc__.split("\n")[0]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("demo-out"), help="output (demo-out)")
    p.add_argument("--resume", action="store_true",
                   help="reuse the learning flight and model already in --out")


def run(args: argparse.Namespace) -> int:
    if not args.resume:  # a demo runs every stage; only its own stage folders are cleared
        for name in STAGE_FOLDERS:
            shutil.rmtree(args.out / name, ignore_errors=True)
    cfg = MissionConfig(out=args.out)
    print(f"homing demo: one {cfg.pattern} mission in the {cfg.world} world (seed {cfg.seed}): "
          f"learning flight in SITL, homing-train --preset {cfg.preset}, homing-export "
          f"{'--int8' if cfg.int8 else ''}, {cfg.outbound_m:g} m out and back by odometry, "
          f"visual homing with homing-onboard --method {cfg.method}; progress on stderr",
          flush=True)
    t0 = time.monotonic()
    result = run_mission(cfg)
    print_outcome(result.summary, args.out)
    print(f"homing demo: {(time.monotonic() - t0) / 60:.1f} min", flush=True)
    return result.exit_code


if __name__ == "__main__":
    sys.exit(run_module(PROG, sys.modules[__name__], sys.argv[1:], config=True))
