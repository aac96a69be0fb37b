"""`homing-export`: the command (a trained BearingNet -> model.onnx; `--inspect`). The export
itself is homing.train.export's (`export_onnx`, over deploy's `write_model`), which tests,
benchmarks and the mission call as a library; this module is only the command line.

    homing-export run/ --out model.onnx [--int8 [--int8-scheme weights|static]]
    homing-export --from-state-dict bearing_net.pth --calib calib.yaml --out model.onnx
                  [--flight flight/] [--int8]
    homing-export --inspect model.onnx

The last stdout line is one JSON object (path, size_bytes, int8, parity_deg_mean, ...).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from homing.deploy.dataset import DEFAULT_EXCLUDE_RADIUS_M, DatasetError
from homing.deploy.engine import PREFIX, ModelError
from homing.deploy.formats.calib import CalibrationError, calibration_hash, load_calibration
from homing.deploy.formats.cli import ExitCode
from homing.deploy.formats.learning_flight import FlightError
from homing.deploy.lens import LensModel
from homing.deploy.model_writer import (
    DEFAULT_INT8_LAYERS,
    INT8_LAYERS,
    ExportError,
    summary_line,
)
from homing.deploy.unwarp import FrameError
from homing.train.export import (
    DEFAULT_INT8_SCHEME,
    INT8_SCHEMES,
    export_onnx,
    goal_warnings,
    inspect_model,
    load_state,
    open_dataset,
    read_summary,
    summary_scalars,
)

PROG: Final = "homing-export"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Export a trained BearingNet to ONNX "
                                "(fp32 or int8) for the onboard engine, or inspect a model.")
    p.add_argument("run", nargs="?", type=Path, help="homing-train run folder (model.pt, "
                   "calib.yaml, summary.json)")
    p.add_argument("--out", type=Path, help="model file to write (e.g. model.onnx)")
    p.add_argument("--int8", action="store_true", help="int8 weights (see --int8-scheme)")
    p.add_argument("--int8-layers", default=",".join(DEFAULT_INT8_LAYERS), metavar="LIST",
                   help=f"layers to quantize, from {','.join(INT8_LAYERS)} (default "
                        f"{','.join(DEFAULT_INT8_LAYERS)}: the convolutions stay float, see "
                        f"docs/export.md)")
    p.add_argument("--int8-scheme", choices=INT8_SCHEMES, default=None,
                   help="with --int8: 'weights' (default): int8 weights, float activations, "
                        "the same result on every CPU; 'static': onnxruntime's calibrated "
                        "static QDQ, uint8 activations (see docs/export.md)")
    p.add_argument("--int8-weights-only", action="store_true",
                   help="with --int8: the same as --int8-scheme weights (kept for old "
                        "command lines)")
    p.add_argument("--calib-samples", type=int, default=256, metavar="N",
                   help="flight views to calibrate int8 ranges on (default 256)")
    p.add_argument("--eval-gaze-step", type=int, default=10, metavar="DEG",
                   help="evaluation views: every location of the flight at gazes 0, DEG, "
                        "2 DEG, ... degrees (default 10)")
    p.add_argument("--flight", type=Path, help="learning flight folder (default: the run's "
                   "summary.json 'flight')")
    p.add_argument("--from-state-dict", type=Path, metavar="PTH",
                   help="export a plain BearingNet state_dict instead of a run (e.g. the "
                        "authors' bearing_net.pth; its unused fc2 is dropped); needs --calib")
    p.add_argument("--calib", type=Path, help="calibration of --from-state-dict's model")
    p.add_argument("--seed", type=int, default=0, help="choice of calibration views")
    p.add_argument("--inspect", type=Path, metavar="MODEL", help="print a model's metadata")
    return p


def _print_metadata(meta: dict[str, str]) -> None:
    for key in sorted(meta):
        value = meta[key]
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        text = json.dumps(parsed, indent=1) if isinstance(parsed, dict | list) else value
        print(f"{PREFIX}{key}: {text}")


def _sources(args: argparse.Namespace) -> tuple[dict[str, NDArray[np.float32]], LensModel,
                                                 dict[str, Any], Path | None, float]:
    """(state, lens, training summary, flight folder or None, exclude radius) from the CLI."""
    if args.from_state_dict is not None:
        if args.run is not None:
            raise ExportError("give a run folder or --from-state-dict, not both")
        if args.calib is None:
            raise ExportError("--from-state-dict needs --calib calib.yaml (the calibration "
                              "its panoramas were unwarped with)")
        state, dropped = load_state(args.from_state_dict)
        digest = hashlib.sha256(args.from_state_dict.read_bytes()).hexdigest()
        training = {"source": "state_dict", "file": args.from_state_dict.name,
                    "sha256": digest, "dropped": ",".join(dropped)}
        return (state, load_calibration(args.calib), training, args.flight,
                DEFAULT_EXCLUDE_RADIUS_M)
    if args.run is None:
        raise ExportError("give a run folder (homing-export run/ --out model.onnx), "
                          "--from-state-dict or --inspect")
    if not args.run.is_dir():
        raise ExportError(f"{args.run}: no such run folder")
    summary = read_summary(args.run)
    state, _ = load_state(args.run / "model.pt")
    lens = load_calibration(args.calib or args.run / "calib.yaml")
    if "calibration_hash" in summary and summary["calibration_hash"] != calibration_hash(lens):
        raise ExportError(f"{args.run}: summary.json's calibration_hash does not match "
                          f"{args.calib or args.run / 'calib.yaml'}")
    flight = args.flight or (Path(summary["flight"]) if summary.get("flight") else None)
    training = {"source": "homing-train", "run": str(args.run.resolve()),
                **summary_scalars(summary)}
    return (state, lens, training, flight,
            float(summary.get("exclude_radius_m", DEFAULT_EXCLUDE_RADIUS_M)))


def _scheme(args: argparse.Namespace) -> str:
    """The int8 scheme of the command line (--int8-weights-only is the old spelling)."""
    if (args.int8_scheme or args.int8_weights_only) and not args.int8:
        raise ExportError("--int8-scheme and --int8-weights-only are kinds of --int8: give "
                          "--int8 too")
    if args.int8_weights_only and args.int8_scheme not in (None, "weights"):
        raise ExportError("--int8-weights-only contradicts --int8-scheme static")
    return args.int8_scheme or DEFAULT_INT8_SCHEME


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        if args.inspect is not None:
            meta, size = inspect_model(args.inspect)
            _print_metadata(meta)
            print(json.dumps(summary_line(args.inspect, meta, size)))
            return ExitCode.OK
        if args.out is None:
            raise ExportError("--out model.onnx is required")
        state, lens, training, flight, exclude = _sources(args)
        scheme = _scheme(args)
        if flight is None and args.int8 and scheme == "static":
            raise ExportError("--int8-scheme static calibrates on the training flight: give "
                              "--flight")
        dataset = open_dataset(flight, lens, exclude) if flight is not None else None
        summary = export_onnx(
            state, lens, args.out, dataset=dataset, training=training, int8=args.int8,
            int8_layers=[s.strip() for s in args.int8_layers.split(",") if s.strip()],
            scheme=scheme, calib_samples=args.calib_samples,
            eval_gaze_step_deg=args.eval_gaze_step,
            seed=args.seed)
    except (ExportError, ModelError, CalibrationError, FlightError, DatasetError, FrameError,
            OSError) as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return ExitCode.USAGE
    for warning in goal_warnings(summary):
        hint = " (try --int8-scheme weights)" if scheme == "static" else ""
        print(f"{PROG}: warning: int8 goal missed: {warning}{hint}", file=sys.stderr)
    print(json.dumps(summary))
    return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())
