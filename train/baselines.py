"""The classic insect-navigation baselines beside the CNN, on the same views and locations
(`homing-eval baselines`, see train/baselines_cli.py):

- **perfect memory**: every learning-flight view kept as a ridf code; a look's home direction
  is the best-matching stored view's (deploy.view_memory.best_match: the RIDF minimum over all
  stored views and all turns), turned by the matched roll;
- **RIDF descent** (Zeil, Hofmann & Chahl 2003): go down the gradient of the rotation-invariant
  image difference to the nest view. The gradient is that of a plane fitted by least squares
  to the differences at the location and its neighbours (`plane_gradients`): on the unseen
  grid its 4 grid neighbours at +-spacing north and east (rendered as the grid is, so the fit
  is the central difference), on a flight the nearest flight locations, as many as it takes
  to span both directions. Onboard this is what a drone does over its last few looks (the
  differences of earlier looks reused, as deploy.refine's cone fit does); here every
  neighbour is an exact position, so the figure is the method's best case.
- the CNN (optional, `--run`): the run's BearingNet on the very same views.

Every view is at northward gaze (as the CNN is scored); views within the exclusion radius of
the nest are not scored (they still serve as neighbours).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.formats.view_memory import ViewMemory
from homing.deploy.ridf import References, references, view_code
from homing.deploy.view_memory import best_match, nest_difference
from homing.train.evaluate import ErrorStats, EvaluationError

FloatArray = NDArray[np.float64]

MIN_NEIGHBOURS: Final = 4    # the plane is fitted to the location and at least this many
MIN_SPREAD: Final = 0.3      # smaller / larger singular value of the neighbours' offsets


# --- RIDF descent: the gradient of the nest difference -----------------------------------


def fit_plane_gradient(offsets_ne: FloatArray, values: FloatArray) -> FloatArray:
    """(dD/dnorth, dD/deast) of the least-squares plane D = a + g . offset."""
    a = np.column_stack([np.ones(len(offsets_ne)), offsets_ne])
    coef, *_ = np.linalg.lstsq(a, np.asarray(values, dtype=np.float64), rcond=None)
    return coef[1:]


def neighbourhood(positions_ne: FloatArray, i: int, min_neighbours: int = MIN_NEIGHBOURS,
                  min_spread: float = MIN_SPREAD) -> NDArray[np.int64]:
    """Location i and its nearest others, the fewest (at least `min_neighbours`) whose offsets
    span both directions (singular-value ratio >= min_spread): along a spiral the nearest
    locations lie on one line, and a plane through a line has no gradient across it. All
    locations when no smaller set spans them that well; an error if even they lie on a line."""
    d = np.hypot(*(positions_ne - positions_ne[i]).T)
    order = np.argsort(d, kind="stable")

    def spread(sel: NDArray[np.int64]) -> float:
        s = np.linalg.svd(positions_ne[sel] - positions_ne[sel].mean(axis=0), compute_uv=False)
        return float(s[1] / s[0]) if len(s) == 2 and s[0] > 0 else 0.0

    for k in range(min_neighbours + 1, len(order) + 1):
        if spread(order[:k]) >= min_spread:
            return order[:k]
    if spread(order) > 1e-6:
        return order
    raise EvaluationError(f"RIDF descent: the {len(positions_ne)} locations do not span two "
                          f"directions around {positions_ne[i].tolist()}")


def plane_gradients(positions_ne: FloatArray, values: FloatArray,
                    at: Iterable[int] | None = None) -> FloatArray:
    """(len(at), 2) gradients of `values` at the locations `at` (default all)."""
    idx = range(len(positions_ne)) if at is None else at
    out = []
    for i in idx:
        sel = neighbourhood(positions_ne, int(i))
        out.append(fit_plane_gradient(positions_ne[sel] - positions_ne[i], values[sel]))
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def descent_relative_rad(gradients_ne: FloatArray, gaze_yaw_rad: FloatArray) -> FloatArray:
    """Downhill (-gradient) as an angle relative to the gaze (clockwise positive)."""
    g = np.asarray(gradients_ne, dtype=np.float64)
    bearing = np.arctan2(-g[:, 1], -g[:, 0])
    return np.asarray(cv.relative_home_angle(bearing, gaze_yaw_rad))


# --- perfect memory ------------------------------------------------------------------------


def perfect_memory_relative_rad(codes: Iterable[NDArray], memory: ViewMemory) -> FloatArray:
    """Per code, the home direction relative to its gaze from the best-matching stored view."""
    return np.array([best_match(c, memory).relative_rad for c in codes], dtype=np.float64)


# --- per view: what the baselines need of each evaluation view ----------------------------


@dataclass
class ViewScores:
    """Filled batch by batch: per view the perfect-memory answer, the nest difference and
    (with a CNN) the network's output."""

    memory: ViewMemory
    model: Any = None
    pm_rel_rad: list[float] = field(default_factory=list)
    nest_diff: list[float] = field(default_factory=list)
    cnn_xy: list[FloatArray] = field(default_factory=list)
    gazes: int = 1                # also the CNN's K-gaze look when K > 1
    cnn_k_xy: list[FloatArray] = field(default_factory=list)
    samples: list[NDArray[np.uint8]] = field(default_factory=list)  # views kept for timing
    keep_samples: int = 0
    # the memory's codes prepared once for every view's RIDF (ridf.references)
    _refs: References = field(init=False, repr=False)
    _nest_ref: References = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._refs = references(self.memory.codes)
        self._nest_ref = self._refs.take(np.array([self.memory.nest_index()]))

    def add(self, batch: NDArray[np.uint8]) -> None:
        for pano in batch:
            code = view_code(pano)
            self.pm_rel_rad.append(best_match(code, self.memory, self._refs).relative_rad)
            self.nest_diff.append(nest_difference(code, self.memory, self._nest_ref))
            if len(self.samples) < self.keep_samples:
                self.samples.append(np.array(pano))
        if self.model is not None and len(batch):
            from homing.train.evaluate import predict_batches

            if self.gazes == 1:
                self.cnn_xy.append(predict_batches(self.model, [batch]))
            else:
                from homing.train.evaluate import predict_gaze_batches

                one, k = predict_gaze_batches(self.model, [batch], self.gazes)
                self.cnn_xy.append(one)
                self.cnn_k_xy.append(k)

    def cnn_output(self, k_gazes: bool = False) -> FloatArray:
        parts = self.cnn_k_xy if k_gazes else self.cnn_xy
        return np.concatenate(parts) if parts else np.zeros((0, 2))


