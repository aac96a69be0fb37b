"""`homing-sitl campaign`: homing campaigns as in the paper, many visual-homing runs.

    homing-sitl campaign --pattern spiral|grid --runs 12 --out campaign/ [--jobs N]
        [--executor local|ray] [--address ray://HOST:10001] [--shared-network] ...

- The learning flight is rendered (`homing-sitl learning-flight`'s `fly`: the true poses at the
  pattern's points, as the paper's simulated flights) once for the campaign.
- Each run trains its own network (`homing-train --seed train_seed + run`) and exports it,
  or all runs share one (`--shared-network`).
- Run i starts at starting point i mod `--starts` (default 12, evenly spaced on a circle of
  `--start-radius` metres, the learning area's edge, first one north): the SITL vehicle boots at
  the nest, a ground-station script flies it there (no drift: the start is where the paper puts
  it) with a seeded random heading, and `homing-onboard` homes it.
- The outcome per run is judged on the SITL's truth file as in the mission (within 0.25 m of
  the nest = home); the report has successes, steps, final errors, the mean trajectory per
  starting point, beside the paper's figures (spiral: 10 of 12 home, 33.5 steps on average;
  grid: 0 of 12).

Runs go to a local process pool (`--jobs`) or to Ray (`--executor ray`, the `homing[cluster]`
extra); with Ray on several machines the output folder must be on a shared file system.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.formats.truth import read_truth
from homing.sitl.conditions import load_conditions
from homing.sitl.gcs_driver import GUIDED_MODE, GcsDriver, NedTarget
from homing.sitl.mission import (
    ALTITUDE_M,
    EDGE_M,
    MEMORY_METHODS,
    SUCCESS_RADIUS_M,
    WAYPOINT_TOL_M,
    MissionConfig,
    Progress,
    add_mission_arguments,
    build_memory,
    conditions_pair,
    homing_outcome,
    pattern_offsets_ne,
    start_vehicle,
    truth_info,
    truth_track,
    visual_homing,
    write_json,
)
from homing.sitl.mission_external import relay_url
from homing.sitl.mission_tools import ToolError, run_tool

PROG: Final = "homing-sitl campaign"
# The paper's homing campaigns (12 runs from the learning area's edge).
PAPER: Final = {"spiral": {"runs": 12, "successes": 10, "mean_steps": 33.5},
                "grid": {"runs": 12, "successes": 0, "mean_steps": None}}


@dataclass(frozen=True)
class CampaignConfig:
    out: Path
    pattern: str = "spiral"
    runs: int = 12
    starts: int = 12
    start_radius_m: float = EDGE_M
    world: str = "forest"
    seed: int = 1
    preset: str = "paper"
    int8: bool = True
    shared_network: bool = False
    model: Path | None = None       # a given network for every run (nothing is trained)
    train_seed: int = 0
    max_steps: int = 100
    camera_size: int = 480
    camera_fps: float = 15.0
    drift: str = "none"
    jobs: int = 1
    executor: str = "local"
    address: str | None = None
    grid_size_m: float = 10.0
    grid_spacing_m: float = 1.0
    learning_conditions: str = "clear"   # the rendered learning flight (sitl/conditions.py)
    homing_conditions: str = "clear"     # the homing runs' camera stream
    quiet: bool = False
    onboard_args: tuple[str, ...] = ()
    method: str = "view"
    autopilot: str | None = None     # an external autopilot's udpin: URL: the runs in turn
    speedup: float = 1.0             # homing-sitl run --speedup (docs/sitl.md)

    def __post_init__(self) -> None:
        checks = [
            (self.pattern in ("spiral", "grid"), f"--pattern {self.pattern!r}: spiral or grid"),
            (self.runs >= 1, f"--runs {self.runs}: must be >= 1"),
            (self.starts >= 1, f"--starts {self.starts}: must be >= 1"),
            (0 < self.start_radius_m <= 12, f"--start-radius {self.start_radius_m}: 0 to 12 m "
                                            "(the onboard geofence is 15 m)"),
            (self.jobs >= 1, f"--jobs {self.jobs}: must be >= 1"),
            (self.executor in ("local", "ray"), f"--executor {self.executor!r}: local or ray"),
            (self.max_steps >= 1, f"--max-steps {self.max_steps}: must be >= 1"),
            (self.model is None or self.model.is_file(), f"--model {self.model}: no such file"),
            (self.autopilot is None or (self.jobs == 1 and self.executor == "local"),
             f"--autopilot with --jobs {self.jobs} --executor {self.executor}: one vehicle "
             "flies the runs in turn (--jobs 1, local)"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        if self.autopilot is not None:
            relay_url(self.autopilot)   # a ValueError saying which URLs serve

    def mission(self, out: Path) -> MissionConfig:
        """The mission settings a run shares (vehicle, camera, world)."""
        return MissionConfig(out=out, world=self.world, seed=self.seed, pattern=self.pattern,
                             drift=self.drift, preset=self.preset, int8=self.int8,
                             max_steps=self.max_steps, camera_size=self.camera_size,
                             camera_fps=self.camera_fps, quiet=self.quiet,
                             onboard_args=self.onboard_args, method=self.method,
                             learning_conditions=self.learning_conditions,
                             homing_conditions=self.homing_conditions, autopilot=self.autopilot,
                             speedup=self.speedup)


def starting_points_ne(count: int, radius_m: float) -> NDArray[np.float64]:
    """(count, 2) (north, east) metres from the nest, evenly spaced, the first due north."""
    angles = 2 * math.pi * np.arange(count) / count
    return np.stack([radius_m * np.cos(angles), radius_m * np.sin(angles)], axis=1)


@dataclass(frozen=True)
class RunSpec:
    """One visual-homing run; plain values so that it pickles for a pool or Ray."""

    index: int
    start_index: int
    start_ne_m: tuple[float, float]
    yaw_rad: float
    folder: Path
    model: Path | None          # None: train its own into folder/net
    flight: Path
    train_seed: int
    config: CampaignConfig
    memory: Path | None = None  # the flight's view memory (--method view)


def run_specs(cfg: CampaignConfig, flight: Path, shared_model: Path | None,
              memory: Path | None = None) -> list[RunSpec]:
    starts = starting_points_ne(cfg.starts, cfg.start_radius_m)
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0xCA4B]))
    yaws = rng.uniform(-math.pi, math.pi, cfg.runs)
    return [RunSpec(i, i % cfg.starts, (float(starts[i % cfg.starts][0]),
                                        float(starts[i % cfg.starts][1])),
                    float(cv.wrap_angle(yaws[i])), cfg.out / "runs" / f"{i:02d}",
                    shared_model, flight, cfg.train_seed + i, cfg, memory)
            for i in range(cfg.runs)]


# --- networks -------------------------------------------------------------------------------


def train_network(flight: Path, folder: Path, *, preset: str, seed: int, int8: bool,
                  echo: bool = False) -> Path:
    """homing-train + homing-export into `folder` (reused when the model is already there)."""
    model = folder / ("model-int8.onnx" if int8 else "model.onnx")
    if model.exists():
        return model
    run_tool("homing-train", [flight, "--out", folder / "run", "--preset", preset,
                              "--seed", seed, "--force", "--quiet"],
             folder / "train.log", timeout_s=4 * 3600, echo=echo)
    run_tool("homing-export", [folder / "run", "--out", model, *(["--int8"] if int8 else [])],
             folder / "export.log", timeout_s=3600)
    return model


def render_learning_flight(cfg: CampaignConfig, out: Path) -> Path:
    """The campaign's learning flight at the SITL camera's size (so the calibrations match)."""
    from homing.sitl.learning_flight import fly
    from homing.sitl.world import build_world

    if (out / "poses.csv").exists():
        return out
    shutil.rmtree(out, ignore_errors=True)
    offsets = (pattern_offsets_ne("spiral") if cfg.pattern == "spiral" else
               pattern_offsets_ne("grid"))
    fly(build_world(cfg.world, cfg.seed), out, offsets, size_px=cfg.camera_size,
        extra_vehicle={"pattern": cfg.pattern},
        conditions=None if cfg.learning_conditions == "clear"
        else load_conditions(cfg.learning_conditions))
    return out


# --- one run --------------------------------------------------------------------------------


def run_one(spec: RunSpec) -> dict[str, Any]:
    """Train (unless shared), fly to the start, home; the outcome as a plain dict. Never
    raises for a failed run: the failure is part of the campaign's result."""
    cfg = spec.config
    say = Progress(f"{PROG} run {spec.index:02d}", quiet=cfg.quiet)
    spec.folder.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    result: dict[str, Any] = {"index": spec.index, "start_index": spec.start_index,
                              "start_ne_m": list(spec.start_ne_m), "yaw_rad": spec.yaw_rad,
                              "folder": str(spec.folder)}
    try:
        model = spec.model
        if model is None:
            say(f"training its own network (seed {spec.train_seed})")
            model = train_network(spec.flight, spec.folder / "net", preset=cfg.preset,
                                  seed=spec.train_seed, int8=cfg.int8)
        result["model"] = str(model)
        result.update(home_from(spec, model, say))
        result["status"] = "done"
    except Exception as e:  # noqa: BLE001 (a run's failure is recorded, the campaign goes on)
        result.update(status="failed", reason=f"{type(e).__name__}: {e}")
        say(f"failed: {result['reason']}")
    result["wall_time_s"] = round(time.monotonic() - t0, 1)
    write_json(spec.folder / "run.json", result)
    return result


