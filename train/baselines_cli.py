"""`homing-eval baselines FLIGHT --out b/ [--on-flight OTHER | --eval-grid 0.25]`: perfect
memory and RIDF descent (train/baselines.py) on the views and locations the CNN is scored on,
the CNN beside them with `--run`.

    b/summary.json     per method: error (mean, std, median), memory bytes onboard, time per
                       look on one core (median of --timing-looks looks, measured here)
    b/table.md         the same as a markdown table
    b/memory.npz       what perfect memory keeps onboard (deploy.formats.view_memory)
    b/nest_view.npz    what RIDF descent keeps onboard: the nest view alone
    b/METHOD/*.png     each method's bearing and error maps (and stream plot on a grid)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.formats.cli import ExitCode, UsageError

DESCRIPTION = ("Score the classic baselines (perfect memory, RIDF descent) on the same views "
               "and locations as the CNN: the unseen grid rendered in the flight's world "
               "(--eval-grid, default 0.25 m) or another flight's frames (--on-flight). Writes "
               "summary.json and table.md with the error, the memory onboard and the time per "
               "look on one core of each method.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("flight", type=Path, help="the learning flight the baselines remember")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--on-flight", type=Path, default=None, metavar="OTHER",
                       help="score on every location of this other flight (its own frames)")
    where.add_argument("--eval-grid", type=float, default=None, metavar="M",
                       help="score on the unseen grid at this spacing (default 0.25 m)")
    p.add_argument("--eval-size", type=float, default=10.0, metavar="M",
                   help="side of the unseen grid in metres, centred on the nest (default 10)")
    p.add_argument("--world-file", type=Path, default=None,
                   help="render the grid in this world file instead of the flight's world")
    p.add_argument("--views", choices=("panorama", "raw"), default="panorama",
                   help="grid views: the renderer's panorama (fast) or raw donuts + unwarp")
    p.add_argument("--view-cache", type=Path, default=None, metavar="DIR",
                   help="homing-eval's view cache: the grid's views are then the very ones "
                        "the CNN was scored on")
    p.add_argument("--run", type=Path, default=None,
                   help="also score this homing-train run's CNN on the same views")
    p.add_argument("--gazes", type=int, default=1, metavar="K",
                   help="with --run, also score the CNN's K-gaze look (K divides 90) as "
                        "homing-eval --gazes K does")
    p.add_argument("--exclude-radius", type=float, default=None, metavar="M",
                   help="views closer than this to the nest are not scored (default: the "
                        "run's, else the dataset's 0.05 m)")
    p.add_argument("--batch", type=int, default=64, help="views rendered per batch")
    p.add_argument("--timing-looks", type=int, default=30, metavar="N",
                   help="time each method over N looks (median; default 30)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


@dataclass(frozen=True)
class BaselineConfig:
    flight_dir: Path
    out_dir: Path
    on_flight: Path | None = None
    grid_spacing_m: float = 0.25
    grid_size_m: float = 10.0
    world_file: Path | None = None
    views: str = "panorama"
    view_cache: Path | None = None
    run_dir: Path | None = None
    exclude_radius_m: float | None = None
    batch_size: int = 64
    timing_looks: int = 30
    progress: bool = True
    gazes: int = 1


def config_from_args(args: argparse.Namespace) -> BaselineConfig:
    if args.batch < 1:
        raise UsageError(f"--batch must be >= 1, got {args.batch}")
    if args.timing_looks < 1:
        raise UsageError(f"--timing-looks must be >= 1, got {args.timing_looks}")
    if args.exclude_radius is not None and not args.exclude_radius >= 0:
        raise UsageError(f"--exclude-radius must be >= 0, got {args.exclude_radius}")
    from homing.deploy.engine import gaze_offsets_deg

    try:
        gaze_offsets_deg(args.gazes)
    except ValueError as e:
        raise UsageError(f"--gazes: {e}") from None
    if args.gazes > 1 and args.run is None:
        raise UsageError("--gazes scores the CNN's K-gaze look: give the CNN with --run")
    if args.eval_grid is not None and not args.eval_grid > 0:
        raise UsageError(f"--eval-grid must be > 0, got {args.eval_grid}")
    if args.on_flight is not None and (args.world_file or args.view_cache
                                       or args.views != "panorama"):
        raise UsageError("--on-flight scores the flight's own frames: --world-file, --views "
                         "and --view-cache do not apply")
    return BaselineConfig(args.flight, args.out, args.on_flight,
                          0.25 if args.eval_grid is None else args.eval_grid, args.eval_size,
                          args.world_file, args.views, args.view_cache, args.run,
                          args.exclude_radius, args.batch, args.timing_looks, not args.quiet,
                          args.gazes)


def run(args: argparse.Namespace) -> int:
    from homing.deploy.formats.view_memory import ViewMemoryError
    from homing.train.evaluate import EvaluationError

    cfg = config_from_args(args)
    try:
        summary = run_baselines(cfg)
    except (EvaluationError, ViewMemoryError, OSError) as e:
        print(f"homing-eval baselines: {e}", file=sys.stderr)
        return ExitCode.USAGE
    print(json.dumps({"out": str(cfg.out_dir), **{
        r["method"]: {"error_deg_mean": r["error_deg_mean"], "memory_bytes": r["memory_bytes"],
                      "time_per_look_cpu_ms": r["time_per_look_cpu_ms"]}
        for r in summary["baselines"]}}))
    return ExitCode.OK


# --- the evaluation views ------------------------------------------------------------------


@dataclass(frozen=True)
class Views:
    """Where the methods are scored and what they need there: scored positions and gazes,
    every location's nest difference (scored or not: neighbours for the descent), which
    locations are scored, and the grid when the locations form one."""

    positions_ne: NDArray[np.float64]       # all locations
    scored: NDArray[np.int64]               # indices into positions_ne
    gaze_yaw_rad: NDArray[np.float64]       # of the scored views
    nest_diff: NDArray[np.float64]          # all locations
    scores: Any                             # baselines.ViewScores of the scored views
    grid: Any = None                        # evaluate.Grid of positions_ne (grid order)
    shade: tuple = ()
    where: str = ""


def grid_views(cfg: BaselineConfig, flight: Any, scores: Any, radius: float) -> Views:
    from homing.deploy.formats.progress import Progress
    from homing.deploy.ridf import view_code
    from homing.deploy.view_memory import nest_difference
    from homing.train.eval_report import obstacles
    from homing.train.eval_run import world_for
    from homing.train.eval_scoring import eval_grid
    from homing.train.eval_views import (
        cached_batches,
        camera_height_m,
        view_renderer,
        views_cache_key,
    )
    from homing.train.evaluate import EvaluationError, away_from_nest, render_batches

    world = world_for(flight, cfg.world_file)
    origin = flight.meta.origin_enu_m
    if origin is None:
        raise EvaluationError(f"{flight.folder}/meta.json: sitl.origin_enu_m is missing; "
                              f"cannot place the flight in the world")
    lens, nest = flight.meta.lens, flight.meta.nest_ned_m
    height = camera_height_m(flight)
    grid = eval_grid(nest, cfg.grid_size_m, cfg.grid_spacing_m)
    points = grid.points_ne()
    mask = away_from_nest(points, nest, radius)
    positions = points[mask]
    bar = Progress(len(positions), "views", unit="views", enabled=cfg.progress)
    update = bar.update

    def make_render():
        return view_renderer(world, lens, origin, cfg.views, height)

    if cfg.view_cache is not None:  # the key homing-eval uses: the same views
        key = views_cache_key(world, lens, origin, height, cfg.views, positions)
        batches = cached_batches(cfg.view_cache / f"views-{key}.npy", make_render, positions,
                                 cfg.batch_size, [], {}, update)
    else:
        batches = render_batches(make_render(), positions, cfg.batch_size, progress=update)
    with bar:
        for batch in batches:
            scores.add(batch)
    diff = np.empty(len(points))
    diff[mask] = scores.nest_diff
    render = make_render() if (~mask).any() else None
    for i in np.flatnonzero(~mask):  # the nest's grid point: a neighbour, never scored
        diff[i] = nest_difference(view_code(render(*points[i])), scores.memory)
    return Views(points, np.flatnonzero(mask), np.zeros(int(mask.sum())), diff, scores, grid,
                 obstacles(world, origin),
                 f"the unseen grid ({cfg.grid_size_m:g} m at {cfg.grid_spacing_m:g} m, "
                 f"{world.kind} seed {world.seed})")


def flight_views(cfg: BaselineConfig, other: Any, scores: Any, radius: float) -> Views:
    from homing.deploy.ridf import view_code
    from homing.deploy.unwarp import Unwarper
    from homing.deploy.view_memory import nest_difference
    from homing.train.eval_flight import flight_shading
    from homing.train.eval_views import flight_dataset, north_views

    data = flight_dataset(other, radius)
    panos, gaze = north_views(data)
    for start in range(0, len(panos), cfg.batch_size):
        scores.add(panos[start:start + cfg.batch_size])
    diff = np.empty(len(other))
    diff[data.location_ids] = scores.nest_diff
    unwarp = Unwarper(other.meta.lens)
    for i in data.excluded_ids:
        diff[i] = nest_difference(view_code(unwarp(other.frame(int(i)))), scores.memory)
    return Views(other.positions_ned_m(), data.location_ids, gaze, diff, scores, None,
                 flight_shading(other), f"flight `{other.folder}` ({len(data.location_ids)} "
                                        f"locations)")


# --- the whole comparison ------------------------------------------------------------------


def run_baselines(cfg: BaselineConfig) -> dict[str, Any]:
    from homing.deploy.dataset import DEFAULT_EXCLUDE_RADIUS_M
    from homing.deploy.formats.learning_flight import FlightError, read_flight
    from homing.deploy.formats.view_memory import save_view_memory
    from homing.deploy.view_memory import memory_from_flight
    from homing.train.baselines import ViewScores, nest_only
    from homing.train.eval_flight import check_calibration
    from homing.train.evaluate import EvaluationError

    t_start = time.perf_counter()
    try:
        flight = read_flight(cfg.flight_dir)
        other = read_flight(cfg.on_flight) if cfg.on_flight is not None else None
    except FlightError as e:
        raise EvaluationError(str(e)) from None
    model, run_summary = None, {}
    if cfg.run_dir is not None:
        from homing.train.eval_run import load_run

        model, run_summary = load_run(cfg.run_dir)
        check_calibration(cfg.run_dir, run_summary, flight)
    if other is not None:
        from homing.deploy.formats.calib import calibration_hash

        mine, theirs = (calibration_hash(f.meta.lens) for f in (flight, other))
        if mine != theirs:
            raise EvaluationError(f"{other.folder / 'meta.json'}: calibration hash "
                                  f"{theirs[:16]}... differs from the learning flight's "
                                  f"{mine[:16]}... ({flight.folder / 'meta.json'})")
    radius = cfg.exclude_radius_m
    if radius is None:
        value = run_summary.get("exclude_radius_m")
        radius = float(value) if isinstance(value, int | float) else DEFAULT_EXCLUDE_RADIUS_M
    memory = memory_from_flight(flight)
    scores = ViewScores(memory, model, keep_samples=cfg.timing_looks, gazes=cfg.gazes)
    t0 = time.perf_counter()
    views = (flight_views(cfg, other, scores, radius) if other is not None
             else grid_views(cfg, flight, scores, radius))
    views_s = time.perf_counter() - t0
    nest = (other or flight).meta.nest_ned_m
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    memory_bytes = save_view_memory(memory, cfg.out_dir / "memory.npz").stat().st_size
    nest_mem = nest_only(memory)
    nest_bytes = save_view_memory(nest_mem, cfg.out_dir / "nest_view.npz").stat().st_size
    rows, figures_written = method_rows(cfg, views, nest, memory_bytes, nest_mem, nest_bytes,
                                        model)
    summary: dict[str, Any] = {
        "flight": str(cfg.flight_dir), "source": "flight" if other is not None else "grid",
        "on_flight": None if other is None else str(other.folder),
        "grid_size_m": None if other is not None else cfg.grid_size_m,
        "grid_spacing_m": None if other is not None else cfg.grid_spacing_m,
        "views": "flight frames" if other is not None else cfg.views,
        "exclude_radius_m": radius, "locations": int(len(views.scored)),
        "memory_views": len(memory), "run": None if cfg.run_dir is None else str(cfg.run_dir),
        "gaze": "northward (whole-degree roll nearest north on a flight; exact on the grid)",
        "descent_gradient": ("least-squares plane through each location and its nearest "
                             "neighbours spanning both directions (the 4 grid neighbours at "
                             "+-spacing on the grid: the central difference)"),
        "where": views.where,
        "baselines": rows, "figures": figures_written,
        "timings_s": {"views_s": round(views_s, 2),
                      "total_s": round(time.perf_counter() - t_start, 2)},
    }
    from homing.train.baselines import table_markdown

    (cfg.out_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n",
                                              encoding="utf-8")
    (cfg.out_dir / "table.md").write_text(table_markdown(rows, views.where), encoding="utf-8")
    return summary


def method_rows(cfg: BaselineConfig, views: Views, nest: tuple[float, float],
                memory_bytes: int, nest_mem: Any, nest_bytes: int, model: Any
                ) -> tuple[list[dict[str, Any]], list[str]]:
    """Per method: its Predictions (unit vectors for the baselines), the table row with its
    measured time per look, and its maps."""
    from homing.deploy.ridf import view_code
    from homing.deploy.view_memory import best_match, nest_difference
    from homing.train.baselines import (
        BaselineRow,
        descent_relative_rad,
        fit_plane_gradient,
        median_time_ms,
        neighbourhood,
        plane_gradients,
    )
    from homing.train.eval_flight import no_flow
    from homing.train.eval_report import conv_summary
    from homing.train.evaluate import Predictions, error_by_distance

    s = views.scores
    pos = views.positions_ne[views.scored]
    grads = plane_gradients(views.positions_ne, views.nest_diff, at=views.scored)
    sel = neighbourhood(views.positions_ne, int(views.scored[0]))
    off0 = views.positions_ne[sel] - views.positions_ne[views.scored[0]]
    vals0 = views.nest_diff[sel]
    samples = s.samples

    def pm_look(v: NDArray[np.uint8]) -> Any:
        return best_match(view_code(v), s.memory)

    def descent_look(v: NDArray[np.uint8]) -> Any:
        return nest_difference(view_code(v), nest_mem), fit_plane_gradient(off0, vals0)

    def unit(rel: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(cv.network_target(rel), dtype=np.float64)

    methods = [
        ("perfect_memory", unit(np.asarray(s.pm_rel_rad)), memory_bytes, pm_look,
         f"{len(s.memory)} stored views, best match over all turns"),
        ("ridf_descent", unit(descent_relative_rad(grads, views.gaze_yaw_rad)), nest_bytes,
         descent_look, "the nest view; gradient from neighbouring locations"),
    ]
    if model is not None:
        look, cnn_bytes, what = cnn_look(cfg.run_dir, model)
        methods.insert(0, ("cnn", s.cnn_output(), cnn_bytes, look, what))
        if cfg.gazes > 1:
            look_k, _, what_k = cnn_look(cfg.run_dir, model, cfg.gazes)
            methods.insert(1, (f"cnn_k{cfg.gazes}", s.cnn_output(k_gazes=True), cnn_bytes,
                               look_k, what_k))
    rows, written = [], []
    for name, xy, nbytes, look, note in methods:
        preds = Predictions(pos, views.gaze_yaw_rad, xy, nest)
        wall_ms, cpu_ms = median_time_ms(look, samples)
        row = BaselineRow(name, preds.errors_deg, int(nbytes), wall_ms, cpu_ms, len(samples),
                          note)
        paths, grid = method_figures(cfg.out_dir / name, views, preds, nest, name)
        rows.append({**row.as_dict(error_by_distance(preds)),
                     **(conv_summary(grid.conv) if grid is not None else no_flow(nest))})
        written += [f"{name}/{p.name}" for p in paths]
    return rows, written


def cnn_look(run_dir: Path | None, model: Any, gazes: int = 1) -> tuple[Any, int, str]:
    """One CNN look as onboard: the run's model.onnx through deploy.engine on one thread
    (infer_gazes for K > 1); without it, the BearingNet in torch (one thread, the K rolls as
    one batch) and its fp32 parameter bytes."""
    onnx = None if run_dir is None else run_dir / "model.onnx"
    if onnx is not None and onnx.exists():
        from homing.deploy.engine import InferenceEngine

        engine = InferenceEngine(onnx, threads=1)
        what = f"{onnx.name} (onnxruntime, 1 thread)"
        if gazes == 1:
            return engine.infer, onnx.stat().st_size, what
        return (lambda v: engine.infer_gazes(v, gazes)), onnx.stat().st_size, \
            f"{what}, {gazes}-gaze look"
    import torch

    from homing.deploy.engine import gaze_views
    from homing.train.evaluate import panorama_input

    torch.set_num_threads(1)

    def look(v: NDArray[np.uint8]) -> Any:
        with torch.inference_mode():
            return model(panorama_input(gaze_views(v, gazes) if gazes > 1 else v[None]))

    params = sum(p.numel() for p in model.parameters())
    return look, 4 * params, "model.pt in torch (1 thread; no model.onnx in the run)"


def method_figures(out: Path, views: Views, preds: Any, nest: tuple[float, float],
                   name: str) -> tuple[list[Path], Any]:
    """A method's maps, and its GridResult (flow and catchment) when the locations are a
    grid (else None)."""
    from homing.train.eval_flight import as_grid_result, location_figures
    from homing.train.eval_scoring import GridResult
    from homing.train.evaluate import grid_convergence

    out.mkdir(parents=True, exist_ok=True)
    title = f"{name.replace('_', ' ')}, {views.where}"
    if views.grid is not None:
        mask = np.zeros(len(views.positions_ne), dtype=bool)
        mask[views.scored] = True
        grid = GridResult(views.grid, mask, preds, preds,
                          grid_convergence(views.grid, preds, mask), {})
    else:
        grid = as_grid_result(views.positions_ne, preds, preds)
    label = "unseen grid" if views.grid is not None else "flight locations"
    return location_figures(out, grid, preds, nest, views.shade, title, label), grid
