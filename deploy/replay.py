"""`homing-onboard replay`: run the onboard pipeline again on a flight's recorded frames, with
the same or another model or calibration, and show where its decisions differ.

    homing-onboard replay --log homing.jsonl [--frames DIR] [--model other.onnx]
                          [--calib calib.yaml] [--min-confidence C] [--json diff.json]
                          [--attitude-unwarp | --no-attitude-unwarp]

The flight must have been flown with `--save-frames DIR` (each look's raw frame, named in its
log line). Each look is decided again by `decisions.decide_look`, the function the controller
itself decides with, from the recorded frame and the recorded telemetry (position, yaw) of
that look: open loop, as a process replay (the vehicle is not re-flown, so after the first
different step the new decisions are "what it would have done here"). With the flight's model
and calibration every decision (angle, confidence, step or hold, target) is reproduced
exactly; that is the recorded-replay regression test (`replay_log(...).identical`).

Exit: 0 identical decisions, 1 some differ, 2 bad input (file, option).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from homing.deploy.attitude import recorded_attitude
from homing.deploy.camera import reduced_lens
from homing.deploy.controller import ControllerConfig
from homing.deploy.conventions import angular_error_deg
from homing.deploy.decisions import (
    ARRIVED,
    HOLD,
    STEP,
    ArrivalTest,
    LookHistory,
    decide_look,
)
from homing.deploy.formats.calib import CalibrationError, load_calibration
from homing.deploy.formats.cli import ExitCode, UsageError
from homing.deploy.formats.homing_log import FrameStore, HomingLogError, read_log
from homing.deploy.formats.view_memory import ViewMemoryError, load_view_memory
from homing.deploy.options import MEMORY_METHODS, view_homing
from homing.deploy.pipeline import Pipeline
from homing.deploy.refine import ViewHoming

DESCRIPTION = ("Run the onboard pipeline again on a flight's recorded frames and show where its "
               "decisions differ.")


class ReplayError(ValueError):
    """The log, its frames or an option cannot be replayed; the message names it."""


@dataclass(frozen=True)
class Decision:
    decision: str                               # step | hold | arrived
    predicted_rad: float | None
    confidence: float | None
    refusal: str | None
    target: tuple[float, float, float] | None   # (north_m, east_m, yaw_rad) of a step


@dataclass(frozen=True)
class ReplayRow:
    look: int                  # 1-based index of the look in the run
    step: int                  # the controller's step counter at that look
    frame_file: str | None
    original: Decision
    replayed: Decision | None  # None: not re-run (no frame for this look)
    angle_diff_deg: float | None
    same: bool


@dataclass(frozen=True)
class ReplayReport:
    log: str
    model: str
    calib: str
    rows: list[ReplayRow]
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def identical(self) -> bool:
        return all(r.same for r in self.rows if r.replayed is not None)

    def differences(self) -> list[ReplayRow]:
        return [r for r in self.rows if r.replayed is not None and not r.same]


# --- reading a log ----------------------------------------------------------------------------


def split_runs(records: Sequence[dict[str, Any]]) -> list[list[dict[str, Any]]]:
    """A log file may hold several runs (a service restarts, a log is reused): each begins
    with its `start` line."""
    runs: list[list[dict[str, Any]]] = []
    for r in records:
        if r["event"] == "start" or not runs:
            runs.append([])
        runs[-1].append(r)
    return runs


def select_run(records: Sequence[dict[str, Any]], run: int, where: str
               ) -> list[dict[str, Any]]:
    """Run `run` (1-based; negative from the end, -1 = the last)."""
    runs = [r for r in split_runs(records) if r and r[0]["event"] == "start"]
    if not runs:
        raise ReplayError(f"{where}: no start line (not a homing-onboard flight log)")
    if run == 0 or abs(run) > len(runs):
        raise ReplayError(f"{where}: --run {run}: the log holds {len(runs)} run(s)")
    return runs[run - 1 if run > 0 else run]


def controller_config(start: dict[str, Any], where: str) -> ControllerConfig:
    fields = start.get("controller")
    if not isinstance(fields, dict):
        raise ReplayError(f"{where}: the start line has no controller settings (a log "
                          "written before the field kit cannot be replayed)")
    fields = dict(fields)
    try:
        fields["arrival"] = ArrivalTest(**fields["arrival"])
        if fields.get("inbound_ne") is not None:
            fields["inbound_ne"] = tuple(fields["inbound_ne"])
        return ControllerConfig(**fields)
    except (KeyError, TypeError, ValueError) as e:
        raise ReplayError(f"{where}: start line controller settings: {e}") from None


def view_of_flight(start: dict[str, Any], memory: str | Path | None, where: str
                   ) -> ViewHoming | None:
    """The flight's homing by view (its --method view or perfect-memory and memory, or
    `memory` instead), or None for a flight homed by the network alone."""
    method = start.get("method")
    if method not in MEMORY_METHODS:
        return None
    path = memory or start.get("memory_path")
    if not path:
        raise ReplayError(f"{where}: the flight homed by view but names no memory file "
                          "(give --memory)")
    try:
        return view_homing(load_view_memory(path), str(method),
                           adaptive_step=bool(start.get("adaptive_step", True)))
    except ViewMemoryError as e:
        raise ReplayError(str(e)) from None


def recorded_decision(rec: dict[str, Any]) -> Decision:
    sent = rec.get("command") or rec.get("would_send")
    decision = rec.get("decision") or (STEP if sent else HOLD)
    target = None
    if decision == STEP and sent:
        target = (float(sent["north_m"]), float(sent["east_m"]), float(sent["yaw_rad"]))
    return Decision(decision, rec.get("predicted_rad"), rec.get("confidence"),
                    rec.get("refusal"), target)


# --- deciding again ---------------------------------------------------------------------------


def replay_look(pipeline: Pipeline, image: Any, rec: dict[str, Any], history: LookHistory,
                cfg: ControllerConfig, view: ViewHoming | None = None) -> Decision:
    """The controller's decision for a recorded look (frame + telemetry), as in _homing."""
    from homing.deploy.engine import InferenceRefused
    from homing.deploy.unwarp import FrameError

    try:
        # the yaw the flight looked with (at the frame's capture time; older logs: telemetry's)
        look = pipeline.look(image, rec.get("frame_yaw_rad", rec["yaw_rad"]),
                             recorded_attitude(rec, "step line"))
    except (InferenceRefused, FrameError) as e:
        return Decision(HOLD, None, None, f"inference refused: {e}", None)
    origin = rec.get("step_from_ne")   # where the flight started its step (step_origin)
    d = decide_look(look, rec["north_m"], rec["east_m"], history, cfg,
                    None if origin is None else (float(origin[0]), float(origin[1])), view)
    target = None if d.plan is None else (d.plan.north_m, d.plan.east_m, d.plan.yaw_rad)
    return Decision(d.decision, look.relative_rad, look.confidence, d.refusal, target)


