"""`homing-eval RUN --on-flight OTHER/ --out eval/`: a trained run scored on every location of
another recorded (or imported) flight, with no simulated world.

Each of OTHER's frames is unwarped with OTHER's own calibration (which must be the one the
model was trained with: the calibration hashes are compared) exactly as `homing-train` does,
then scored
- at northward gaze, as the paper scores its unseen grid: the panorama rolled by the whole
  number of degrees that brings its gaze nearest north (evaluate.roll_to_north: the roll is
  round(-gaze in degrees), so the gaze ends within 0.5 degree of north), the label computed for
  the exact gaze after the roll (`eval_error_deg_mean`, `_std`; with `--gazes K` these are of
  the K-gaze look and `eval_error_deg_mean_k1` is the single gaze's);
- over all 360 whole-degree rolls of every location (`eval_error_deg_mean_all_gazes`), the
  samples `homing-train` would make of the flight.
Locations within the exclusion radius of OTHER's nest are not scored. Maps: when OTHER's
locations are a full regular grid (a grid flight), the same bearing, error and confidence maps
and stream plot (with convergence and catchment) as on the unseen grid; otherwise (a spiral)
the home vectors and the errors at the locations themselves, and no flow.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from homing.deploy.formats.calib import CalibrationError, calibration_hash, load_calibration
from homing.deploy.formats.learning_flight import Flight, FlightError, read_flight
from homing.train import figures
from homing.train.eval_report import conv_summary, grid_figures, map_data, obstacles, run_labels
from homing.train.eval_scoring import GridResult, Timings
from homing.train.eval_views import flight_dataset, north_views
from homing.train.evaluate import (
    ErrorStats,
    EvaluationError,
    Grid,
    Predictions,
    batched,
    error_by_distance,
    grid_convergence,
    predict,
    predict_batches,
    predict_gaze_batches,
)
from homing.train.flowfield import Convergence

FloatArray = NDArray[np.float64]


def model_calibration_hash(run_dir: Path, summary: dict[str, Any]) -> tuple[str, str]:
    """(hash, where it came from): the run's summary.json calibration_hash (homing-train
    writes it), else the hash of the run's calib.yaml."""
    value = summary.get("calibration_hash")
    if isinstance(value, str) and value:
        return value, f"{run_dir / 'summary.json'} calibration_hash"
    calib = run_dir / "calib.yaml"
    if calib.exists():
        try:
            return calibration_hash(load_calibration(calib)), str(calib)
        except CalibrationError as e:
            raise EvaluationError(str(e)) from None
    raise EvaluationError(f"{run_dir}: no calibration_hash in summary.json and no calib.yaml; "
                          f"cannot check that the flight's calibration is the model's")


def check_calibration(run_dir: Path, summary: dict[str, Any], flight: Flight) -> str:
    """The shared calibration hash, or EvaluationError naming both sides."""
    model_hash, where = model_calibration_hash(run_dir, summary)
    flight_hash = calibration_hash(flight.meta.lens)
    if model_hash != flight_hash:
        raise EvaluationError(
            f"{flight.folder / 'meta.json'}: calibration hash {flight_hash[:16]}... differs "
            f"from the model's {model_hash[:16]}... ({where}); the model sees panoramas "
            f"unwarped with its own calibration only")
    return model_hash


def grid_order(grid: Grid, positions_ne: FloatArray) -> NDArray[np.int64] | None:
    """Flat index into grid.points_ne() of each position, or None if one is off the grid."""
    i = np.searchsorted(grid.north_m, np.round(positions_ne[:, 0], 9))
    j = np.searchsorted(grid.east_m, np.round(positions_ne[:, 1], 9))
    if np.any(i >= len(grid.north_m)) or np.any(j >= len(grid.east_m)):
        return None
    on = (np.abs(grid.north_m[i] - positions_ne[:, 0]) < 1e-6) & \
        (np.abs(grid.east_m[j] - positions_ne[:, 1]) < 1e-6)
    return (i * len(grid.east_m) + j).astype(np.int64) if on.all() else None


def as_grid_result(all_positions_ne: FloatArray, preds: Predictions, preds_k1: Predictions
                   ) -> GridResult | None:
    """The scored locations as a GridResult (grid order) when the flight's locations are a
    full regular grid, each point once; else None."""
    try:
        grid = Grid.from_points(all_positions_ne)
    except EvaluationError:
        return None
    idx = grid_order(grid, preds.positions_ned_m)
    if idx is None or len(np.unique(idx)) != len(idx):
        return None
    order = np.argsort(idx)
    mask = np.zeros(len(grid.points_ne()), dtype=bool)
    mask[idx] = True

    def sorted_(p: Predictions) -> Predictions:
        return Predictions(p.positions_ned_m[order], p.gaze_yaw_rad[order], p.output_xy[order],
                           p.nest_ned_m)

    main = sorted_(preds)
    return GridResult(grid, mask, main, sorted_(preds_k1), grid_convergence(grid, main, mask),
                      {})


