"""Near-home refinement and arrival by view (issue 16): the nest view's rotational image
difference (RIDF) as the arrival test, and its descent for the last metre.

The network's home-vector field has a sink a few decimetres from the nest (the learning
flight's views near the nest are few and one-sided), and its confidence collapses there, so
neither its bearing nor its confidence can say "home". The nest view can: its RIDF minimum
grows monotonically with the distance from the nest over the first metre or two (Zeil et al.
2003). So, per look:

- the difference D to the nest view, in units of D1, the median difference of the learning
  flight's views about 1 m from the nest (`calibrate`: a familiarity scale for this place);
- D <= `arrive_ratio` * D1: home;
- D <= `near_ratio` * D1: near home; the nest is where a cone D = b + k |p - c| fits the
  recent near-home looks (their odometry positions p and differences D) best; the
  fit's apex c is the step's target, the network's bearing breaking the mirror ambiguity of
  looks taken along a line;
- farther: the network's step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.formats.view_memory import ViewMemory, ViewMemoryError
from homing.deploy.ridf import best_turn, ridf, view_code
from homing.deploy.view_memory import best_match, nest_difference


@dataclass(frozen=True)
class ViewCalibration:
    """The nest difference of the learning flight's views about 1 m from the nest."""

    d1: float
    views: int


def calibrate(memory: ViewMemory, band_m: tuple[float, float] = (0.7, 1.3)) -> ViewCalibration:
    nest = memory.nest_index()
    d = memory.distances_m
    use = (d >= band_m[0]) & (d <= band_m[1])
    if not use.any():
        raise ViewMemoryError(f"view memory: no view {band_m[0]}-{band_m[1]} m from the nest "
                              f"to scale the nest difference by")
    _, diffs = best_turn(ridf(memory.codes[nest], memory.codes[use]))
    return ViewCalibration(float(np.median(diffs)), int(use.sum()))


@dataclass(frozen=True)
class RefineConfig:
    arrive_ratio: float = 0.33
    near_ratio: float = 0.7
    window: int = 8              # near-home looks the cone is fitted to
    min_looks: int = 3
    max_step_m: float = 0.25
    search_m: float = 1.0        # apex candidates within this of the look
    grid_m: float = 0.02
    prior_weight: float = 0.02   # residual units per (1 - cos) off the network's bearing
    far_fraction: float = 0.5    # far from home, step this fraction of the distance estimate
    max_far_step_m: float = 0.9   # under the bridge's 1 m step limit


@dataclass
class RefineState:
    points_ne: list[tuple[float, float]] = field(default_factory=list)
    ratios: list[float] = field(default_factory=list)


def fit_apex(points_ne: NDArray, ratios: NDArray, here_ne: NDArray, bearing_rad: float,
             cfg: RefineConfig) -> tuple[NDArray[np.float64], float]:
    """The apex c of D = b + k |p - c| (k > 0, b >= 0) that fits the looks best, with a
    penalty on apexes off the network's bearing; (c, rms residual)."""
    span = np.arange(-cfg.search_m, cfg.search_m + 1e-9, cfg.grid_m)
    cn, ce = np.meshgrid(here_ne[0] + span, here_ne[1] + span, indexing="ij")
    cands = np.stack([cn.ravel(), ce.ravel()], axis=1)                     # (C, 2)
    r = np.hypot(cands[:, None, 0] - points_ne[None, :, 0],
                 cands[:, None, 1] - points_ne[None, :, 1])                # (C, N)
    y = ratios[None, :]
    rm, ym = r.mean(axis=1, keepdims=True), y.mean(axis=1, keepdims=True)
    var = ((r - rm) ** 2).sum(axis=1, keepdims=True)
    k = np.where(var > 1e-12, ((r - rm) * (y - ym)).sum(axis=1, keepdims=True)
                 / np.maximum(var, 1e-12), 0.0)
    k = np.maximum(k, 0.0)
    b = np.maximum(ym - k * rm, 0.0)
    res = np.sqrt(((b + k * r - y) ** 2).mean(axis=1))
    heading = np.arctan2(cands[:, 1] - here_ne[1], cands[:, 0] - here_ne[0])
    off = 1.0 - np.cos(heading - bearing_rad)
    score = res + cfg.prior_weight * off
    i = int(np.argmin(score))
    return cands[i], float(res[i])