# --- the table -----------------------------------------------------------------------------


@dataclass(frozen=True)
class BaselineRow:
    method: str
    errors_deg: FloatArray
    memory_bytes: int
    time_per_look_ms: float      # median wall time
    time_per_look_cpu_ms: float  # median CPU time of the calling thread
    time_looks: int
    note: str = ""

    def as_dict(self, by_distance: list[dict[str, float]] | None = None) -> dict[str, Any]:
        s = ErrorStats.of(self.errors_deg)
        doc: dict[str, Any] = {
            "method": self.method, "error_deg_mean": s.mean_deg, "error_deg_std": s.std_deg,
            "error_deg_median": s.median_deg, "count": s.count,
            "memory_bytes": self.memory_bytes, "time_per_look_ms": self.time_per_look_ms,
            "time_per_look_cpu_ms": self.time_per_look_cpu_ms, "time_looks": self.time_looks,
            "note": self.note}
        if by_distance is not None:
            doc["error_by_distance"] = by_distance
        return doc


def median_time_ms(look: Callable[[NDArray[np.uint8]], Any], views: list[NDArray[np.uint8]]
                   ) -> tuple[float, float]:
    """(median wall time, median CPU time of this thread) of one look over the views, in ms,
    after one warm-up, with cv2 on one thread. The CPU time is immune to other processes
    preempting this one on a shared machine; wall time is what a vehicle would wait."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        look(views[0])
        wall, cpu = [], []
        for v in views:
            t0, c0 = time.perf_counter(), time.thread_time()
            look(v)
            cpu.append(time.thread_time() - c0)
            wall.append(time.perf_counter() - t0)
    finally:
        cv2.setNumThreads(threads)
    return float(np.median(wall) * 1e3), float(np.median(cpu) * 1e3)


def table_markdown(rows: list[dict[str, Any]], where: str) -> str:
    lines = [f"Home-direction error at northward gaze on {where}.", "",
             "| method | error [deg] mean +- std | median | views | memory onboard | "
             "time per look, 1 core: CPU (wall) | convergence point from nest | catchment |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        off, catch = r.get("convergence_offset_m"), r.get("catchment_fraction")
        lines.append(f"| {r['method']} | {r['error_deg_mean']:.2f} +- {r['error_deg_std']:.2f} "
                     f"| {r['error_deg_median']:.2f} | {r['count']} | "
                     f"{human_bytes(r['memory_bytes'])} | {r['time_per_look_cpu_ms']:.2f} ms "
                     f"({r['time_per_look_ms']:.2f} ms) | "
                     f"{'-' if off is None else f'{off:.2f} m'} | "
                     f"{'-' if catch is None else f'{100 * catch:.0f}%'} |")
    return "\n".join(lines) + "\n"


def human_bytes(n: int) -> str:
    if n < 1024:
        return f"{n} B"
    if n < 1024 ** 2:
        return f"{n / 1024:.1f} kB"
    return f"{n / 1024 ** 2:.2f} MB"


def nest_only(memory: ViewMemory) -> ViewMemory:
    """The one view RIDF descent keeps onboard: the nest's."""
    i = memory.nest_index()
    return ViewMemory(memory.codes[i:i + 1], memory.offsets_ne_m[i:i + 1],
                      memory.gaze_yaw_rad[i:i + 1], memory.calibration_hash,
                      {**memory.meta, "views": 1})