def home_from(spec: RunSpec, model: Path, say: Callable[[str], None]) -> dict[str, Any]:
    cfg = spec.config
    mission = cfg.mission(spec.folder)
    from homing.sitl.world import build_world

    world = build_world(cfg.world, cfg.seed)
    nest = (float(world.nest_enu_m[0]), float(world.nest_enu_m[1]))
    with start_vehicle(spec.folder, mission, world, drift=cfg.drift,
                       conditions=cfg.homing_conditions) as sitl:
        with GcsDriver.connect(sitl.peer_urls[0], 30.0) as gcs:
            gcs.guided_takeoff(ALTITUDE_M)
            start = NedTarget(spec.start_ne_m[0], spec.start_ne_m[1], -ALTITUDE_M, spec.yaw_rad)
            gcs.fly_to(start, tol_m=WAYPOINT_TOL_M)
            say(f"at starting point {spec.start_index} "
                f"({math.hypot(*spec.start_ne_m):.1f} m out); homing")
            homing = visual_homing(sitl, model, spec.folder / "calib.yaml", spec.folder,
                                   cfg.max_steps, nest, say, cfg.onboard_args, cfg.method,
                                   spec.memory)
            if cfg.autopilot is not None and homing["onboard_outcome"] == "arrived":
                take_back_after_arrival(gcs)
        truth_source = truth_info(sitl)
    truth = read_truth(spec.folder / "truth.jsonl", missing_ok=True)
    track = truth_track(truth, homing["t_start_s"], homing["t_end_s"])
    outcome = homing_outcome(track, nest, homing["step_times_s"], homing["t_start_s"],
                             homing["t_end_s"])
    say(f"{'home' if outcome.success else 'not home'}: {outcome.steps_total} steps, "
        f"final {outcome.final_distance_m:.2f} m")
    at_steps = [track[min(np.searchsorted(track[:, 0], t), len(track) - 1), 1:]
                for t in [homing["t_start_s"], *homing["step_times_s"]]]
    return {"outcome": asdict(outcome), "truth": truth_source,
            "onboard": {k: homing[k] for k in ("onboard_outcome", "onboard_reason",
                                               "onboard_steps", "exit_code")},
            "track_enu_m": track[::5, 1:].round(3).tolist() + [track[-1, 1:].round(3).tolist()],
            "at_steps_enu_m": np.round(at_steps, 3).tolist()}


