"""One onboard homing step in memory: a 1080 px BGR frame -> StepPlan (the setpoint), no
decode, no SITL, no MAVLink: what the controller runs per look (deploy/controller.py).

    .venv/bin/python bench/run.py step

Setup: the forest world (seed 1) rendered through the 1080 px SITL lens at 1 m from the nest
(a real BGR donut frame); a BearingNet with seeded random weights (the speed does not depend
on them) exported in-process by train.export as int8 in its default scheme (what `make demo`
ships); InferenceEngine(threads=1); OpenCV on one thread (cv2.setNumThreads(1)) unless named.
A step is telemetry_refusal -> Pipeline.look -> step_origin -> decide_look (arrival test over
a full window of earlier looks, which says "not home") -> StepPlan, as the controller does it.
Calls of the figures compared with each other are interleaved, one of each per round, so that
the shared machine's load falls on all of them alike (the OpenCV-threads figure is timed apart,
see run()).

Figures (median and p99 over ROUNDS rounds, ms; issue 14's goals: <= 2.5 ms at one gaze,
<= 4 ms at K gazes):
  onboard_step_ms              the step at one gaze; baseline: the sum of its stages' medians
                               (gray + unwarp + infer + decide), same run
  onboard_step_whole_gray_ms   the path before issue 14's pipeline change, same run: the whole
                               BGR frame converted to gray, then the same step
  onboard_step_k9_ms           the step as a multi-gaze look of K = 9 (engine.infer_gazes)
  onboard_step_cv2_threads_ms  the step with OpenCV's default thread count (what
                               homing-onboard runs with: it does not set one), here
                               cv2.getNumberOfCPUs() threads for the unwarp
  onboard_step_gray_ms, onboard_step_unwarp_ms, onboard_step_infer_ms: the stages of
                               onboard_step_ms (Look.timings_ms: gray = frame check + the
                               window's conversion, unwarp = the remap)
  onboard_step_decide_ms       telemetry_refusal + step_origin + decide_look + StepPlan
  onboard_step_view_far_ms     the step homed by view (--memory, docs/homing.md) 2 m from the
                               nest: the nest ratio and perfect memory's best match over the
                               spiral's 100 views (the adaptive step)
  onboard_step_view_near_ms    the same 0.3 m from the nest: the look is localised against the
                               views within 1.5 m of the nest
  onboard_step_cpu_ms, onboard_step_whole_gray_cpu_ms, onboard_step_view_far_cpu_ms,
  onboard_step_view_near_cpu_ms: those in thread CPU time
                               (time.thread_time, interleaved): what a dedicated core would
                               see when the benchmark machine is shared
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from _timing import figure, interleaved_ms

from homing.deploy import conventions as cv
from homing.deploy.controller import ControllerConfig
from homing.deploy.decisions import (
    LookHistory,
    StepPlan,
    decide_look,
    step_origin,
    telemetry_refusal,
)
from homing.deploy.engine import InferenceEngine
from homing.deploy.formats.view_memory import ViewMemory
from homing.deploy.pipeline import Look, Pipeline
from homing.deploy.refine import ViewHoming
from homing.deploy.ridf import view_code
from homing.deploy.unwarp import to_gray
from homing.sitl.patterns import spiral_offsets
from homing.sitl.render import CameraPose, Renderer, default_lens
from homing.sitl.world import build_world
from homing.train.export import export_onnx
from homing.train.model import BearingNet

ROUNDS = 400
WARMUP = 20
GAZES = 9
CFG = ControllerConfig(min_confidence=0.0)  # random weights: every look is a step


@dataclass(frozen=True)
class _Telemetry:
    """A fresh GUIDED telemetry snapshot (decisions.TelemetryLike)."""

    north_m: float = 1.0
    east_m: float = 0.0
    down_m: float = -1.9
    yaw_rad: float = 0.3
    mode: str = "GUIDED"
    armed: bool = True
    origin_known: bool = True
    position_age_s: float = 0.05
    link_ok: bool = True


def _history() -> LookHistory:
    """A full arrival window but one of looks 1 m apart: the test runs and says not home."""
    n = CFG.arrival.window - 1
    return LookHistory([(float(i), 0.0) for i in range(n)], [0.0] * n, [0.5] * n)


def _decide(look: Look, tel: _Telemetry, history: LookHistory) -> StepPlan:
    if telemetry_refusal(tel, CFG.max_position_age_s) is not None:
        raise RuntimeError("telemetry refused")
    origin, _ = step_origin((tel.north_m, tel.east_m), (tel.north_m, tel.east_m - 0.02),
                            CFG.step_origin_tol_m)
    decided = decide_look(look, tel.north_m, tel.east_m, history, CFG, origin)
    for values in (history.points_ne, history.bearings_rad, history.confidences):
        del values[-1]  # this look: the next step sees the same window
    if decided.plan is None:
        raise RuntimeError(f"the look was not a step: {decided}")
    return decided.plan


def _model(lens, folder: Path) -> Path:
    torch.manual_seed(0)
    state = {k: v.detach().numpy() for k, v in BearingNet().state_dict().items()}
    path = folder / "int8.onnx"
    export_onnx(state, lens, path, dataset=None, training={"source": "bench"}, int8=True)
    return path


def _view(world, lens) -> ViewHoming:
    """The spiral's 100 views as a view memory (rendered panoramas at northward yaw)."""
    renderer = Renderer(world, lens)
    nest = np.asarray(world.nest_enu_m, dtype=np.float64)
    offsets = spiral_offsets()
    codes = np.stack([view_code(renderer.panorama(CameraPose(
        *(nest + cv.enu_from_ned(o)), 0.0))) for o in offsets])
    return ViewHoming.from_memory(ViewMemory(codes, offsets.astype(np.float64),
                                             np.zeros(len(offsets)), "bench"))