def replay_flight(folder: str | Path, model: str | Path,
                  cfg: ControllerConfig | None = None, threads: int = 1) -> list[Decision]:
    """The controller's decisions on a learning-flight folder (frames + poses, e.g. recorded
    by `homing-onboard record` while homing), in order: the same `decide_look` as a flight and
    as `replay_log`, for regression tests on recordings that have no flight log."""
    from homing.deploy.engine import InferenceEngine
    from homing.deploy.formats.learning_flight import read_flight

    flight = read_flight(folder)
    pipeline = Pipeline(flight.meta.lens, InferenceEngine(model, flight.meta.lens, threads))
    cfg = cfg or ControllerConfig()
    history = LookHistory()
    return [replay_look(pipeline, flight.frame(i), {"yaw_rad": p.yaw_rad, "north_m": p.north_m,
                                                   "east_m": p.east_m}, history, cfg)
            for i, p in enumerate(flight.poses)]


def compare(a: Decision, b: Decision, tolerance_deg: float = 0.0) -> tuple[float | None, bool]:
    """(angle difference in degrees, same decision?). Same = the same decision and, within
    `tolerance_deg` (0: exactly), the same angle, confidence and target."""
    if a.predicted_rad is None or b.predicted_rad is None:
        diff = None
        same_look = a.predicted_rad is None and b.predicted_rad is None
    else:
        diff = float(angular_error_deg(b.predicted_rad, a.predicted_rad))
        if tolerance_deg == 0:
            same_look = a.predicted_rad == b.predicted_rad and a.confidence == b.confidence
        else:
            same_look = (diff <= tolerance_deg
                         and abs((a.confidence or 0) - (b.confidence or 0)) <= 1e-3)
    if tolerance_deg == 0:
        same_target = a.target == b.target
    else:
        same_target = (a.target is None) == (b.target is None) and (
            a.target is None or b.target is None
            or math.dist(a.target[:2], b.target[:2]) <= 1e-3)
    return diff, a.decision == b.decision and same_look and same_target


