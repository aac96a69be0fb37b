"""Scoring a trained network on the evaluation grid: the grid itself, its predictions and
the convergence of the predicted home-vector field, and the landmark-array comparison (does
the prediction turn with the array?)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray

from homing.deploy.conventions import wrap_angle
from homing.deploy.formats.progress import Progress
from homing.train.eval_views import cached_batches
from homing.train.evaluate import (
    EvaluationError,
    Grid,
    Predictions,
    away_from_nest,
    grid_convergence,
    predict_batches,
    predict_gaze_batches,
    render_batches,
)
from homing.train.flowfield import Convergence
from homing.train.model import BearingNet

FloatArray = NDArray[np.float64]


LANDMARK_ROTATION_DEG: Final = 90.0  # landmarks_rotated = landmarks turned CCW about the nest



@dataclass
class Timings:
    seconds: dict[str, float] = field(default_factory=dict)

    def add(self, name: str, t0: float) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0



def eval_grid(nest_ned_m: tuple[float, float], size_m: float, spacing_m: float) -> Grid:
    """The unseen grid: size_m x size_m at spacing_m with both edges included, centred on the
    nest (the paper's 41 x 41 = 1,681 views at 0.25 m). The learning-flight grid pattern has
    size / spacing points a side with the nest at index n // 2, so one more spacing gives the
    symmetric grid with the nest in the middle."""
    from homing.sitl.patterns import grid_offsets

    if not (spacing_m > 0 and size_m > 0):
        raise EvaluationError(f"eval grid: size {size_m} m and spacing {spacing_m} m must be > 0")
    n = round(size_m / spacing_m)
    if n < 1 or abs(n * spacing_m - size_m) > 1e-9 * max(1.0, size_m):
        raise EvaluationError(f"eval grid: size {size_m} m is not a whole number of "
                              f"{spacing_m} m spacings")
    if n % 2:
        raise EvaluationError(f"eval grid: size {size_m} m / spacing {spacing_m} m = {n} "
                              f"spacings; an even number keeps the nest on the centre point")
    return Grid.from_points(np.asarray(nest_ned_m) + grid_offsets((n + 1) * spacing_m,
                                                                   spacing_m))



@dataclass(frozen=True)
class GridResult:
    grid: Grid
    mask: NDArray[np.bool_]  # grid points with a defined label (away from the nest)
    preds: Predictions           # of the K-gaze look (the single gaze when K = 1)
    preds_k1: Predictions        # of the single gaze, the paper's
    conv: Convergence
    kept_views: dict[int, NDArray[np.uint8]]  # index into preds -> panorama (Grad-CAM)

    def field_ne(self) -> FloatArray:
        return self.grid.as_image(self.preds.home_vectors_ne(), self.mask)



def grid_predictions(model: BearingNet,
                     make_render: Callable[[], Callable[[float, float], NDArray[np.uint8]]],
                     grid: Grid, nest_ned_m: tuple[float, float], timings: Timings, label: str,
                     *, exclude_radius_m: float, batch_size: int, view_cache: Path | None,
                     progress: bool, keep_offsets=(),
                     cache_key: Callable[[FloatArray], str] | None = None,
                     gazes: int = 1) -> GridResult:
    """The network's predictions on the grid points away from the nest, their views rendered
    (or read from `view_cache`, under `cache_key(positions)`), and the field's convergence.
    `keep_offsets` (north, east from the nest): the views nearest to them are kept."""
    points = grid.points_ne()
    mask = away_from_nest(points, nest_ned_m, exclude_radius_m)
    positions = points[mask]
    keep = [int(np.argmin(np.hypot(*(positions - np.asarray(nest_ned_m) - o).T)))
            for o in keep_offsets]
    kept: dict[int, NDArray[np.uint8]] = {}
    bar = Progress(len(positions), f"views {label}", unit="views", enabled=progress)
    update = bar.update
    t0 = time.perf_counter()
    if view_cache is not None and cache_key is not None:
        path = view_cache / f"views-{cache_key(positions)}.npy"
        batches = cached_batches(path, make_render, positions, batch_size, keep, kept, update)
    else:
        batches = render_batches(make_render(), positions, batch_size, keep, kept, update)
    if gazes == 1:
        out = out_k1 = predict_batches(model, batches)
    else:
        out_k1, out = predict_gaze_batches(model, batches, gazes)
    timings.add(f"{label}_views_and_infer_s", t0)
    bar.close()
    preds = Predictions(positions, np.zeros(len(positions)), out, nest_ned_m)
    preds_k1 = Predictions(positions, np.zeros(len(positions)), out_k1, nest_ned_m)
    t0 = time.perf_counter()
    conv = grid_convergence(grid, preds, mask)
    timings.add(f"{label}_streams_s", t0)
    return GridResult(grid, mask, preds, preds_k1, conv, kept)



def rotate_about_ne(point_ne: tuple[float, float], centre_ne: tuple[float, float],
                    degrees_ccw: float) -> tuple[float, float]:
    """Turn a (north, east) point counter-clockwise seen from above (ENU sense) about centre."""
    a = math.radians(degrees_ccw)
    dn, de = point_ne[0] - centre_ne[0], point_ne[1] - centre_ne[1]
    # In ENU (x east, y north) a CCW turn is the usual rotation matrix.
    e2 = math.cos(a) * de - math.sin(a) * dn
    n2 = math.sin(a) * de + math.cos(a) * dn
    return centre_ne[0] + n2, centre_ne[1] + e2



def follows_array_deg(base: GridResult, turned: GridResult, degrees_ccw: float) -> float:
    """Mean angular difference between the turned world's prediction at p and the trained
    world's prediction at the point that the turn brings to p, turned likewise. 0 = the network
    follows the array exactly; the error against the true nest says how well it ignores it."""
    nest = base.preds.nest_ned_m
    base_pts = base.preds.positions_ned_m
    diffs = []
    for p, bearing in zip(turned.preds.positions_ned_m, turned.preds.predicted_bearing_rad,
                          strict=True):
        src = rotate_about_ne((float(p[0]), float(p[1])), nest, -degrees_ccw)
        d = np.hypot(base_pts[:, 0] - src[0], base_pts[:, 1] - src[1])
        j = int(np.argmin(d))
        if d[j] > 1e-6:
            continue  # the turn does not land on a grid point (grid not centred on the nest)
        # A CCW turn lowers a NED yaw by the same angle.
        expected = base.preds.predicted_bearing_rad[j] - math.radians(degrees_ccw)
        diffs.append(abs(float(wrap_angle(bearing - expected))))
    return float(np.degrees(np.mean(diffs))) if diffs else float("nan")