@dataclass(frozen=True)
class RefineDecision:
    arrived: bool
    yaw_rad: float
    target_ne: tuple[float, float]
    mode: str                  # "network", "descent" or "arrived"
    ratio: float


def refine_step(here_ne: tuple[float, float], gaze_yaw_rad: float, relative_rad: float,
                nest_difference: float, cal: ViewCalibration, state: RefineState,
                cfg: RefineConfig, step_m: float, distance_m: float | None = None,
                origin_ne: tuple[float, float] | None = None) -> RefineDecision:
    """One look's decision: arrived, a descent step towards the fitted nest, or the
    network's step (`distance_m`: a range estimate for an adaptive step; None: `step_m`).
    The look was taken at `here_ne` (the fit uses it); the step starts at `origin_ne`
    (decisions.step_origin's choice; None: here)."""
    ratio = nest_difference / cal.d1
    bearing = float(cv.wrap_angle(gaze_yaw_rad + relative_rad))
    here = np.asarray(here_ne, dtype=np.float64)
    if ratio <= cfg.arrive_ratio:
        return RefineDecision(True, gaze_yaw_rad, (float(here[0]), float(here[1])),
                              "arrived", ratio)
    if ratio <= cfg.near_ratio:
        state.points_ne.append((float(here[0]), float(here[1])))
        state.ratios.append(ratio)
    pts = np.asarray(state.points_ne[-cfg.window:], dtype=np.float64).reshape(-1, 2)
    near = ratio <= cfg.near_ratio and len(pts) >= cfg.min_looks
    apex = here
    if near:
        apex, _ = fit_apex(pts, np.asarray(state.ratios[-cfg.window:]), here, bearing, cfg)
        yaw, length, mode = bearing, 0.0, "descent"
    else:
        yaw, length, mode = bearing, step_m, "network"
        if distance_m is not None:
            length = float(np.clip(cfg.far_fraction * distance_m, step_m, cfg.max_far_step_m))
    start = here if origin_ne is None else np.asarray(origin_ne, dtype=np.float64)
    if mode == "descent":   # aim at the apex from where the step starts
        vec = apex - start
        dist = float(np.hypot(*vec))
        yaw = math.atan2(vec[1], vec[0]) if dist > 1e-6 else yaw
        length = min(dist, cfg.max_step_m)
    target = start + length * np.array([math.cos(yaw), math.sin(yaw)])
    return RefineDecision(False, float(cv.wrap_angle(yaw)), (float(target[0]), float(target[1])),
                          mode, ratio)


@dataclass(frozen=True)
class ViewHoming:
    """What a look needs to be decided by view: the memory, its scale and the rules."""

    memory: ViewMemory
    calibration: ViewCalibration
    config: RefineConfig = field(default_factory=RefineConfig)
    adaptive_step: bool = True     # False: the fixed --step-m far from home

    @classmethod
    def from_memory(cls, memory: ViewMemory, config: RefineConfig | None = None,
                    adaptive_step: bool = True) -> ViewHoming:
        return cls(memory, calibrate(memory), config or RefineConfig(), adaptive_step)


@dataclass(frozen=True)
class ViewEvidence:
    nest_difference: float
    match_distance_m: float    # the best-matching stored view's distance from the nest


def view_evidence(view: ViewHoming, panorama: NDArray) -> ViewEvidence:
    code = view_code(panorama)
    return ViewEvidence(nest_difference(code, view.memory),
                        best_match(code, view.memory).distance_m)
