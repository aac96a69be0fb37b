"""The evaluation's report: the summary figures, report.md beside the paper's Table, and the
maps and Grad-CAM figures."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Final

import numpy as np

from homing.deploy.formats.learning_flight import Flight
from homing.train import figures
from homing.train.eval_scoring import LANDMARK_ROTATION_DEG, GridResult
from homing.train.flowfield import Convergence
from homing.train.gradcam import grad_cam
from homing.train.model import BearingNet

# The paper's Table (Firlefyn et al.): mean +- std angular error in degrees.
PAPER: Final = {
    ("grid", 0.0): {"train": 15.54, "eval": (17.66, 18.43)},
    ("spiral", 0.0): {"train": 19.72, "eval": (22.77, 21.94)},
    ("grid", 10.0): {"train": None, "eval": (16.82, 18.98)},
    ("spiral", 10.0): {"train": None, "eval": (23.34, 21.77)},
}



def finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None



def conv_summary(conv: Convergence, prefix: str = "") -> dict[str, Any]:
    p = conv.point_ne_m
    return {
        f"{prefix}convergence_offset_m": finite_or_none(conv.offset_m),
        f"{prefix}convergence_point_ned_m": None if p is None else [p[0], p[1]],
        f"{prefix}catchment_area_m2": conv.catchment_area_m2,
        f"{prefix}catchment_fraction": conv.catchment_fraction,
        f"{prefix}converged_fraction": conv.converged_fraction,
        f"{prefix}escaped_fraction": conv.escaped_fraction,
        f"{prefix}attractors": len(conv.attractors),
    }



def run_labels(summary: dict[str, Any], flight: Flight) -> tuple[str | None, float]:
    """(pattern, label noise in degrees) of a run, for choosing the paper's row."""
    pattern = summary.get("pattern")
    if pattern is None:
        for source in (flight.meta.vehicle, flight.meta.camera, flight.meta.world or {}):
            if isinstance(source, dict) and "pattern" in source:
                pattern = source["pattern"]
                break
    noise = summary.get("label_noise_deg", 0.0)
    return (str(pattern) if pattern is not None else None,
            float(noise) if isinstance(noise, int | float) else 0.0)



