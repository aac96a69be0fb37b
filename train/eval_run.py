"""`homing-eval run/ --out eval/`: a trained run evaluated as in the paper, written to a folder.

    eval/summary.json    the figures (errors, confidence, convergence, catchment, timings)
    eval/report.md       ours beside the paper's
    eval/*.png           bearing, error, confidence maps; stream plot; Grad-CAM; landmarks
    eval/predictions.npz the raw outputs (grid and training locations), for re-plotting

The training locations are the flight's own frames (unwarped with its calibration) rolled to
face north; the unseen grid is rendered in the flight's simulated world at northward gaze.

This module reads the inputs (the run, its flight, the world) and runs the steps: the views
are eval_views, the scores on the grid eval_scoring, the summary, report and figures
eval_report.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch
from numpy.typing import NDArray

from homing.deploy.conventions import PANO_COLS, PANO_ROWS
from homing.deploy.formats.learning_flight import Flight, FlightError, read_flight
from homing.deploy.lens import LensModel
from homing.train import figures
from homing.train.eval_report import (
    conv_summary,
    finite_or_none,
    gradcam_plot,
    grid_figures,
    map_data,
    obstacles,
    report_markdown,
    run_labels,
)
from homing.train.eval_scoring import (
    LANDMARK_ROTATION_DEG,
    GridResult,
    Timings,
    eval_grid,
    follows_array_deg,
    grid_predictions,
    rotate_about_ne,
)
from homing.train.eval_views import (
    camera_height_m,
    flight_render_mismatch,
    renderer_source_hash,
    training_predictions,
    view_renderer,
    views_cache_key,
)
from homing.train.evaluate import (
    DEFAULT_BATCH,
    EvaluationError,
    Grid,
    error_by_distance,
)
from homing.train.model import BearingNet

FLIGHT_MISMATCH_WARN: Final = 1.0  # grey levels of mean |difference|, frame 0 re-rendered


GRADCAM_OFFSETS_NE_M: Final = ((3.0, 0.0), (0.0, -3.0), (-3.0, 3.0))  # views shown, from nest


@dataclass(frozen=True)
class EvalConfig:
    run_dir: Path
    out_dir: Path
    flight_dir: Path | None = None  # default: the run's summary.json "flight"
    grid_size_m: float = 10.0
    grid_spacing_m: float = 0.25
    world_kind: str | None = None  # render in another world of the same seed (e.g. rotated)
    world_file: Path | None = None
    compare_world: str | None = "auto"  # landmarks -> landmarks_rotated; "none" to skip
    views: str = "panorama"  # "panorama" (the renderer's direct panorama) or "raw" (+ unwarp)
    batch_size: int = DEFAULT_BATCH
    exclude_radius_m: float | None = None  # default: the run's, else the dataset's
    gradcam: bool = True
    progress: bool = True
    view_cache: Path | None = None  # keep rendered evaluation views here (uint8 .npy)
    gazes: int = 1  # K-gaze looks on the grid (deploy.engine's), beside the single gaze
    conditions: str = "clear"  # field conditions of the unseen grid (sitl/conditions.py)
    on_flight: Path | None = None  # score on this flight's locations instead (eval_flight)



# --- inputs ---------------------------------------------------------------------------------


def load_run(run_dir: Path) -> tuple[BearingNet, dict[str, Any]]:
    """The trained BearingNet (run/model.pt, a state_dict) and run/summary.json."""
    model_path, summary_path = run_dir / "model.pt", run_dir / "summary.json"
    if not run_dir.is_dir():
        raise EvaluationError(f"{run_dir}: no such run folder")
    try:
        state = torch.load(model_path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise EvaluationError(f"{model_path}: missing (is {run_dir} a homing-train run?)") from None
    except Exception as e:  # torch raises several unrelated types for a damaged file
        raise EvaluationError(f"{model_path}: not a readable state_dict ({e})") from None
    model = BearingNet()
    try:
        model.load_state_dict(state)
    except (RuntimeError, TypeError, AttributeError) as e:
        first = str(e).splitlines()[0]
        raise EvaluationError(f"{model_path}: not a BearingNet state_dict ({first})") from None
    summary: dict[str, Any] = {}
    if summary_path.exists():
        try:
            summary = json.loads(summary_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise EvaluationError(f"{summary_path}: not valid JSON ({e})") from None
    return model, summary



def exclude_radius(cfg: EvalConfig, summary: dict[str, Any]) -> float:
    """Views this close to the nest are not scored: as given, else as the run trained."""
    from homing.deploy.dataset import DEFAULT_EXCLUDE_RADIUS_M

    if cfg.exclude_radius_m is not None:
        return cfg.exclude_radius_m
    value = summary.get("exclude_radius_m")
    return float(value) if isinstance(value, int | float) else DEFAULT_EXCLUDE_RADIUS_M



def resolve_flight_dir(cfg: EvalConfig, summary: dict[str, Any]) -> Path:
    if cfg.flight_dir is not None:
        return cfg.flight_dir
    recorded = summary.get("flight")
    if not isinstance(recorded, str):
        raise EvaluationError(f"{cfg.run_dir / 'summary.json'}: no 'flight' recorded; pass "
                              f"--flight FOLDER")
    path = Path(recorded)
    if not path.is_absolute() and not path.exists():
        path = cfg.run_dir / path  # a run folder moved together with its flight
    return path



def world_from_meta(doc: dict[str, Any], flight_dir: Path) -> Any:
    """The flight's simulated world from meta.json's sitl.world: the world itself, a file
    beside the flight, or a named world and seed."""
    from homing.sitl.world import World, WorldError, build_world

    where = f"{flight_dir / 'meta.json'}: sitl.world"
    try:
        if "format" in doc:
            return World.from_dict(doc, where)
        if "file" in doc:
            path = Path(doc["file"])
            return World.from_json(path if path.is_absolute() else flight_dir / path)
        if "kind" in doc:
            kwargs = {}
            if "nest_enu_m" in doc:
                kwargs["nest_enu_m"] = tuple(doc["nest_enu_m"])
            return build_world(str(doc["kind"]), int(doc.get("seed", 1)), **kwargs)
    except WorldError as e:
        raise EvaluationError(str(e)) from None
    raise EvaluationError(f"{where}: needs 'format' (a world), 'file' or 'kind'; got keys "
                          f"{sorted(doc)}")



def resolve_world(cfg: EvalConfig, flight: Flight) -> Any:
    return world_for(flight, cfg.world_file, cfg.world_kind)



def world_for(flight: Flight, world_file: Path | None = None, world_kind: str | None = None
              ) -> Any:
    """The world to render the unseen grid in: a world file, else the flight's own world
    (in another kind of the same seed with `world_kind`)."""
    from homing.sitl.world import World, WorldError, build_world

    try:
        if world_file is not None:
            return World.from_json(world_file)
        if flight.meta.world is None:
            raise EvaluationError(
                f"{flight.folder}: a flight without a simulated world (a real flight): pass "
                f"--world-file to render the unseen grid in")
        world = world_from_meta(flight.meta.world, flight.folder)
        if world_kind is not None:
            world = build_world(world_kind, world.seed, nest_enu_m=world.nest_enu_m)
        return world
    except WorldError as e:
        raise EvaluationError(str(e)) from None



# --- the whole evaluation -------------------------------------------------------------------


def _grid_options(cfg: EvalConfig) -> dict[str, Any]:
    """grid_predictions' options from a config whose exclusion radius is resolved."""
    if cfg.exclude_radius_m is None:
        raise ValueError("exclude_radius_m is resolved (exclude_radius) before the grid")
    return {"exclude_radius_m": cfg.exclude_radius_m, "batch_size": cfg.batch_size,
            "view_cache": cfg.view_cache, "progress": cfg.progress, "gazes": cfg.gazes}