def take_back_after_arrival(gcs: GcsDriver) -> None:
    """homing-onboard ends an arrival in LOITER (deploy/controller.py `_arrive`); the next
    run on the same external vehicle needs it in GUIDED. Only that LOITER is taken back: a
    vehicle in any other mode stays the pilot's (the next run then refuses it)."""
    view = gcs.wait_view(5.0)
    if view.armed and view.mode == "LOITER":
        gcs.set_mode(GUIDED_MODE)


# --- executors ------------------------------------------------------------------------------


def execute(specs: Sequence[RunSpec], cfg: CampaignConfig, say: Callable[[str], None]
            ) -> list[dict[str, Any]]:
    if cfg.executor == "ray":
        return _execute_ray(specs, cfg, say)
    results = []
    if cfg.jobs == 1:
        for spec in specs:
            results.append(run_one(spec))
            say(f"{len(results)}/{len(specs)} runs done")
        return results
    # spawn: the workers start clean (no threads or sockets inherited from the caller)
    with ProcessPoolExecutor(max_workers=cfg.jobs, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(run_one, spec) for spec in specs]
        for future in as_completed(futures):
            results.append(future.result())
            say(f"{len(results)}/{len(specs)} runs done")
    return sorted(results, key=lambda r: r["index"])


def _execute_ray(specs: Sequence[RunSpec], cfg: CampaignConfig, say: Callable[[str], None]
                 ) -> list[dict[str, Any]]:
    try:
        import ray
    except ImportError:
        raise ValueError("--executor ray needs Ray: pip install 'homing[cluster]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        if cfg.address:
            ray.init(address=cfg.address, log_to_driver=not cfg.quiet)
        else:
            ray.init(num_cpus=cfg.jobs, include_dashboard=False, log_to_driver=not cfg.quiet)
    try:
        remote = ray.remote(num_cpus=1)(run_one)
        pending = {remote.remote(spec): spec.index for spec in specs}
        results = []
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            results.append(ray.get(done[0]))
            pending.pop(done[0])
            say(f"{len(results)}/{len(specs)} runs done (ray)")
        return sorted(results, key=lambda r: r["index"])
    finally:
        if started_here:
            ray.shutdown()


# --- the report -----------------------------------------------------------------------------


def mean_trajectories(results: Sequence[dict[str, Any]], min_runs: int = 1
                      ) -> dict[int, NDArray[np.float64]]:
    """Per starting point with at least `min_runs` runs: the mean position after each step
    over its runs (a run that stopped early keeps its last position)."""
    by_start: dict[int, list[NDArray]] = {}
    for r in results:
        if r.get("status") == "done":
            by_start.setdefault(r["start_index"], []).append(np.asarray(r["at_steps_enu_m"]))
    means = {}
    for k, tracks in by_start.items():
        if len(tracks) < min_runs:
            continue
        n = max(len(t) for t in tracks)
        padded = np.stack([np.vstack([t, np.repeat(t[-1:], n - len(t), axis=0)])
                           for t in tracks])
        means[k] = padded.mean(axis=0)
    return dict(sorted(means.items()))


@dataclass(frozen=True)
class CampaignSummary:
    runs: int
    successes: int
    failed_runs: int                       # the run itself broke (not "not home")
    mean_steps: float | None               # over successful runs
    final_error_m: list[float | None]      # per run (None: the run broke)
    steps: list[int | None]                # per run: steps until home (None: not home)
    success: list[bool]
    mean_final_error_m: float | None
    paper: dict[str, Any] = field(default_factory=dict)
    # the onboard side's own verdict against the truth: it declared arrival and stopped within
    # the success radius (home and it knows it), or declared it farther out (a false arrival)
    arrived_home: int = 0
    false_arrivals: int = 0


def summarize(results: Sequence[dict[str, Any]], pattern: str) -> CampaignSummary:
    outcomes = [r.get("outcome") for r in results]
    success = [bool(o and o["success"]) for o in outcomes]
    steps = [o["steps"] if o and o["success"] else None for o in outcomes]
    finals = [o["final_distance_m"] if o else None for o in outcomes]
    ok_steps = [s for s in steps if s is not None]
    known = [f for f in finals if f is not None]
    declared = [(r.get("onboard") or {}).get("onboard_outcome") == "arrived" and f is not None
                for r, f in zip(results, finals, strict=True)]
    home = [d and f <= SUCCESS_RADIUS_M for d, f in zip(declared, finals, strict=True)]
    return CampaignSummary(
        runs=len(results), successes=sum(success),
        failed_runs=sum(1 for r in results if r.get("status") != "done"),
        mean_steps=round(float(np.mean(ok_steps)), 2) if ok_steps else None,
        final_error_m=finals, steps=steps, success=success,
        mean_final_error_m=round(float(np.mean(known)), 3) if known else None,
        paper=PAPER[pattern], arrived_home=sum(home),
        false_arrivals=sum(declared) - sum(home))


def write_report(cfg: CampaignConfig, results: Sequence[dict[str, Any]],
                 summary: CampaignSummary, wall_time_s: float, command: str) -> Path:
    from homing.sitl.mission_plot import plot_campaign
    from homing.sitl.world import build_world

    world = build_world(cfg.world, cfg.seed)
    nest = np.asarray(world.nest_enu_m)
    means = mean_trajectories(results, min_runs=2)  # one run is its own mean
    starts = nest + cv.enu_from_ned(starting_points_ne(cfg.starts, cfg.start_radius_m))
    done = [r for r in results if r.get("status") == "done"]
    plot = cfg.out / "campaign.png"
    title = (f"{cfg.pattern}-trained, {cfg.world} seed {cfg.seed}: {summary.successes} of "
             f"{summary.runs} home" + (f", {summary.mean_steps:.1f} steps on average"
                                       if summary.mean_steps is not None else ""))
    plot_campaign(plot, world, [np.asarray(r["track_enu_m"]) for r in done],
                  [bool(r["outcome"]["success"]) for r in done], starts, list(means.values()),
                  title=title, success_radius_m=SUCCESS_RADIUS_M,
                  half_extent_m=max(8.0, cfg.start_radius_m + 2.0))
    paper = PAPER[cfg.pattern]
    paper_steps = f"{paper['mean_steps']}" if paper["mean_steps"] is not None else "-"
    ours_steps = f"{summary.mean_steps}" if summary.mean_steps is not None else "-"
    lines = [
        f"# Homing campaign: {cfg.pattern}-trained", "",
        f"`{command}`", "",
        f"{cfg.runs} runs from {cfg.starts} starting points {cfg.start_radius_m:g} m from the "
        f"nest ({cfg.world}, seed {cfg.seed}), "
        f"{network_text(cfg)}, "
        f"{cfg.camera_size} px camera, drift {cfg.drift}; home = the true position within "
        f"{SUCCESS_RADIUS_M} m of the nest; wall time {wall_time_s / 60:.1f} min "
        f"({cfg.jobs} jobs, {cfg.executor}).", "",
        "| | runs | home | mean steps (home runs) | mean final error (m) |",
        "|---|---|---|---|---|",
        f"| ours | {summary.runs} | {summary.successes} | {ours_steps} | "
        f"{summary.mean_final_error_m} |",
        f"| paper | {paper['runs']} | {paper['successes']} | {paper_steps} | - |", "",
        f"Arrival declared by the vehicle within {SUCCESS_RADIUS_M} m of the nest: "
        f"{summary.arrived_home} of {summary.runs}; false arrivals (declared farther out): "
        f"{summary.false_arrivals}.", "",
        "| run | start | home | steps to home | steps sent | final (m) | closest (m) | "
        "path (m) | onboard |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        o = r.get("outcome")
        if o is None:
            lines.append(f"| {r['index']} | {r['start_index']} | failed: {r.get('reason')} "
                         "| | | | | | |")
            continue
        lines.append(f"| {r['index']} | {r['start_index']} | {'yes' if o['success'] else 'no'}"
                     f" | {o['steps'] if o['steps'] is not None else '-'} | {o['steps_total']}"
                     f" | {o['final_distance_m']:.2f} | {o['min_distance_m']:.2f} | "
                     f"{o['path_length_m']:.1f} | {r['onboard']['onboard_outcome']} |")
    lines += ["", "![trajectories](campaign.png)", ""]
    report = cfg.out / "report.md"
    report.write_text("\n".join(lines), encoding="utf-8")
    return report


def network_text(cfg: CampaignConfig) -> str:
    if cfg.model is not None:
        return f"the given network `{cfg.model}` for every run"
    return (f"{'one shared network' if cfg.shared_network else 'a network per run'} "
            f"(homing-train --preset {cfg.preset}, {'int8' if cfg.int8 else 'fp32'})")


def run_campaign(cfg: CampaignConfig, command: str = PROG) -> tuple[CampaignSummary, Path]:
    say = Progress(PROG, quiet=cfg.quiet)
    cfg.out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    flight = cfg.out / "flight"
    shared = cfg.model
    if shared is None or cfg.method in MEMORY_METHODS:
        say(f"rendering the {cfg.pattern} learning flight ({cfg.camera_size} px)")
        render_learning_flight(cfg, flight)
    memory = (build_memory(flight, cfg.out / "memory.npz") if cfg.method in MEMORY_METHODS
              else None)
    if shared is None and cfg.shared_network:
        say(f"training the shared network (homing-train --preset {cfg.preset})")
        shared = train_network(flight, cfg.out / "net", preset=cfg.preset, seed=cfg.train_seed,
                               int8=cfg.int8, echo=not cfg.quiet)
    specs = run_specs(cfg, flight, shared, memory)
    say(f"{len(specs)} runs on {cfg.executor} ({cfg.jobs} jobs)")
    results = execute(specs, cfg, say)
    summary = summarize(results, cfg.pattern)
    wall = time.monotonic() - t0
    doc = {**asdict(summary), "config": asdict(cfg), "wall_time_s": round(wall, 1),
           "command": command, "results": results}
    write_json(cfg.out / "summary.json", doc)
    report = write_report(cfg, results, summary, wall, command)
    return summary, report


# --- over several forest seeds --------------------------------------------------------------


def seed_done(folder: Path) -> bool:
    """A seed's campaign already finished with every run flown (so --seeds can resume)."""
    try:
        doc = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return doc.get("failed_runs") == 0 and len(doc.get("results", ())) == doc.get("runs")


def seeds_table(rows: Sequence[tuple[int, dict[str, Any]]]) -> dict[str, Any]:
    """Per seed and over all: home (declared within the radius, by truth), false arrivals,
    mean steps of the successes, mean final distance."""
    def row(docs: Sequence[dict[str, Any]]) -> dict[str, Any]:
        steps = [st for d in docs for st in d["steps"] if st is not None]
        finals = [f for d in docs for f in d["final_error_m"] if f is not None]
        return {"runs": sum(d["runs"] for d in docs),
                "arrived_home": sum(d["arrived_home"] for d in docs),
                "successes": sum(d["successes"] for d in docs),
                "false_arrivals": sum(d["false_arrivals"] for d in docs),
                "mean_steps": round(float(np.mean(steps)), 2) if steps else None,
                "mean_final_distance_m": round(float(np.mean(finals)), 3) if finals else None,
                "wall_time_s": round(sum(d.get("wall_time_s", 0.0) for d in docs), 1)}
    return {"seeds": {str(seed): row([doc]) for seed, doc in rows},
            "all": row([doc for _, doc in rows])}


def seeds_markdown(table: dict[str, Any], pattern: str, command: str) -> str:
    lines = [f"# {pattern} campaigns over forest seeds {', '.join(table['seeds'])}", "",
             f"`{command}`", "",
             "| seed | home / runs | false arrivals | mean steps | mean final distance | wall |",
             "|---|---|---|---|---|---|"]
    for name, r in [*table["seeds"].items(), ("all", table["all"])]:
        steps = "-" if r["mean_steps"] is None else f"{r['mean_steps']:.2f}"
        final = "-" if r["mean_final_distance_m"] is None else \
            f"{r['mean_final_distance_m']:.3f} m"
        lines.append(f"| {name} | {r['arrived_home']} / {r['runs']} | {r['false_arrivals']} | "
                     f"{steps} | {final} | {r['wall_time_s'] / 60:.1f} min |")
    return "\n".join(lines) + "\n"


def run_seeds(cfg: CampaignConfig, seeds: Sequence[int], command: str) -> dict[str, Any]:
    """The campaign once per forest seed, into OUT/seedN/ (a finished seed is not flown
    again); OUT/seeds.json and OUT/seeds.md hold the table."""
    rows = []
    for seed in seeds:
        folder = cfg.out / f"seed{seed}"
        if not seed_done(folder):
            run_campaign(replace(cfg, seed=seed, out=folder), f"{command} (seed {seed})")
        rows.append((seed, json.loads((folder / "summary.json").read_text(encoding="utf-8"))))
    table = seeds_table(rows)
    write_json(cfg.out / "seeds.json", {**table, "command": command, "pattern": cfg.pattern})
    (cfg.out / "seeds.md").write_text(seeds_markdown(table, cfg.pattern, command),
                                      encoding="utf-8")
    return table


def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--seeds: expected forest seeds like 1,2,3, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds: expected distinct forest seeds like 1,2,3, got {text!r}")
    return seeds


# --- CLI ------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_mission_arguments(p, method="view")
    p.set_defaults(drift="none")
    p.add_argument("--runs", type=int, default=12, help="visual-homing runs (12)")
    p.add_argument("--starts", type=int, default=12,
                   help="starting points on the learning area's edge (12)")
    p.add_argument("--start-radius", type=float, default=EDGE_M,
                   help=f"distance of the starting points from the nest ({EDGE_M} m)")
    p.add_argument("--shared-network", action="store_true",
                   help="one network for every run (default: each run trains its own)")
    p.add_argument("--model", type=Path, default=None,
                   help="use this exported network (and its camera size) for every run: "
                        "nothing is rendered or trained")
    p.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 2) // 2),
                   help="runs at once (default: half the CPUs)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local process pool (default) or Ray (homing[cluster])")
    p.add_argument("--address", default=None, help="Ray cluster address (default: a local Ray)")
    p.add_argument("--seeds", default=None, metavar="S,S,...",
                   help="the campaign once per forest seed (instead of --seed), into "
                        "OUT/seedN/, with the table in OUT/seeds.md; a finished seed is not "
                        "flown again")
    p.add_argument("--autopilot", default=None, metavar="URL",
                   help="fly the runs in turn on an autopilot started elsewhere, whose MAVLink "
                        "arrives at udpin:HOST:PORT (as homing-sitl mission --autopilot; "
                        "implies --jobs 1)")