def replay_log(log: str | Path, frames: str | Path | None = None,
               model: str | Path | None = None, calib: str | Path | None = None, *,
               run: int = -1, threads: int | None = None, min_confidence: float | None = None,
               tolerance_deg: float = 0.0, memory: str | Path | None = None,
               attitude_unwarp: bool | None = None) -> ReplayReport:
    """Replays one run of a flight log; defaults (frames folder, model, calibration, threads,
    controller settings, attitude compensation) come from the run's start line."""
    from homing.deploy.engine import InferenceEngine, ModelError

    where = str(log)
    try:
        records = read_log(log)
    except HomingLogError as e:
        raise ReplayError(str(e)) from None
    records = select_run(records, run, where)
    start = records[0]
    cfg = controller_config(start, where)
    if min_confidence is not None:
        import dataclasses

        cfg = dataclasses.replace(cfg, min_confidence=min_confidence)
    frames = frames or start.get("save_frames")
    if not frames:
        raise ReplayError(f"{where}: the flight saved no frames (fly with --save-frames DIR) "
                          "and no --frames was given")
    model_path = Path(model or start.get("model_path") or start["model"])
    calib_path = Path(calib or start.get("calib_path") or start["calib"])
    try:
        lens = load_calibration(calib_path)
        engine = InferenceEngine(model_path, lens, threads=threads or start.get("threads", 1))
        unwarp_lens = reduced_lens(lens, int(start.get("decode_reduction", 1)))
    except (CalibrationError, ModelError, ValueError) as e:
        raise ReplayError(str(e)) from None
    # the flight's own look (a log from before multi-gaze looks had one gaze)
    # (a log from before the attitude-compensated unwarp unwarped level)
    if attitude_unwarp is None:
        attitude_unwarp = bool(start.get("attitude_unwarp", False))
    pipeline = Pipeline(lens, engine, unwarp_lens=unwarp_lens, gazes=int(start.get("gazes", 1)),
                        attitude_unwarp=attitude_unwarp)
    view = view_of_flight(start, memory, where)
    history = LookHistory()
    rows = []
    steps = [r for r in records if r["event"] == "step"]
    for i, rec in enumerate(steps, start=1):
        original = recorded_decision(rec)
        name = rec.get("frame_file")
        replayed = diff = None
        same = True
        if name:
            try:
                image = FrameStore.load(frames, name)
            except HomingLogError as e:
                raise ReplayError(str(e)) from None
            try:
                replayed = replay_look(pipeline, image, rec, history, cfg, view)
            except ValueError as e:   # a bad roll_rad / pitch_rad
                raise ReplayError(f"{where} look {i}: {e}") from None
            diff, same = compare(original, replayed, tolerance_deg)
        rows.append(ReplayRow(i, int(rec.get("step", 0)), name, original, replayed, diff,
                              same))
    return ReplayReport(where, str(model_path), str(calib_path), rows,
                        summarize(rows, start, str(model_path)))


def summarize(rows: Sequence[ReplayRow], start: dict[str, Any], model: str) -> dict[str, Any]:
    rerun = [r for r in rows if r.replayed is not None]
    diffs = [r.angle_diff_deg for r in rerun if r.angle_diff_deg is not None]
    conf = [abs(r.original.confidence - r.replayed.confidence) for r in rerun
            if r.replayed is not None and r.original.confidence is not None
            and r.replayed.confidence is not None]
    changed = [r for r in rerun if r.replayed is not None
               and r.replayed.decision != r.original.decision]

    def first(kind: str, which: str) -> int | None:
        for r in rows:
            d = r.original if which == "original" else r.replayed
            if d is not None and d.decision == kind:
                return r.look
        return None

    return {
        "looks": len(rows), "replayed": len(rerun), "not_replayed": len(rows) - len(rerun),
        "identical": all(r.same for r in rerun),
        "differing": sum(not r.same for r in rerun), "decisions_changed": len(changed),
        "steps_to_holds": sum(r.original.decision == STEP and r.replayed.decision == HOLD
                              for r in changed if r.replayed is not None),
        "holds_to_steps": sum(r.original.decision == HOLD and r.replayed.decision == STEP
                              for r in changed if r.replayed is not None),
        "angle_diff_deg_max": max(diffs, default=None),
        "angle_diff_deg_mean": sum(diffs) / len(diffs) if diffs else None,
        "confidence_diff_max": max(conf, default=None),
        "first_difference_look": next((r.look for r in rerun if not r.same), None),
        "arrived_original_look": first(ARRIVED, "original"),
        "arrived_replay_look": first(ARRIVED, "replayed"),
        "same_model": str(Path(model).resolve()) == str(start.get("model_path")),
    }