def evaluate_run(cfg: EvalConfig) -> dict[str, Any]:
    from homing.deploy.engine import gaze_offsets_deg

    try:
        gaze_offsets_deg(cfg.gazes)
    except ValueError as e:
        raise EvaluationError(f"--gazes: {e}") from None
    if cfg.on_flight is not None:
        from homing.train.eval_flight import evaluate_on_flight

        return evaluate_on_flight(cfg)
    timings = Timings()
    model, run_summary = load_run(cfg.run_dir)
    flight_dir = resolve_flight_dir(cfg, run_summary)
    try:
        flight = read_flight(flight_dir)
    except FlightError as e:
        raise EvaluationError(str(e)) from None
    lens = flight.meta.lens
    if (lens.output_rows, lens.output_cols) != (PANO_ROWS, PANO_COLS):
        raise EvaluationError(f"{flight_dir}: calibration output size {lens.output_rows} x "
                              f"{lens.output_cols}; BearingNet takes "
                              f"{PANO_ROWS} x {PANO_COLS}")
    nest = flight.meta.nest_ned_m
    cfg = replace(cfg, exclude_radius_m=exclude_radius(cfg, run_summary))
    t0 = time.perf_counter()
    train = training_predictions(model, flight, cfg.batch_size, cfg.exclude_radius_m)
    timings.add("train_views_s", t0)

    world = resolve_world(cfg, flight)
    origin = flight.meta.origin_enu_m
    if origin is None:
        raise EvaluationError(f"{flight_dir}/meta.json: sitl.origin_enu_m is missing; cannot "
                              f"place the flight in the world")
    grid = eval_grid(nest, cfg.grid_size_m, cfg.grid_spacing_m)
    height = camera_height_m(flight)

    def make_render() -> Callable[[float, float], NDArray[np.uint8]]:
        t0 = time.perf_counter()
        render = view_renderer(world, lens, origin, cfg.views, height, cfg.conditions)
        timings.add("renderer_build_s", t0)
        return render

    main = grid_predictions(
        model, make_render, grid, nest, timings, "grid", **_grid_options(cfg),
        keep_offsets=GRADCAM_OFFSETS_NE_M if cfg.gradcam else (),
        cache_key=lambda pos: views_cache_key(world, lens, origin, height, cfg.views, pos,
                                              cfg.conditions))
    pattern, noise = run_labels(run_summary, flight)
    train_stats, eval_stats, k1_stats = train.stats(), main.preds.stats(), main.preds_k1.stats()
    summary: dict[str, Any] = {
        "run": str(cfg.run_dir), "flight": str(flight_dir), "world": world.kind,
        "world_seed": world.seed, "conditions": cfg.conditions, "pattern": pattern,
        "label_noise_deg": noise,
        "preset": run_summary.get("preset"), "train_seed": run_summary.get("seed"),
        "views": cfg.views, "grid_size_m": cfg.grid_size_m, "grid_spacing_m": cfg.grid_spacing_m,
        "exclude_radius_m": cfg.exclude_radius_m,
        "train_error_deg_mean": train_stats.mean_deg, "train_error_deg_std": train_stats.std_deg,
        "train_error_deg_median": train_stats.median_deg, "train_count": train_stats.count,
        "train_confidence_mean": float(train.confidence.mean()),
        "eval_error_deg_mean": eval_stats.mean_deg, "eval_error_deg_std": eval_stats.std_deg,
        "eval_error_deg_median": eval_stats.median_deg, "eval_count": eval_stats.count,
        # eval_error_deg_mean is of the K-gaze look, _k1 of the paper's single gaze
        "gazes_k": cfg.gazes, "eval_error_deg_mean_k1": k1_stats.mean_deg,
        "eval_error_deg_std_k1": k1_stats.std_deg,
        "confidence_mean": float(main.preds.confidence.mean()),
        "confidence_std": float(main.preds.confidence.std()),
        **conv_summary(main.conv),
        "eval_error_by_distance": error_by_distance(main.preds),
        "flight_render_mismatch": finite_or_none(flight_render_mismatch(world, flight, height)),
        "renderer_source_hash": renderer_source_hash(),
    }
    if (summary["flight_render_mismatch"] or 0.0) > FLIGHT_MISMATCH_WARN:
        print(f"homing-eval: warning: the flight's frames differ from this renderer's by "
              f"{summary['flight_render_mismatch']:.1f} grey levels (rendered by another "
              f"version?); training and evaluation views are not alike", file=sys.stderr)

    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    shade = obstacles(world, origin)
    md = map_data(main, shade, f"{world.kind} seed {world.seed}, "
                                f"{pattern or 'flight'} training")
    out = cfg.out_dir
    written = grid_figures(out, md, main, train.positions_ned_m, train.home_vectors_ne())
    if cfg.gradcam and main.kept_views:
        written.append(gradcam_plot(out / "gradcam.png", model, main))
    timings.add("figures_s", t0)

    compare = cfg.compare_world
    if compare == "auto":
        compare = "landmarks_rotated" if world.kind == "landmarks" else None
    if compare and compare != "none":
        summary["compare"], fig = landmark_experiment(model, world, compare, lens, origin, grid,
                                                      nest, main, shade, cfg, timings, height)
        written.append(fig)
    summary["figures"] = [p.name for p in written]
    summary["timings_s"] = {k: round(v, 2) for k, v in timings.seconds.items()}
    np.savez_compressed(out / "predictions.npz", grid_positions_ned_m=main.preds.positions_ned_m,
                        grid_output_xy=main.preds.output_xy,
                        train_positions_ned_m=train.positions_ned_m,
                        train_gaze_yaw_rad=train.gaze_yaw_rad, train_output_xy=train.output_xy,
                        nest_ned_m=np.asarray(nest))
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    (out / "report.md").write_text(report_markdown(summary), encoding="utf-8")
    return summary