def run(args: argparse.Namespace) -> int:
    try:
        cfg = CampaignConfig(
            out=args.out, pattern=args.pattern, runs=args.runs, starts=args.starts,
            start_radius_m=args.start_radius, world=args.world, seed=args.seed,
            preset=args.preset, int8=args.int8,
            shared_network=args.shared_network or args.model is not None, model=args.model,
            train_seed=args.train_seed, max_steps=args.max_steps, camera_size=args.camera_size,
            camera_fps=args.camera_fps, drift=args.drift,
            jobs=1 if args.autopilot else args.jobs, autopilot=args.autopilot,
            executor=args.executor, address=args.address, quiet=args.quiet,
            method=args.method, speedup=args.speedup,
            learning_conditions=conditions_pair(args)[0],
            homing_conditions=conditions_pair(args)[1])
    except ValueError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 2
    command = " ".join(["homing-sitl", "campaign", *args.argv])
    if args.seeds is not None:
        try:
            seeds = parse_seeds(args.seeds)
        except ValueError as e:
            print(f"{PROG}: {e}", file=sys.stderr)
            return 2
        try:
            table = run_seeds(cfg, seeds, command)
        except (ToolError, ValueError, OSError) as e:
            print(f"{PROG}: {e}", file=sys.stderr)
            return 3
        print(seeds_markdown(table, cfg.pattern, command), end="")
        return 0
    try:
        summary, report = run_campaign(cfg, command)
    except (ToolError, ValueError, OSError) as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 3
    steps = f", {summary.mean_steps} steps on average" if summary.mean_steps is not None else ""
    print(f"{summary.successes} of {summary.runs} home{steps}"
          f"{f' ({summary.failed_runs} runs failed)' if summary.failed_runs else ''}")
    print(f"report: {report}\nsummary: {cfg.out / 'summary.json'}\n"
          f"plot: {cfg.out / 'campaign.png'}")
    return 0 if summary.failed_runs == 0 else 3
