"""`homing-onboard learn`: train the network on the companion computer right after the learning
flight, quantize and export it, torch-free (deploy/learning.py, deploy/bearing_np.py).

    homing-onboard learn flight/ --out model.onnx [--int8] [--preset paper|fast] [--seed N]
                         [--mavlink URL] [--work DIR] [--force]

The work folder (default: MODEL.learn beside the model) keeps the checkpoint, loss.csv and
summary.json: a run stopped by SIGINT/SIGTERM (exit 3) or a power cut resumes from its last
checkpoint when the same command runs again. The flight folder is only read. With --mavlink,
progress goes to the ground station as STATUSTEXT (start, every 10 %, the end) and
NAMED_VALUE_FLOAT `hm_learn` (percent done, at most 1 Hz), `hm_lloss` (the mean loss of the
last 10 %); the learner never commands the vehicle. The last stdout line is one JSON object:
path, train_error_deg_mean, time_s, int8, ... (as `homing-export` prints).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Final

import numpy as np

from homing.deploy.bearing_np import PatchBank, limit_blas_threads
from homing.deploy.dataset import DEFAULT_EXCLUDE_RADIUS_M, DatasetError, PanoramaDataset
from homing.deploy.formats.calib import calibration_hash
from homing.deploy.formats.cli import ExitCode, UsageError, stop_on_signals
from homing.deploy.formats.learning_flight import FlightError, read_flight
from homing.deploy.formats.progress import Progress
from homing.deploy.formats.text import write_text_atomically
from homing.deploy.learning import (
    CHECKPOINT,
    PRESETS,
    LearnConfig,
    LearnError,
    LearnResult,
    angular_errors_deg,
    learn,
    loss_csv,
    predict_all,
    total_samples,
)

PROG: Final = "homing-onboard learn"
DESCRIPTION = ("Train the home-direction network on this computer from a learning flight, "
               "then quantize and export it (no torch).")
VALUE_NAME: Final = "hm_learn"
LOSS_NAME: Final = "hm_lloss"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from homing.firmware_bridge.args import add_link_arguments

    p.add_argument("flight", type=Path, help="learning flight folder (homing-onboard record)")
    p.add_argument("--out", type=Path, required=True, help="model file to write (.onnx)")
    p.add_argument("--int8", action="store_true",
                   help="int8 weights (per-channel, DequantizeLinear; homing-export's default "
                        "scheme, which needs no calibration)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper",
                   help="paper: the authors' recipe (Adam 9e-4, batch 1, one epoch); fast: "
                        "batch 8, half an epoch")
    p.add_argument("--seed", type=int, default=0, help="weights and sample order (0)")
    p.add_argument("--epochs", type=float, default=None, help="passes over the samples "
                   "(default: the preset's)")
    p.add_argument("--exclude-radius", type=float, default=DEFAULT_EXCLUDE_RADIUS_M,
                   metavar="M", help="leave out the views within M m of the nest "
                                     f"({DEFAULT_EXCLUDE_RADIUS_M})")
    p.add_argument("--max-samples", type=int, default=None, metavar="N",
                   help="stop after N samples (a quick check)")
    p.add_argument("--work", type=Path, default=None, metavar="DIR",
                   help="checkpoint, loss.csv and summary.json (default: MODEL.learn)")
    p.add_argument("--checkpoint-every", type=int, default=2000, metavar="N",
                   help="samples between checkpoints (2000, a few seconds)")
    p.add_argument("--nice", type=int, default=0, metavar="N",
                   help="lower this process's priority by N (e.g. 10 beside a running "
                        "homing-onboard)")
    p.add_argument("--force", action="store_true", help="overwrite an existing model")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_link_arguments(p, required=False)


class GroundReport:
    """Progress to the ground station: STATUSTEXT at 10 % marks, NAMED_VALUE_FLOAT at <= 1 Hz.
    A link error is reported once on stderr and never stops the training."""

    def __init__(self, link: Any | None, total: int, clock: Any = time.monotonic) -> None:
        self.link, self.total, self.clock = link, total, clock
        self._next_mark = 10
        self._last_value_t = -math.inf
        self._failed = False
        self._losses: list[float] = []

    def text(self, text: str, severity: str = "INFO") -> None:
        self._send(lambda: self.link.status_text(f"learn: {text}", severity))

    def update(self, done: int, loss: float) -> None:
        self._losses.append(loss)
        percent = 100.0 * done / self.total
        now = self.clock()
        if now - self._last_value_t >= 1.0 or done == self.total:
            self._last_value_t = now
            self._send(lambda: self.link.named_value_float(VALUE_NAME, percent))
        if percent >= self._next_mark:
            mean = float(np.mean(self._losses))
            self._losses.clear()
            self._send(lambda: self.link.named_value_float(LOSS_NAME, mean))
            self.text(f"{self._next_mark}% ({done}/{self.total}) loss {mean:.3f}")
            self._next_mark = 10 * (int(percent) // 10 + 1)

    def _send(self, send: Any) -> None:
        if self.link is None:
            return
        try:
            send()
            self._failed = False
        except Exception as e:  # the link may drop while the vehicle sits on the ground
            if not self._failed:
                print(f"{PROG}: warning: cannot report over MAVLink: {e}", file=sys.stderr)
            self._failed = True


def work_folder(args: argparse.Namespace) -> Path:
    return args.work if args.work is not None else args.out.with_name(args.out.name + ".learn")


def check_paths(args: argparse.Namespace, work: Path) -> None:
    if args.out.exists() and not args.force:
        raise UsageError(f"{args.out}: exists; pass --force to overwrite")
    if args.out.is_dir():
        raise UsageError(f"{args.out}: is a folder; --out names the model file")
    if work.exists() and not work.is_dir():
        raise UsageError(f"--work {work}: exists and is not a folder")
    if work.resolve() == args.flight.resolve():
        raise UsageError(f"--work {work}: is the flight folder, which is only read")


def training_summary(args: argparse.Namespace, config: LearnConfig, dataset: PanoramaDataset,
                     result: LearnResult, outputs: np.ndarray, flight: Any) -> dict[str, Any]:
    """The run's figures, as homing-train's summary.json names them."""
    errors = angular_errors_deg(outputs, dataset)
    tail = result.step_losses[-max(1, len(result.step_losses) // 100):]
    return {
        "flight": str(args.flight.resolve()),
        "pattern": flight.meta.vehicle.get("pattern"),
        "trainer": "homing-onboard learn (numpy)",
        "preset": config.preset.name, "seed": config.seed,
        "batch_size": config.preset.batch_size, "lr": config.preset.lr,
        "epochs": config.num_epochs, "exclude_radius_m": args.exclude_radius,
        "locations": dataset.num_locations,
        "excluded_locations": dataset.excluded_ids.tolist(),
        "samples": result.progress.seen, "resumed_from": result.resumed_from,
        "final_loss": float(tail.mean()), "epoch_losses": result.progress.epoch_losses,
        "final_lr": float(result.step_lrs[-1]),
        "train_error_deg_mean": float(errors.mean()),
        "train_error_deg_std": float(errors.std()),
        "confidence_mean": float(np.hypot(outputs[:, 0], outputs[:, 1]).mean()),
        "time_s": round(result.progress.time_s, 3),
        "calibration_hash": calibration_hash(flight.meta.lens),
        "numpy": np.__version__,
    }


def run(args: argparse.Namespace) -> int:
    from homing.deploy.model_writer import ExportError, write_model

    work = work_folder(args)
    check_paths(args, work)
    if args.nice < 0:
        raise UsageError(f"--nice must be >= 0 (a lower priority), got {args.nice}")
    if args.exclude_radius < 0:
        raise UsageError(f"--exclude-radius must be >= 0 m, got {args.exclude_radius}")
    config = LearnConfig(preset=PRESETS[args.preset], seed=args.seed, epochs=args.epochs,
                         max_samples=args.max_samples, checkpoint_every=args.checkpoint_every)
    t_start = time.perf_counter()
    try:
        config.check()
        flight = read_flight(args.flight)
        dataset = PanoramaDataset.from_flight(flight, exclude_radius_m=args.exclude_radius,
                                              seed=args.seed)
    except (LearnError, FlightError, DatasetError) as e:
        raise UsageError(str(e)) from None
    for w in flight.warnings:
        print(f"{PROG}: warning: {w}", file=sys.stderr)
    if args.nice:
        os.nice(args.nice)
    # the engine's products are matrix-vector ones: OpenBLAS's spinning workers only take the
    # other core (as OPENBLAS_NUM_THREADS=1 would, which was set for the measurements)
    limit_blas_threads(1)
    link = _connect(args) if args.mavlink else None
    total = total_samples(len(dataset), config.num_epochs, config.max_samples)
    report = GroundReport(link, total)
    work.mkdir(parents=True, exist_ok=True)
    resuming = (work / CHECKPOINT).exists()
    bank = PatchBank(dataset.panoramas)  # one layout for the training and the training error
    report.text(f"{'resuming' if resuming else 'training'} {config.preset.name}, "
                f"{total} samples of {dataset.num_locations} views")
    try:
        with stop_on_signals() as stop, \
                Progress(total, "learn", unit="samples", enabled=not args.quiet) as bar:
            shown = [0]

            def on_step(done: int, loss: float) -> None:
                bar.update(done - shown[0])  # a resumed run's first step jumps ahead
                shown[0] = done
                report.update(done, loss)

            result = learn(dataset, config, work, progress=on_step, stop=stop.is_set,
                           bank=bank)
        if result.progress.seen < total:
            report.text(f"stopped at {result.progress.seen}/{total}; run again to resume",
                        "WARNING")
            print(f"{PROG}: stopped at {result.progress.seen}/{total} samples; the same "
                  f"command resumes from {work / CHECKPOINT}", file=sys.stderr)
            return ExitCode.NOT_HOME
        outputs = predict_all(result.state, dataset, bank=bank)
        del bank  # 143 MB, before the export's evaluation
        summary = training_summary(args, config, dataset, result, outputs, flight)
        write_text_atomically(work / "loss.csv", loss_csv(result.step_losses, result.step_lrs,
                                                          result.progress.seen,
                                                          config.preset.batch_size))
        report.text("exporting" + (" (int8)" if args.int8 else ""))
        from homing.deploy.bearing_np import forward_panoramas

        line = write_model(result.state, flight.meta.lens, args.out, dataset=dataset,
                           training=summary,
                           forward=lambda views: forward_panoramas(result.state, views),
                           reference_name="numpy (homing-onboard learn)", int8=args.int8,
                           seed=args.seed, eval_batch=1)  # a view at a time: 370 MB less
        summary["total_time_s"] = round(time.perf_counter() - t_start, 3)
        write_text_atomically(work / "summary.json", json.dumps(summary, indent=1) + "\n")
        line.update(train_error_deg_mean=round(summary["train_error_deg_mean"], 3),
                    time_s=summary["time_s"], total_time_s=summary["total_time_s"],
                    samples=summary["samples"], resumed_from=summary["resumed_from"],
                    work=str(work))
        report.text(f"done: {summary['train_error_deg_mean']:.1f} deg, "
                    f"{summary['time_s']:.0f} s, {args.out.name}")
        print(json.dumps(line))
        return ExitCode.OK
    except LearnError as e:
        raise UsageError(str(e)) from None
    except ExportError as e:  # the weights are kept in the checkpoint; nothing is written
        report.text(f"export failed: {e}", "ERROR")
        print(f"{PROG}: {e}", file=sys.stderr)
        return ExitCode.ERROR
    finally:
        if link is not None:
            link.close()


def _connect(args: argparse.Namespace) -> Any:
    from homing.deploy.session import connect

    try:
        return connect(args)
    except Exception as e:
        raise UsageError(f"--mavlink {args.mavlink}: cannot connect: {e}") from None
