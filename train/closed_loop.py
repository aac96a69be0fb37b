"""`homing-eval closed-loop`: homing from a ring of starting points in the learning flight's own
simulated world, without the SITL vehicle: a kinematic closed loop for ablations.

    homing-eval closed-loop FLIGHT --model model.onnx
        [--method view|perfect-memory|network|paper]
        [--memory memory.npz] [--gazes K] [--starts 12] [--radius 5] [--max-steps 60]
        [--jpeg 90] [--conditions clear|overcast|evening|field|FILE] [--fixed-step]
        [--no-veto] [--out result.json]

Each look renders the raw frame at the true pose (sitl.render, the flight's world, JPEG-coded
as the SITL camera stream is), runs the onboard pipeline (deploy.pipeline: unwarp, engine) and
decides with the onboard controller's own `decisions.decide_look`, with the method's rules;
the vehicle then reaches the step's target exactly, plus `--position-noise` metres of
Gaussian error (a position controller's rest error), and yaws to the step's heading. What it
leaves out is the SITL's dynamics, settling and odometry drift: it measures the homing
method, and `homing-sitl campaign` measures the whole vehicle. The outcome is judged on the
truth as the campaign judges it: home = declared arrival within 0.25 m of the nest.

Prints one JSON line (and writes it to --out): per-run steps, final distance, outcome, and
the totals.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from homing.deploy import conventions as cv
from homing.deploy.controller import ControllerConfig
from homing.deploy.decisions import ARRIVED, HOLD, LookHistory, decide_look
from homing.deploy.engine import InferenceEngine
from homing.deploy.formats.cli import ExitCode, UsageError
from homing.deploy.formats.learning_flight import FlightError, read_flight
from homing.deploy.formats.view_memory import ViewMemoryError, load_view_memory
from homing.deploy.options import MEMORY_METHODS, METHODS, PAPER, VIEW, view_homing
from homing.deploy.pipeline import Pipeline
from homing.deploy.refine import RefineConfig
from homing.deploy.unwarp import to_gray
from homing.deploy.view_memory import memory_from_flight
from homing.sitl.conditions import CONDITIONS_HELP, add_conditions_argument

DESCRIPTION = ("Home from a ring of starting points in the learning flight's simulated world "
               "through the onboard pipeline and decisions (no SITL vehicle): an ablation "
               "of the homing method.")


@dataclass(frozen=True)
class LoopConfig:
    method: str = VIEW
    gazes: int = 1
    starts: int = 12
    radius_m: float = 5.0
    max_steps: int = 60
    jpeg_quality: int = 90
    position_noise_m: float = 0.01
    seed: int = 0
    fixed_step: bool = False      # view: the fixed 0.25 m step far out (no adaptive step)
    conditions: str = "clear"     # the homing's field conditions (sitl/conditions.py)
    no_veto: bool = False         # view: the network's bearing far out even against the views


def run_loop(flight_dir: Path, model: Path, cfg: LoopConfig,
             memory_path: Path | None = None) -> dict[str, Any]:
    from homing.sitl.campaign import starting_points_ne
    from homing.sitl.conditions import load_conditions
    from homing.sitl.mission import SUCCESS_RADIUS_M
    from homing.sitl.render import CameraPose, Renderer
    from homing.sitl.world import World
    from homing.train.eval_views import camera_height_m

    flight = read_flight(flight_dir)
    lens = flight.meta.lens
    if flight.meta.origin_enu_m is None or flight.meta.world is None:
        raise UsageError(f"{flight_dir}: not a simulated flight (no world to home in)")
    world = World.from_dict(flight.meta.world, str(flight_dir / "meta.json"))
    renderer = Renderer(world, lens, conditions=load_conditions(cfg.conditions))
    height = camera_height_m(flight)
    origin = np.asarray(flight.meta.origin_enu_m, dtype=np.float64)
    nest = np.asarray(flight.meta.nest_ned_m, dtype=np.float64)
    pipeline = Pipeline(lens, InferenceEngine(model, lens), gazes=cfg.gazes)
    view = None
    if cfg.method in MEMORY_METHODS:
        memory = (load_view_memory(memory_path) if memory_path is not None
                  else memory_from_flight(flight))
        view = view_homing(memory, cfg.method, adaptive_step=not cfg.fixed_step,
                           config=RefineConfig(veto_deg=None) if cfg.no_veto else None)
    rules = ControllerConfig()   # the onboard defaults: min confidence, step, arrival test
    mount = math.radians(lens.yaw_offset_deg)
    rng = np.random.default_rng(cfg.seed)

    def frame(ne: np.ndarray, yaw: float, index: int) -> np.ndarray:
        east, north = np.asarray(cv.enu_from_ned(ne)) + origin
        raw = renderer.raw(CameraPose(float(east), float(north), yaw, height), frame_index=index,
                           time_s=index / 2.0)
        ok, buf = cv2.imencode(".jpg", raw, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        return to_gray(cv2.imdecode(buf, cv2.IMREAD_COLOR))

    runs = []
    for i, start in enumerate(starting_points_ne(cfg.starts, cfg.radius_m)):
        pos, yaw = nest + start, float(rng.uniform(-math.pi, math.pi))
        history, steps, looks, outcome, modes = LookHistory(), 0, 0, "max_steps", []
        while steps < cfg.max_steps and looks < 3 * cfg.max_steps:
            looks += 1
            look = pipeline.look(frame(pos, yaw, 1000 * i + looks), yaw)
            d = decide_look(look, float(pos[0]), float(pos[1]), history, rules, None, view)
            modes.append((d.view or {}).get("mode", "network"))
            if d.decision == ARRIVED:
                outcome = "arrived"
                break
            if d.decision == HOLD or d.plan is None:
                continue
            steps += 1
            pos = np.array([d.plan.north_m, d.plan.east_m]) + rng.normal(
                0.0, cfg.position_noise_m, 2)
            yaw = float(cv.wrap_angle(d.plan.yaw_rad - mount))
        final = float(np.hypot(*(pos - nest)))
        runs.append({"start": i, "steps": steps, "looks": looks, "outcome": outcome,
                     "final_distance_m": round(final, 4),
                     "home": outcome == "arrived" and final <= SUCCESS_RADIUS_M,
                     "modes": modes})
    home = [r for r in runs if r["home"]]
    return {"flight": str(flight_dir), "model": str(model), "method": cfg.method,
            "conditions": cfg.conditions,
            "gazes": cfg.gazes, "world_seed": world.seed, "runs": len(runs),
            "home": len(home),
            "false_arrivals": sum(r["outcome"] == "arrived" and not r["home"] for r in runs),
            "mean_steps": round(float(np.mean([r["steps"] for r in home])), 2) if home else None,
            "mean_final_distance_m": round(float(np.mean([r["final_distance_m"]
                                                          for r in runs])), 4),
            "config": cfg.__dict__, "per_run": runs}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("flight", type=Path, help="a simulated learning flight folder")
    p.add_argument("--model", type=Path, required=True, help="model.onnx trained on it")
    p.add_argument("--method", choices=METHODS, default=VIEW,
                   help="homing-onboard's --method (view)")
    p.add_argument("--memory", type=Path, default=None,
                   help="view memory (default: built from the flight)")
    p.add_argument("--gazes", type=int, default=1, help="gaze rolls per look (1)")
    p.add_argument("--starts", type=int, default=12, help="starting points (12)")
    p.add_argument("--radius", type=float, default=5.0, help="their distance, m (5)")
    p.add_argument("--max-steps", type=int, default=60, help="step budget per run (60)")
    p.add_argument("--jpeg", type=int, default=90, help="JPEG quality of the frames (90)")
    p.add_argument("--position-noise", type=float, default=0.01, metavar="M",
                   help="rest error of a reached target (0.01 m)")
    p.add_argument("--seed", type=int, default=0, help="starting yaws and noise (0)")
    add_conditions_argument(p, help="render the homing under these field conditions (the "
                            f"learning flight keeps its own): {CONDITIONS_HELP}")
    p.add_argument("--fixed-step", action="store_true",
                   help="view, perfect-memory: fixed 0.25 m steps far out (the ablation "
                        "without the adaptive step)")
    p.add_argument("--no-veto", action="store_true",
                   help="view: follow the network far out even where it differs from the best "
                        "match by more than 45 deg (the ablation before issue 17's memory veto)")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")


def run(args: argparse.Namespace) -> int:
    if args.method == PAPER and args.gazes != 1:
        raise UsageError("--method paper: one gaze (drop --gazes)")
    if args.method not in MEMORY_METHODS and args.memory is not None:
        raise UsageError(f"--memory is for --method view or perfect-memory, not "
                         f"{args.method}")
    if args.no_veto and args.method != VIEW:
        raise UsageError(f"--no-veto is for --method view, not {args.method}")
    if not (args.starts >= 1 and args.radius > 0 and args.max_steps >= 1
            and 1 <= args.jpeg <= 100 and args.position_noise >= 0):
        raise UsageError("--starts, --max-steps >= 1; --radius > 0; --jpeg 1-100; "
                         "--position-noise >= 0")
    cfg = LoopConfig(args.method, args.gazes, args.starts, args.radius, args.max_steps,
                     args.jpeg, args.position_noise, args.seed, args.fixed_step,
                     args.conditions, args.no_veto)
    try:
        result = run_loop(args.flight, args.model, cfg, args.memory)
    except (FlightError, ViewMemoryError, ValueError) as e:
        raise UsageError(str(e)) from None
    text = json.dumps(result)
    if args.out is not None:
        args.out.write_text(text + "\n", encoding="utf-8")
    summary = {k: result[k] for k in ("method", "gazes", "runs", "home", "false_arrivals",
                                      "mean_steps", "mean_final_distance_m")}
    print(json.dumps(summary))
    return ExitCode.OK

