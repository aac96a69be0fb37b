"""`homing-eval RUN --out DIR`: the command (add_arguments, run) that homing-eval runs without
a subcommand (table in train/cli.py); the evaluation itself is train/eval_run.py."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from homing.deploy.formats.cli import ExitCode, UsageError
from homing.sitl.conditions import CONDITIONS_HELP, add_conditions_argument

DESCRIPTION = ("Evaluate a trained run as in the paper: angular error at northward gaze on the "
               "training locations and on an unseen grid (or, with --on-flight, on another "
               "flight's locations), confidence, stream plots, Grad-CAM, the landmark-array "
               "experiment. `homing-eval baselines ...` scores perfect memory and RIDF descent "
               "beside it. `homing-eval table ...` builds the seed-averaged "
               "table and `homing-eval reproduce ...` all of the paper's experiments (see their "
               "--help).")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", type=Path, help="run folder written by homing-train (model.pt)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--flight", type=Path, default=None,
                   help="the learning flight (default: the run's summary.json 'flight')")
    p.add_argument("--eval-grid", type=float, default=0.25, metavar="M",
                   help="spacing of the unseen grid in metres (default 0.25)")
    p.add_argument("--eval-size", type=float, default=10.0, metavar="M",
                   help="side of the unseen grid in metres, centred on the nest (default 10)")
    p.add_argument("--world", default=None, metavar="KIND",
                   help="render in this world kind (same seed) instead of the flight's")
    p.add_argument("--world-file", type=Path, default=None,
                   help="render in this world file instead of the flight's world")
    p.add_argument("--compare-world", default="auto", metavar="KIND",
                   help="also evaluate in this world (the landmark experiment); 'auto' = "
                        "landmarks_rotated for a landmarks flight; 'none' to skip")
    p.add_argument("--views", choices=("panorama", "raw"), default="panorama",
                   help="render panoramas directly (fast) or raw donuts + unwarp")
    p.add_argument("--view-cache", type=Path, default=None, metavar="DIR",
                   help="keep the rendered evaluation views here and read them back when the "
                        "same world, lens and grid come again (about 0.6 GB per 1,681 views)")
    p.add_argument("--batch", type=int, default=64, help="inference batch size")
    p.add_argument("--gazes", type=int, default=1, metavar="K",
                   help="score K-gaze looks on the grid as onboard --gazes K does (K divides "
                        "90); the summary keeps the single gaze's error as "
                        "eval_error_deg_mean_k1")
    p.add_argument("--exclude-radius", type=float, default=None, metavar="M",
                   help="views closer than this to the nest are not scored (default: the "
                        "run's, else the dataset's 0.05 m)")
    add_conditions_argument(p, help="render the unseen grid under these field conditions "
                            f"(the homing's; the training views stay the flight's): "
                            f"{CONDITIONS_HELP}")
    p.add_argument("--on-flight", type=Path, default=None, metavar="OTHER",
                   help="score on every location of this other recorded or imported flight "
                        "(unwarped with its own calibration, which must be the model's) "
                        "instead of a rendered grid; needs no simulated world")
    p.add_argument("--no-gradcam", action="store_true", help="skip the Grad-CAM figure")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from homing.train.eval_run import EvalConfig, evaluate_run
    from homing.train.evaluate import EvaluationError

    if args.batch < 1:
        raise UsageError(f"--batch must be >= 1, got {args.batch}")
    if args.on_flight is not None and (args.world or args.world_file or args.view_cache
                                       or args.views != "panorama"):
        raise UsageError("--on-flight scores the flight's own frames: --world, --world-file, "
                         "--views and --view-cache do not apply")
    cfg = EvalConfig(run_dir=args.run, out_dir=args.out, flight_dir=args.flight,
                     grid_size_m=args.eval_size, grid_spacing_m=args.eval_grid,
                     world_kind=args.world, world_file=args.world_file,
                     compare_world=args.compare_world, views=args.views, batch_size=args.batch,
                     exclude_radius_m=args.exclude_radius, gradcam=not args.no_gradcam,
                     progress=not args.quiet, view_cache=args.view_cache, gazes=args.gazes,
                     conditions=args.conditions, on_flight=args.on_flight)
    try:
        summary = evaluate_run(cfg)
    except (EvaluationError, OSError) as e:
        print(f"homing-eval: {e}", file=sys.stderr)
        return ExitCode.USAGE
    keys: tuple[str, ...] = ("train_error_deg_mean", "train_error_deg_std",
                             "eval_error_deg_mean", "eval_error_deg_std", "confidence_mean",
                             "convergence_offset_m", "catchment_fraction")
    if args.on_flight is not None:
        keys = ("locations", "eval_error_deg_mean", "eval_error_deg_std",
                "eval_error_deg_mean_all_gazes", "confidence_mean", "convergence_offset_m")
    print(json.dumps({"out": str(args.out), **{k: summary[k] for k in keys}}))
    return ExitCode.OK