def _frame_at(world, lens, offset_ne: tuple[float, float]) -> np.ndarray:
    nest = np.asarray(world.nest_enu_m, dtype=np.float64)
    return Renderer(world, lens).raw(CameraPose(*(nest + cv.enu_from_ned(offset_ne)), 0.3))


def run() -> dict[str, dict]:
    torch.set_num_threads(1)
    cv2_default = cv2.getNumThreads()
    world = build_world("forest", seed=1)
    lens = default_lens(1080)
    frame = Renderer(world, lens).raw(CameraPose(world.nest_enu_m[0] + 1.0,
                                                 world.nest_enu_m[1], 0.3))
    tel = _Telemetry()
    with tempfile.TemporaryDirectory() as tmp:
        engine = InferenceEngine(_model(lens, Path(tmp)), lens, threads=1)
    one, many = Pipeline(lens, engine), Pipeline(lens, engine, gazes=GAZES)
    history = _history()
    view = _view(world, lens)
    far, near = _frame_at(world, lens, (2.0, 0.0)), _frame_at(world, lens, (0.2, -0.2))

    # far out a network step, or the memory veto's (the bench's network is untrained)
    FAR_MODES = ("network", "memory")  # noqa: N806

    def view_step(image: np.ndarray, modes: tuple[str, ...]) -> None:
        look = one.look(image, tel.yaw_rad)
        origin, _ = step_origin((tel.north_m, tel.east_m), None, CFG.step_origin_tol_m)
        decided = decide_look(look, tel.north_m, tel.east_m, LookHistory(), CFG, origin, view)
        if decided.plan is None or (decided.view or {}).get("mode") not in modes:
            raise RuntimeError(f"the look by view was not a {' or '.join(modes)} step: "
                               f"{decided}")
    stages: dict[str, list[float]] = {"gray": [], "unwarp": [], "infer": [], "decide": []}

    def step(pipeline: Pipeline = one, image: np.ndarray = frame, record: bool = False) -> None:
        look = pipeline.look(image, tel.yaw_rad)
        t0 = time.perf_counter()
        _decide(look, tel, history)
        if record:
            for key in ("gray", "unwarp", "infer"):
                stages[key].append(look.timings_ms[key])
            stages["decide"].append((time.perf_counter() - t0) * 1e3)

    def with_cv2_threads() -> None:
        cv2.setNumThreads(cv2_default)
        try:
            step()
        finally:
            cv2.setNumThreads(1)

    cv2.setNumThreads(1)
    try:
        times = interleaved_ms({
            "step": lambda: step(record=True),
            "whole_gray": lambda: step(image=to_gray(frame)),
            "k9": lambda: step(many),
            "view_far": lambda: view_step(far, FAR_MODES),
            "view_near": lambda: view_step(near, ("localised",)),
        }, ROUNDS, WARMUP)
        # on its own: a call that waits for OpenCV's workers sleeps, and on a loaded machine
        # the scheduler then favours whichever call comes next (measured: 2.8 against 6.4 ms)
        times.update(interleaved_ms({"cv2_threads": with_cv2_threads}, ROUNDS, WARMUP))
        cpu = interleaved_ms({"step": step, "whole_gray": lambda: step(image=to_gray(frame)),
                              "view_far": lambda: view_step(far, FAR_MODES),
                              "view_near": lambda: view_step(near, ("localised",))},
                             ROUNDS, WARMUP, clock=time.thread_time)
    finally:
        cv2.setNumThreads(cv2_default)
    stage_fig = {k: figure(v[-ROUNDS:]) for k, v in stages.items()}
    step_fig = figure(times["step"], baseline=math.fsum(f["median"] for f in stage_fig.values()))
    return {
        "onboard_step_ms": step_fig,
        "onboard_step_whole_gray_ms": figure(times["whole_gray"]),
        f"onboard_step_k{GAZES}_ms": figure(times["k9"]),
        "onboard_step_cv2_threads_ms": figure(times["cv2_threads"]),
        "onboard_step_view_far_ms": figure(times["view_far"]),
        "onboard_step_view_near_ms": figure(times["view_near"]),
        "onboard_step_cpu_ms": figure(cpu["step"]),
        "onboard_step_whole_gray_cpu_ms": figure(cpu["whole_gray"]),
        "onboard_step_view_far_cpu_ms": figure(cpu["view_far"]),
        "onboard_step_view_near_cpu_ms": figure(cpu["view_near"]),
        **{f"onboard_step_{k}_ms": f for k, f in stage_fig.items()},
    }