def report_markdown(s: dict[str, Any]) -> str:
    pattern, noise = s.get("pattern"), float(s.get("label_noise_deg") or 0.0)
    paper = PAPER.get((pattern, noise)) if pattern else None

    def ours(mean: float, std: float | None = None) -> str:
        return f"{mean:.2f}" + ("" if std is None else f" +- {std:.2f}")

    lines = [
        f"# Evaluation of `{s['run']}`",
        "",
        f"World `{s['world']}` (seed {s['world_seed']}), flight `{s['flight']}`, pattern "
        f"{pattern or 'unknown'}, label noise {noise:g} deg. Errors at northward gaze, degrees "
        f"(mean +- std over views).",
        "",
        "| | ours | paper (Firlefyn et al.) |",
        "|---|---|---|",
    ]
    p_train = paper["train"] if paper else None
    p_eval = paper["eval"] if paper else None
    lines.append(f"| training locations ({s['train_count']} views) | "
                 f"{ours(s['train_error_deg_mean'], s['train_error_deg_std'])} | "
                 f"{'-' if p_train is None else f'{p_train:.2f}'} |")
    lines.append(f"| unseen grid {s['grid_size_m']:g} m at {s['grid_spacing_m']:g} m "
                 f"({s['eval_count']} views) | "
                 f"{ours(s['eval_error_deg_mean'], s['eval_error_deg_std'])} | "
                 f"{'-' if p_eval is None else ours(*p_eval)} |")
    lines += [
        "",
        f"Median error: training {s['train_error_deg_median']:.2f}, unseen grid "
        f"{s['eval_error_deg_median']:.2f}. Confidence |output| on the grid: mean "
        f"{s['confidence_mean']:.3f}.",
        "",
        "The paper's figures, all of them: training 15.54 (grid) / 19.72 (spiral); unseen grid "
        "17.66 +- 18.43 (grid) / 22.77 +- 21.94 (spiral) without label noise, 16.82 +- 18.98 / "
        "23.34 +- 21.77 with sigma = 10 degrees.",
        "",
        "Unseen-grid error by distance from the nest: " + ", ".join(
            f"{b['from_m']:g}-{b['to_m']:g} m {b['error_deg_mean']:.1f} ({b['count']})"
            for b in s["eval_error_by_distance"]) + ".",
        "",
        "## Flow of the predicted home vectors",
        "",
    ]
    off = s["convergence_offset_m"]
    if off is None:
        lines.append("The streamlines reach no sink inside the grid.")
    else:
        pt = s["convergence_point_ned_m"]
        lines.append(
            f"Convergence point {off:.2f} m from the nest (NED {pt[0]:+.2f}, {pt[1]:+.2f} m); "
            f"its catchment covers {s['catchment_area_m2']:.1f} m^2 "
            f"({100 * s['catchment_fraction']:.0f}% of the grid); {s['attractors']} sink(s); "
            f"{100 * s['escaped_fraction']:.0f}% of the streamlines leave the grid.")
    if "compare" in s:
        c = s["compare"]
        lines += ["", f"## Landmark array turned {LANDMARK_ROTATION_DEG:g} deg CCW about the "
                      f"nest (`{c['world']}`)", ""]
        exp = c["expected_convergence_point_ned_m"]
        got = c["convergence_point_ned_m"]
        err = ours(c["eval_error_deg_mean"], c["eval_error_deg_std"])
        lines.append(
            f"Error against the true nest: {err} deg. Prediction turned with the array: mean "
            f"difference {c['follows_array_deg']:.2f} deg from the trained world's field "
            f"turned by {LANDMARK_ROTATION_DEG:g} deg.")
        if got is not None and exp is not None:
            lines.append(
                f"Convergence point NED ({got[0]:+.2f}, {got[1]:+.2f}) m; where it would be if it "
                f"turned with the array: ({exp[0]:+.2f}, {exp[1]:+.2f}) m; distance "
                f"{c['convergence_vs_expected_m']:.2f} m.")
    lines += ["", "## Figures", ""]
    lines += [f"- `{name}`" for name in s["figures"]]
    t = s["timings_s"]
    lines += ["", "Timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in t.items()), ""]
    return "\n".join(lines)



def obstacles(world: Any, origin_enu_m: tuple[float, float]) -> tuple[figures.Obstacle, ...]:
    """Trees (crown and trunk) and bushes of the world in the flight's local NED frame."""
    out = []
    for t in world.trees:
        n, e = t.north_m - origin_enu_m[1], t.east_m - origin_enu_m[0]
        if t.crown_radius_m > 0:
            out.append(figures.Obstacle(n, e, t.crown_radius_m,
                                        "bush" if t.species == "bush" else "tree"))
        if t.species != "bush" and t.trunk_radius_m > 0:
            out.append(figures.Obstacle(n, e, t.trunk_radius_m, "trunk"))
    return tuple(out)



def map_data(result: GridResult, obstacles_: tuple[figures.Obstacle, ...], title: str
              ) -> figures.MapData:
    return figures.MapData(result.preds.nest_ned_m, result.grid.north_m, result.grid.east_m,
                           obstacles_, title)



def grid_figures(out: Path, md: figures.MapData, result: GridResult,
                 train_points_ne: np.ndarray | None = None,
                 train_vectors_ne: np.ndarray | None = None, grid_label: str = "unseen grid"
                 ) -> list[Path]:
    """The bearing, error and confidence maps and the stream plot of a scored grid."""
    preds = result.preds
    return [
        figures.bearing_map(out / "bearing_map.png", md, preds.positions_ned_m,
                            preds.home_vectors_ne(), train_points_ne, train_vectors_ne,
                            grid_label=grid_label),
        figures.scalar_map(out / "error_map.png", md,
                           result.grid.as_image(preds.errors_deg, result.mask),
                           "angular error (northward gaze)", "error [deg]", 0, 180, "magma_r",
                           train_points_ne),
        figures.scalar_map(out / "confidence_map.png", md,
                           result.grid.as_image(preds.confidence, result.mask),
                           "confidence |output|", "confidence", 0, 1, "viridis",
                           train_points_ne),
        figures.stream_plot(out / "stream_plot.png", md, result.field_ne(), result.conv),
    ]



def gradcam_plot(path: Path, model: BearingNet, result: GridResult) -> Path:
    from homing.train.evaluate import panorama_input

    idx = sorted(result.kept_views)
    views = np.stack([result.kept_views[i] for i in idx])
    x = panorama_input(views)
    cams_x, cams_y = grad_cam(model, x, 0), grad_cam(model, x, 1)
    nest = result.preds.nest_ned_m
    captions = []
    for i in idx:
        p = result.preds.positions_ned_m[i]
        captions.append(f"{p[0] - nest[0]:+.2f} m N, {p[1] - nest[1]:+.2f} m E of the nest, "
                        f"error {result.preds.errors_deg[i]:.1f} deg")
    return figures.gradcam_figure(path, list(views), cams_x, cams_y, captions)