# --- output -----------------------------------------------------------------------------------


def _cell(d: Decision | None) -> str:
    if d is None:
        return f"{'(no frame)':<30}"
    angle = "" if d.predicted_rad is None else f"{math.degrees(d.predicted_rad):+7.1f} deg"
    conf = "" if d.confidence is None else f"c {d.confidence:.2f}"
    return f"{d.decision:<8}{angle:>11} {conf:<7}"[:30].ljust(30)


def format_report(report: ReplayReport, only_differences: bool = False) -> str:
    lines = [f"replay of {report.log} with {report.model} ({report.calib})",
             f"{'look':>4} {'step':>4}  {'original':<30}  {'replay':<30}  {'d_angle':>7}"]
    for r in report.rows:
        if only_differences and r.same:
            continue
        mark = "" if r.same else "  <- differs"
        diff = "" if r.angle_diff_deg is None else f"{r.angle_diff_deg:7.2f}"
        lines.append(f"{r.look:>4} {r.step:>4}  {_cell(r.original)}  {_cell(r.replayed)}  "
                     f"{diff:>7}{mark}")
    s = report.summary
    verdict = ("identical decisions" if s["identical"] else
               f"{s['differing']} of {s['replayed']} looks differ ({s['decisions_changed']} "
               f"decisions changed: {s['steps_to_holds']} steps -> holds, "
               f"{s['holds_to_steps']} holds -> steps; first at look "
               f"{s['first_difference_look']})")
    lines.append(f"summary: {s['replayed']} looks replayed ({s['not_replayed']} without a "
                 f"frame), {verdict}")
    if s["angle_diff_deg_max"] is not None:
        lines.append(f"angle difference: mean {s['angle_diff_deg_mean']:.2f} deg, max "
                     f"{s['angle_diff_deg_max']:.2f} deg; confidence difference max "
                     f"{s['confidence_diff_max']:.3f}")
    lines.append(f"arrival: flight at look {s['arrived_original_look']}, replay at look "
                 f"{s['arrived_replay_look']}")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log", type=Path, required=True, help="the flight log (homing.jsonl)")
    p.add_argument("--frames", type=Path, default=None, metavar="DIR",
                   help="the flight's --save-frames folder (default: the one in the log)")
    p.add_argument("--model", type=Path, default=None,
                   help="the model to replay with (default: the flight's)")
    p.add_argument("--calib", type=Path, default=None,
                   help="the calibration to replay with (default: the flight's)")
    p.add_argument("--memory", type=Path, default=None, metavar="NPZ",
                   help="the view memory to replay a flight homed by view with (default: the "
                        "flight's)")
    p.add_argument("--run", type=int, default=-1,
                   help="which run of the log (1-based; -1: the last)")
    p.add_argument("--threads", type=int, default=None, help="inference threads (the flight's)")
    p.add_argument("--min-confidence", type=float, default=None,
                   help="decide with this confidence threshold instead of the flight's")
    p.add_argument("--tolerance-deg", type=float, default=0.0,
                   help="count angles within this as the same (0: exactly)")
    p.add_argument("--differences", action="store_true", help="list only differing looks")
    p.add_argument("--attitude-unwarp", dest="attitude_unwarp", action="store_const",
                   const=True, default=None,
                   help="compensate each look's recorded roll and pitch (default: as the "
                        "flight did)")
    p.add_argument("--no-attitude-unwarp", dest="attitude_unwarp", action="store_const",
                   const=False, help="unwarp level (default: as the flight did)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE",
                   help="also write the per-look comparison and summary as JSON")


def run(args: argparse.Namespace) -> int:
    if args.tolerance_deg < 0:
        raise UsageError(f"--tolerance-deg must be >= 0, got {args.tolerance_deg}")
    try:
        report = replay_log(args.log, args.frames, args.model, args.calib, run=args.run,
                            threads=args.threads, min_confidence=args.min_confidence,
                            tolerance_deg=args.tolerance_deg, memory=args.memory,
                            attitude_unwarp=args.attitude_unwarp)
    except (ReplayError, ValueError) as e:
        raise UsageError(str(e)) from None
    print(format_report(report, args.differences))
    if args.json is not None:
        args.json.write_text(json.dumps({"summary": report.summary, "log": report.log,
                                         "model": report.model, "calib": report.calib,
                                         "rows": [asdict(r) for r in report.rows]}, indent=1))
    return ExitCode.OK if report.identical else ExitCode.ERROR
