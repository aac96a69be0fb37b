"""The paper's evaluation figures, drawn with matplotlib's object API on the Agg canvas (no
pyplot, no display, no global backend switch).

Maps are drawn in metres relative to the nest: x east, y north (the world's ENU sense), so that
north is up. Vectors given as (north, east) are plotted as (u = east, v = north).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from numpy.typing import NDArray

from homing.train.flowfield import Convergence
from homing.train.gradcam import upsample

FloatArray = NDArray[np.float64]
DPI = 120


@dataclass(frozen=True)
class Obstacle:
    """Something to shade on the maps (a tree's canopy or trunk, a bush), local NED metres."""

    north_m: float
    east_m: float
    radius_m: float
    kind: str = "tree"  # "tree" | "trunk" | "bush" | "landmark"


_SHADE = {"tree": ("#2e7d32", 0.25), "bush": ("#66bb6a", 0.25), "trunk": ("#4e342e", 0.8),
          "landmark": ("#4e342e", 0.8)}


@dataclass(frozen=True)
class MapData:
    """What every map needs: the nest, the grid axes and the shading, in local NED metres."""

    nest_ne_m: tuple[float, float]
    grid_north_m: FloatArray
    grid_east_m: FloatArray
    obstacles: tuple[Obstacle, ...] = ()
    title: str = ""

    def rel(self, points_ne: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(x east, y north) relative to the nest."""
        p = np.asarray(points_ne, dtype=np.float64).reshape(-1, 2)
        return p[:, 1] - self.nest_ne_m[1], p[:, 0] - self.nest_ne_m[0]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        e = self.grid_east_m - self.nest_ne_m[1]
        n = self.grid_north_m - self.nest_ne_m[0]
        return float(e[0]), float(e[-1]), float(n[0]), float(n[-1])

    @property
    def cell_extent(self) -> tuple[float, float, float, float]:
        """imshow extent whose cells are centred on the grid points."""
        x0, x1, y0, y1 = self.extent
        de = float(self.grid_east_m[1] - self.grid_east_m[0]) / 2
        dn = float(self.grid_north_m[1] - self.grid_north_m[0]) / 2
        return x0 - de, x1 + de, y0 - dn, y1 + dn


def _frame(ax: Axes, m: MapData, title: str, filled: bool = True) -> None:
    """Obstacles (filled, or as outlines over a colour map), the nest, limits and labels."""
    x0, x1, y0, y1 = m.cell_extent
    pad = 0.02 * (x1 - x0)
    for o in m.obstacles:
        colour, alpha = _SHADE.get(o.kind, _SHADE["tree"])
        x, y = o.east_m - m.nest_ne_m[1], o.north_m - m.nest_ne_m[0]
        if x0 - o.radius_m <= x <= x1 + o.radius_m and y0 - o.radius_m <= y <= y1 + o.radius_m:
            if filled:
                ax.add_patch(Circle((x, y), o.radius_m, color=colour, alpha=alpha, lw=0,
                                    zorder=1))
            else:
                ax.add_patch(Circle((x, y), o.radius_m, fill=False, edgecolor=colour, lw=1.2,
                                    zorder=4))
    ax.plot([0], [0], marker="*", color="red", markersize=14, zorder=6, label="nest")
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("east of nest [m]")
    ax.set_ylabel("north of nest [m]")
    ax.set_title(title if not m.title else f"{title}\n{m.title}", fontsize=10)


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    return path


def _quiver(ax: Axes, m: MapData, points_ne: FloatArray, vectors_ne: FloatArray, colour: str,
            label: str, scale: float) -> None:
    x, y = m.rel(points_ne)
    v = np.asarray(vectors_ne).reshape(-1, 2)
    ax.quiver(x, y, v[:, 1], v[:, 0], color=colour, angles="xy", scale_units="xy",
              scale=scale, width=0.003, zorder=4, label=label)


def bearing_map(path: Path, m: MapData, grid_points_ne: FloatArray, grid_vectors_ne: FloatArray,
                train_points_ne: FloatArray | None = None,
                train_vectors_ne: FloatArray | None = None, every: int = 2,
                grid_label: str = "unseen grid") -> Path:
    """Predicted home vectors (length = confidence) on the grid (every `every`-th point per
    axis) and at the training locations."""
    fig = Figure(figsize=(7, 7))
    ax = fig.add_subplot()
    spacing = float(np.min(np.diff(m.grid_east_m)))
    n_e = len(m.grid_east_m)
    idx = np.arange(len(grid_points_ne))
    pick = ((idx // n_e) % every == 0) & ((idx % n_e) % every == 0)
    # An arrow of confidence 1 spans 0.8 of the plotted spacing.
    scale = 1.0 / (0.8 * spacing * every)
    _quiver(ax, m, grid_points_ne[pick], grid_vectors_ne[pick], "#1565c0", grid_label, scale)
    if train_points_ne is not None and train_vectors_ne is not None and len(train_points_ne):
        _quiver(ax, m, train_points_ne, train_vectors_ne, "#ef6c00", "training locations",
                scale)
    _frame(ax, m, "predicted home vectors (northward gaze)")
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, path)


def scalar_map(path: Path, m: MapData, image: FloatArray, title: str, label: str,
               vmin: float, vmax: float, cmap: str,
               train_points_ne: FloatArray | None = None) -> Path:
    """A value per grid point (rows north, cols east) as a colour map; error, confidence."""
    fig = Figure(figsize=(7, 6))
    ax = fig.add_subplot()
    im = ax.imshow(image, origin="lower", extent=m.cell_extent, vmin=vmin, vmax=vmax,
                   cmap=cmap, interpolation="nearest", zorder=0)
    fig.colorbar(im, ax=ax, label=label, shrink=0.85)
    if train_points_ne is not None and len(train_points_ne):
        x, y = m.rel(train_points_ne)
        ax.plot(x, y, "k.", markersize=3, zorder=5, label="training locations")
        ax.legend(loc="upper right", fontsize=8)
    _frame(ax, m, title, filled=False)
    return _save(fig, path)


def point_map(path: Path, m: MapData, points_ne: FloatArray, values: FloatArray, title: str,
              label: str, vmin: float, vmax: float, cmap: str) -> Path:
    """A value per scattered location (e.g. a spiral flight's), as coloured dots."""
    fig = Figure(figsize=(7, 6))
    ax = fig.add_subplot()
    x, y = m.rel(points_ne)
    sc = ax.scatter(x, y, c=np.asarray(values), vmin=vmin, vmax=vmax, cmap=cmap, s=36,
                    edgecolors="k", linewidths=0.3, zorder=5)
    fig.colorbar(sc, ax=ax, label=label, shrink=0.85)
    _frame(ax, m, title, filled=False)
    return _save(fig, path)


def _streams(ax: Axes, m: MapData, field_ne: FloatArray, conv: Convergence,
             expected_ne: tuple[float, float] | None = None) -> None:
    v = np.nan_to_num(field_ne)
    # Catchment of the convergence point, shaded under the streamlines.
    basin = conv.basin.reshape(len(m.grid_north_m), len(m.grid_east_m))
    ax.imshow((basin == 0).astype(float), origin="lower", extent=m.cell_extent, vmin=0,
              vmax=1, cmap=ListedColormap(["#ffffff", "#fff3bf"]), interpolation="nearest",
              zorder=0)
    ax.streamplot(m.grid_east_m - m.nest_ne_m[1], m.grid_north_m - m.nest_ne_m[0],
                  v[..., 1], v[..., 0], color="#37474f", density=1.4, linewidth=0.7,
                  arrowsize=0.8, zorder=3)
    for k, a in enumerate(conv.attractors):
        x, y = a.east_m - m.nest_ne_m[1], a.north_m - m.nest_ne_m[0]
        ax.plot([x], [y], marker="o", color="#1565c0" if k == 0 else "#90a4ae",
                markersize=9 if k == 0 else 6, zorder=7,
                label=f"convergence point ({conv.offset_m:.2f} m from nest)" if k == 0 else None)
    if expected_ne is not None:
        ax.plot([expected_ne[1] - m.nest_ne_m[1]], [expected_ne[0] - m.nest_ne_m[0]],
                marker="x", color="#6a1b9a", markersize=11, mew=2.5, zorder=8,
                label="expected if it turns with the array")


def stream_plot(path: Path, m: MapData, field_ne: FloatArray, conv: Convergence) -> Path:
    """Streamlines of the predicted field (rows north, cols east, (north, east) vectors), the
    convergence point(s) and the convergence point's catchment (shaded)."""
    fig = Figure(figsize=(7, 7))
    ax = fig.add_subplot()
    _streams(ax, m, field_ne, conv)
    _frame(ax, m, f"home vectors as a flow: catchment {conv.catchment_area_m2:.1f} m^2 "
                  f"({100 * conv.catchment_fraction:.0f}% of the grid)")
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, path)


def gradcam_figure(path: Path, panoramas: Sequence[NDArray[np.uint8]], cams_x: NDArray,
                   cams_y: NDArray, captions: Sequence[str]) -> Path:
    """Per view: the panorama, and the Grad-CAM maps of the x (forward) and y (right) outputs
    laid over it. Column 900 (the gaze) is marked."""
    n = len(panoramas)
    fig = Figure(figsize=(12, 2.1 * 3 * n))
    for i, pano in enumerate(panoramas):
        for j, (cam, name) in enumerate(((None, "view"), (cams_x[i], "Grad-CAM x (forward)"),
                                         (cams_y[i], "Grad-CAM y (right)"))):
            ax = fig.add_subplot(3 * n, 1, 3 * i + j + 1)
            ax.imshow(pano, cmap="gray", vmin=0, vmax=255, aspect="auto")
            if cam is not None:
                ax.imshow(upsample(cam, pano.shape), cmap="jet", alpha=0.45, vmin=0, vmax=1,
                          aspect="auto")
            ax.axvline(pano.shape[1] / 2, color="red", lw=0.8)
            ax.set_yticks([])
            ax.set_xticks(np.linspace(0, pano.shape[1], 9),
                          [f"{d:+.0f}" for d in np.linspace(-180, 180, 9)], fontsize=7)
            ax.set_title(f"{captions[i]}: {name}", fontsize=9, loc="left")
    fig.tight_layout()
    return _save(fig, path)


def landmark_figure(path: Path, maps: Sequence[MapData], fields_ne: Sequence[FloatArray],
                    convs: Sequence[Convergence], expected_ne: tuple[float, float] | None
                    ) -> Path:
    """The landmark-array experiment: the trained world's flow beside the rotated world's, with
    where the predicted nest should land if the network follows the array."""
    fig = Figure(figsize=(7 * len(maps), 7))
    for k, (m, field, conv) in enumerate(zip(maps, fields_ne, convs, strict=True)):
        ax = fig.add_subplot(1, len(maps), k + 1)
        _streams(ax, m, field, conv, expected_ne if k > 0 else None)
        _frame(ax, m, "trained world" if k == 0 else "array rotated 90 deg CCW about the nest")
        ax.legend(loc="upper right", fontsize=8)
    return _save(fig, path)