def scatter_map_data(positions_ne: FloatArray, nest: tuple[float, float],
                     shade: tuple[figures.Obstacle, ...], title: str) -> figures.MapData:
    """Map axes for scattered locations: their bounding box (nest included) at the median
    nearest-neighbour spacing, so arrows are scaled to the locations' own density."""
    p = np.vstack([positions_ne, np.asarray(nest)[None]])
    d = np.hypot(*(p[:, None, :] - p[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    spacing = max(float(np.median(d.min(axis=1))), 1e-3)

    def axis(lo: float, hi: float) -> FloatArray:
        return lo + spacing * np.arange(max(2, int(np.ceil((hi - lo) / spacing)) + 1))

    return figures.MapData(nest, axis(float(p[:, 0].min()), float(p[:, 0].max())),
                           axis(float(p[:, 1].min()), float(p[:, 1].max())), shade, title)


def flight_shading(flight: Flight) -> tuple[figures.Obstacle, ...]:
    """Trees of a simulated flight's world for the maps; none for a real flight."""
    from homing.train.eval_run import world_from_meta

    if flight.meta.world is None or flight.meta.origin_enu_m is None:
        return ()
    return obstacles(world_from_meta(flight.meta.world, flight.folder), flight.meta.origin_enu_m)


def no_flow(nest: tuple[float, float]) -> dict[str, Any]:
    """The summary's convergence fields, all null: scattered locations have no stream plot."""
    empty = Convergence((), 0.0, 0.0, nest, 1.0, np.zeros(0, dtype=np.int64))
    return dict.fromkeys(conv_summary(empty), None)


def location_figures(out: Path, grid: GridResult | None, preds: Predictions,
                     nest: tuple[float, float], shade: tuple[figures.Obstacle, ...], title: str,
                     label: str = "flight locations") -> list[Path]:
    """The grid's maps and stream plot when the locations are a grid (as_grid_result), else
    the home vectors, errors and confidence at the scattered locations."""
    if grid is not None:
        return grid_figures(out, map_data(grid, shade, title), grid, grid_label=label)
    md = scatter_map_data(preds.positions_ned_m, nest, shade, title)
    return [
        figures.bearing_map(out / "bearing_map.png", md, preds.positions_ned_m,
                            preds.home_vectors_ne(), every=1, grid_label=label),
        figures.point_map(out / "error_map.png", md, preds.positions_ned_m, preds.errors_deg,
                          "angular error (northward gaze)", "error [deg]", 0, 180, "magma_r"),
        figures.point_map(out / "confidence_map.png", md, preds.positions_ned_m,
                          preds.confidence, "confidence |output|", "confidence", 0, 1,
                          "viridis"),
    ]


@dataclass(frozen=True)
class FlightScores:
    """A model's outputs on a flight's locations: northward gaze (K-gaze and single) and the
    errors over all 360 rolls."""

    preds: Predictions
    preds_k1: Predictions
    all_gaze_errors_deg: FloatArray
    location_ids: NDArray[np.int64]
    excluded_ids: NDArray[np.int64]


def score_flight(model: Any, flight: Flight, exclude_radius_m: float, batch_size: int,
                 gazes: int, timings: Timings) -> FlightScores:
    from homing.train.training import angular_errors_deg

    t0 = time.perf_counter()
    data = flight_dataset(flight, exclude_radius_m)
    panos, gaze = north_views(data)
    timings.add("unwarp_s", t0)
    t0 = time.perf_counter()
    if gazes == 1:
        out = out_k1 = predict(model, panos, batch_size)
    else:
        batches = (panos[i:i + batch_size] for i in range(0, len(panos), batch_size))
        out_k1, out = predict_gaze_batches(model, batches, gazes)
    timings.add("north_infer_s", t0)
    t0 = time.perf_counter()
    # the dataset's 360 rolls per location, in its sample order; a plain forward pass (the
    # training's patch engine is for gradients and is slower here)
    rolled = (np.stack([data.view(i) for i in chunk])
              for chunk in batched(range(len(data)), batch_size))
    errors_all = angular_errors_deg(predict_batches(model, rolled), data)
    timings.add("all_gazes_infer_s", t0)
    nest = flight.meta.nest_ned_m
    return FlightScores(Predictions(data.positions_ned_m, gaze, out, nest),
                        Predictions(data.positions_ned_m, gaze, out_k1, nest),
                        errors_all, data.location_ids, data.excluded_ids)


def evaluate_on_flight(cfg: Any) -> dict[str, Any]:
    """`homing-eval RUN --on-flight OTHER`; cfg is eval_run.EvalConfig with on_flight set."""
    from homing.train.eval_run import exclude_radius, load_run

    timings = Timings()
    model, run_summary = load_run(cfg.run_dir)
    try:
        other = read_flight(cfg.on_flight)
    except FlightError as e:
        raise EvaluationError(str(e)) from None
    calib = check_calibration(cfg.run_dir, run_summary, other)
    radius = exclude_radius(cfg, run_summary)
    scores = score_flight(model, other, radius, cfg.batch_size, cfg.gazes, timings)
    preds, k1 = scores.preds, scores.preds_k1
    stats, k1_stats = preds.stats(), k1.stats()
    all_stats = ErrorStats.of(scores.all_gaze_errors_deg)
    pattern, noise = run_labels(run_summary, other)
    other_pattern, _ = run_labels({}, other)
    nest = other.meta.nest_ned_m
    grid = as_grid_result(other.positions_ned_m(), preds, k1)
    summary: dict[str, Any] = {
        "run": str(cfg.run_dir), "on_flight": str(other.folder), "source": "flight",
        "pattern": run_summary.get("pattern", pattern), "on_flight_pattern": other_pattern,
        "label_noise_deg": noise, "preset": run_summary.get("preset"),
        "train_seed": run_summary.get("seed"), "calibration_hash": calib,
        "exclude_radius_m": radius, "locations": int(len(scores.location_ids)),
        "locations_total": len(other), "excluded_locations": scores.excluded_ids.tolist(),
        "north_roll": "whole degrees, round(-gaze_deg): the gaze within 0.5 deg of north",
        "eval_error_deg_mean": stats.mean_deg, "eval_error_deg_std": stats.std_deg,
        "eval_error_deg_median": stats.median_deg, "eval_count": stats.count,
        "gazes_k": cfg.gazes, "eval_error_deg_mean_k1": k1_stats.mean_deg,
        "eval_error_deg_std_k1": k1_stats.std_deg,
        "eval_error_deg_mean_all_gazes": all_stats.mean_deg,
        "eval_error_deg_std_all_gazes": all_stats.std_deg,
        "eval_count_all_gazes": all_stats.count,
        "confidence_mean": float(preds.confidence.mean()),
        "confidence_std": float(preds.confidence.std()),
        "locations_form_grid": grid is not None,
        **(conv_summary(grid.conv) if grid is not None else no_flow(nest)),
        "eval_error_by_distance": error_by_distance(preds),
    }
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    title = (f"{pattern or 'run'} training, scored on flight "
             f"{'/'.join(other.folder.resolve().parts[-2:])}")
    written = location_figures(out, grid, preds, nest, flight_shading(other), title)
    timings.add("figures_s", t0)
    summary["figures"] = [p.name for p in written]
    summary["timings_s"] = {k: round(v, 2) for k, v in timings.seconds.items()}
    np.savez_compressed(out / "predictions.npz", positions_ned_m=preds.positions_ned_m,
                        gaze_yaw_rad=preds.gaze_yaw_rad, output_xy=preds.output_xy,
                        output_xy_k1=k1.output_xy, location_ids=scores.location_ids,
                        nest_ned_m=np.asarray(nest))
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    (out / "report.md").write_text(flight_report_markdown(summary), encoding="utf-8")
    return summary


def flight_report_markdown(s: dict[str, Any]) -> str:
    k = s["gazes_k"]
    lines = [
        f"# `{s['run']}` scored on flight `{s['on_flight']}`",
        "",
        f"Trained on a {s['pattern'] or 'unknown'} flight; scored on the "
        f"{s['on_flight_pattern'] or 'unknown'} flight's {s['locations']} locations "
        f"({len(s['excluded_locations'])} within {s['exclude_radius_m']:g} m of the nest left "
        f"out). Errors in degrees, mean +- std.",
        "",
        "| gaze | error |",
        "|---|---|",
        f"| northward (nearest whole degree){f', {k}-gaze look' if k > 1 else ''} | "
        f"{s['eval_error_deg_mean']:.2f} +- {s['eval_error_deg_std']:.2f} |",
    ]
    if k > 1:
        lines.append(f"| northward, single gaze | {s['eval_error_deg_mean_k1']:.2f} +- "
                     f"{s['eval_error_deg_std_k1']:.2f} |")
    lines += [
        f"| all 360 rolls ({s['eval_count_all_gazes']} views) | "
        f"{s['eval_error_deg_mean_all_gazes']:.2f} +- {s['eval_error_deg_std_all_gazes']:.2f} |",
        "",
        "By distance from the nest: " + ", ".join(
            f"{b['from_m']:g}-{b['to_m']:g} m {b['error_deg_mean']:.1f} ({b['count']})"
            for b in s["eval_error_by_distance"]) + ".",
        "",
    ]
    if s["locations_form_grid"]:
        off = s["convergence_offset_m"]
        lines.append("The streamlines reach no sink." if off is None else
                     f"Convergence point {off:.2f} m from the nest; catchment "
                     f"{100 * s['catchment_fraction']:.0f}% of the locations' grid.")
    else:
        lines.append("The locations are not a regular grid: no stream plot.")
    lines += ["", "## Figures", "", *[f"- `{name}`" for name in s["figures"]], ""]
    return "\n".join(lines)