def landmark_experiment(model: BearingNet, world: Any, compare_kind: str, lens: LensModel,
                        origin: tuple[float, float], grid: Grid, nest: tuple[float, float],
                        base: GridResult, shade: tuple[figures.Obstacle, ...], cfg: EvalConfig,
                        timings: Timings, height_m: float) -> tuple[dict[str, Any], Path]:
    from homing.sitl.world import WorldError, build_world

    try:
        other = build_world(compare_kind, world.seed, nest_enu_m=world.nest_enu_m)
    except WorldError as e:
        raise EvaluationError(f"--compare-world: {e}") from None
    turned = grid_predictions(
        model, lambda: view_renderer(other, lens, origin, cfg.views, height_m, cfg.conditions),
        grid, nest, timings, "compare", **_grid_options(cfg),
        cache_key=lambda pos: views_cache_key(other, lens, origin, height_m, cfg.views, pos,
                                              cfg.conditions))
    stats = turned.preds.stats()
    base_point = base.conv.point_ne_m
    expected = None if base_point is None else rotate_about_ne(base_point, nest,
                                                               LANDMARK_ROTATION_DEG)
    got = turned.conv.point_ne_m
    block: dict[str, Any] = {
        "world": other.kind,
        "eval_error_deg_mean": stats.mean_deg, "eval_error_deg_std": stats.std_deg,
        "confidence_mean": float(turned.preds.confidence.mean()),
        "follows_array_deg": follows_array_deg(base, turned, LANDMARK_ROTATION_DEG),
        "expected_convergence_point_ned_m": None if expected is None else list(expected),
        "convergence_vs_expected_m": None if expected is None or got is None
        else float(math.hypot(got[0] - expected[0], got[1] - expected[1])),
        **conv_summary(turned.conv),
    }
    maps = [map_data(base, shade, f"{world.kind}"),
            map_data(turned, obstacles(other, origin), f"{other.kind}")]
    fig = figures.landmark_figure(cfg.out_dir / "landmarks.png", maps,
                                  [base.field_ne(), turned.field_ne()],
                                  [base.conv, turned.conv], expected)
    return block, fig
