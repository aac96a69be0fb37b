"""`--sync-offset auto`: where the video starts on the autopilot's boot clock, found from the
motion seen in both.

A panoramic camera measures its own yaw: between two frames the panorama turns by the vehicle's
yaw change (phase correlation along the azimuth, to a fraction of a 0.2 deg column). The
offset S (t_log = t_video + S) is the one at which the log's yaw changes over the same frame
intervals match the video's best, by least squares over a coarse then a fine grid of S. A flight
flown at one yaw has nothing to turn; then the frame-to-frame image change (the RIDF minimum
itself, which grows with the distance flown between frames) is matched to the log's
displacement, by correlation. The residual says how well the two agree at the chosen S: the
RMS yaw-step mismatch in degrees per frame interval, or the correlation.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from homing.deploy.lens import LensModel
from homing.deploy.panorama_motion import azimuth_rows, yaw_step_deg
from homing.deploy.pose_series import Sample
from homing.deploy.ridf import best_turn, ridf, view_code
from homing.deploy.unwarp import Unwarper, to_gray
from homing.train.importer import FlightImportError

MIN_OVERLAP: Final = 0.5        # of the video's frame intervals, inside the log at a candidate S
MIN_YAW_SD_DEG: Final = 0.5     # per frame interval: below it the video has no turn to align
DISTINCT: Final = 0.5           # the best cost must be below this fraction of the median one
FINE_STEPS: Final = 40          # fine grid points across one coarse step either side


@dataclass(frozen=True)
class VideoMotion:
    """Per frame interval k -> k + 1 of a video: its times and what the camera saw."""

    times_s: NDArray[np.float64]      # (n,) frame times in the video
    yaw_step_deg: NDArray[np.float64]  # (n - 1,) yaw change, NED (clockwise +)
    change: NDArray[np.float64]       # (n - 1,) RIDF minimum between the two frames


@dataclass(frozen=True)
class Sync:
    offset_s: float
    method: str             # "yaw" or "motion"
    residual: float         # yaw: RMS yaw-step mismatch, deg; motion: 1 - correlation
    intervals: int          # frame intervals compared at offset_s

    def as_dict(self) -> dict[str, object]:
        key = "residual_deg" if self.method == "yaw" else "residual_1_minus_r"
        return {"offset_s": round(self.offset_s, 4), "method": self.method,
                key: round(self.residual, 4), "intervals": self.intervals}


def video_motion(open_frames: Callable[[], Iterable[tuple[int, float, NDArray[np.uint8]]]],
                 lens: LensModel) -> VideoMotion:
    """The motion of every frame interval of a video: (index, time, frame) tuples, read twice.
    The first pass finds what does not turn with the vehicle (the unwarp's pixel-grid pattern,
    vignetting, the vehicle's own legs in view), which would pull every yaw step towards 0;
    the second measures the steps with it removed."""
    unwarp = Unwarper(lens)
    total, count = None, 0
    for _, _, frame in open_frames():
        rows = azimuth_rows(unwarp(to_gray(frame)))
        total = rows.astype(np.float64) if total is None else total + rows
        count += 1
    if total is None or count < 3:
        raise FlightImportError(f"--sync-offset auto: {count} frame(s); aligning needs 3")
    static = (total / count).astype(np.float32)
    times, yaw, change = [], [], []
    previous: tuple[NDArray, NDArray] | None = None
    for _, t_s, frame in open_frames():
        pano = unwarp(to_gray(frame))
        now = (azimuth_rows(pano) - static, view_code(pano))
        if previous is not None:
            yaw.append(yaw_step_deg(now[0], previous[0]))
            _, diff = best_turn(ridf(now[1], previous[1]))
            change.append(float(diff[0]))
        times.append(t_s)
        previous = now
    return VideoMotion(np.asarray(times), np.asarray(yaw), np.asarray(change))


@dataclass(frozen=True)
class LogSeries:
    """A log's positions and unwrapped yaw as arrays (np.interp needs them so)."""

    pos_t: NDArray[np.float64]
    pos: NDArray[np.float64]          # (m, 3)
    yaw_t: NDArray[np.float64]
    yaw_deg: NDArray[np.float64]      # unwrapped

    def yaw_steps(self, t0: NDArray, t1: NDArray) -> NDArray[np.float64]:
        inside = (t0 >= self.yaw_t[0]) & (t1 <= self.yaw_t[-1])
        steps = np.interp(t1, self.yaw_t, self.yaw_deg) - np.interp(t0, self.yaw_t, self.yaw_deg)
        return np.where(inside, steps, np.nan)

    def displacements(self, t0: NDArray, t1: NDArray) -> NDArray[np.float64]:
        inside = (t0 >= self.pos_t[0]) & (t1 <= self.pos_t[-1])
        p0 = np.stack([np.interp(t0, self.pos_t, self.pos[:, i]) for i in range(3)], axis=1)
        p1 = np.stack([np.interp(t1, self.pos_t, self.pos[:, i]) for i in range(3)], axis=1)
        return np.where(inside, np.linalg.norm(p1 - p0, axis=1), np.nan)


def log_series(positions: Iterable[Sample], yaws: Iterable[Sample]) -> LogSeries:
    """From a PoseLog's samples."""
    pos = list(positions)
    yaw = list(yaws)
    return LogSeries(np.array([s.t_s for s in pos]), np.array([s.value[:3] for s in pos]),
                     np.array([s.t_s for s in yaw]),
                     np.degrees(np.unwrap(np.array([s.value[0] for s in yaw]))))


def _cost(motion: VideoMotion, log: LogSeries, offset_s: float, method: str
          ) -> tuple[float, int]:
    t0, t1 = motion.times_s[:-1] + offset_s, motion.times_s[1:] + offset_s
    if method == "yaw":
        steps = log.yaw_steps(t0, t1)
        ok = np.isfinite(steps)
        if ok.sum() < MIN_OVERLAP * len(steps):
            return math.inf, int(ok.sum())
        return float(np.sqrt(np.mean((steps[ok] - motion.yaw_step_deg[ok]) ** 2))), int(ok.sum())
    moved = log.displacements(t0, t1)
    ok = np.isfinite(moved)
    if ok.sum() < max(3, MIN_OVERLAP * len(moved)) or np.ptp(moved[ok]) == 0:
        return math.inf, int(ok.sum())
    r = float(np.corrcoef(moved[ok], motion.change[ok])[0, 1])
    return (1.0 - r if math.isfinite(r) else math.inf), int(ok.sum())


def find_offset(motion: VideoMotion, log: LogSeries) -> Sync:
    """The offset with the least cost over every S that puts half the video inside the log."""
    method = "yaw" if np.std(motion.yaw_step_deg) >= MIN_YAW_SD_DEG else "motion"
    span = motion.times_s[-1] - motion.times_s[0]
    lo = min(log.pos_t[0], log.yaw_t[0]) - motion.times_s[0] - span
    hi = max(log.pos_t[-1], log.yaw_t[-1]) - motion.times_s[0]
    step = float(np.median(np.diff(motion.times_s))) / 2
    coarse = np.arange(lo, hi + step, step)
    costs = np.array([_cost(motion, log, s, method)[0] for s in coarse])
    if not np.isfinite(costs).any():
        raise FlightImportError(
            f"--sync-offset auto: the video ({span:.1f} s) and the log "
            f"({log.pos_t[0]:.1f}..{log.pos_t[-1]:.1f} s) overlap by less than half the video "
            f"at every offset")
    finite = costs[np.isfinite(costs)]
    if not finite.min() < DISTINCT * np.median(finite):
        raise FlightImportError(
            f"--sync-offset auto: no offset stands out (best {method} cost {finite.min():.3g}, "
            f"median {np.median(finite):.3g}): the motion is too even to align (a steady turn "
            f"or none); give --sync-offset S")
    best = coarse[int(np.nanargmin(costs))]
    fine = np.linspace(best - step, best + step, 2 * FINE_STEPS + 1)
    results = [_cost(motion, log, s, method) for s in fine]
    i = int(np.argmin([c for c, _ in results]))
    return Sync(float(fine[i]), method, results[i][0], results[i][1])
