"""Pose series: a pose at a frame's capture time from timestamped telemetry samples, and the
spacing rule that keeps a frame. Shared by `homing-onboard record` (live telemetry) and
`homing-train import` (a flight log), so that a recorded and an imported flight pick and place
their frames alike. Pure functions."""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass

from homing.deploy.conventions import wrap_angle
from homing.deploy.formats.learning_flight import FlightPose

# A frame between two telemetry samples further apart than this gets no pose: the autopilot's
# messages come at about 20 Hz, so a longer gap is a dropout, not motion to interpolate over.
MAX_GAP_S = 0.25

@dataclass(frozen=True)
class Sample:
    t_s: float
    value: tuple[float, ...]


def interpolate(samples: Sequence[Sample], t_s: float, max_gap_s: float,
                angle_index: int | None = None, times: Sequence[float] | None = None
                ) -> tuple[float, ...] | None:
    """Linear interpolation of a sample series (sorted by time) at `t_s`; None unless `t_s`
    is bracketed by samples at most `max_gap_s` apart (or hits one within 1 ms). Component
    `angle_index` is an angle: interpolated along the shorter arc and wrapped. `times`: the
    samples' times, if the caller keeps them (a long log: one bisection per call, not a copy)."""
    if times is None:
        times = [s.t_s for s in samples]
    i = bisect.bisect_left(times, t_s)
    for j in (i - 1, i):
        if 0 <= j < len(samples) and abs(times[j] - t_s) <= 1e-3:
            return samples[j].value
    if i == 0 or i == len(samples):
        return None
    a, b = samples[i - 1], samples[i]
    if b.t_s - a.t_s > max_gap_s:
        return None
    w = (t_s - a.t_s) / (b.t_s - a.t_s)
    out = []
    for k, (va, vb) in enumerate(zip(a.value, b.value, strict=True)):
        if k == angle_index:
            out.append(float(wrap_angle(va + w * float(wrap_angle(vb - va)))))
        else:
            out.append(va + w * (vb - va))
    return tuple(out)


def far_enough(pose: FlightPose, last: FlightPose | None, min_spacing_m: float) -> bool:
    """Keep a frame only `min_spacing_m` (3-D) from the last kept one (0: keep all)."""
    if last is None or min_spacing_m <= 0:
        return True
    return math.dist((pose.north_m, pose.east_m, pose.down_m),
                     (last.north_m, last.east_m, last.down_m)) >= min_spacing_m
