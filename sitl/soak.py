"""`homing-sitl soak` (`make soak`): homing missions under random, seeded faults.

    homing-sitl soak --missions 6 --seed 1 --out soak/ [--model model.onnx]

Once, unless `--model` is given: a small learning flight rendered around the nest
(`homing-sitl learning-flight`, a 6 x 6 m grid 1.5 m apart at the SITL camera's size),
`homing-train --preset fast --epochs 1`, `homing-export` (cached in OUT/model/).

Per mission (seeded from `--seed` and its index): the SITL vehicle boots 1.5-3 m from the
nest with a random heading and `--faults` drawn by `random_schedule` (its clock starts
at homing-onboard's first setpoint; link faults on homing-onboard's endpoint); a ground-station
script takes off; `homing-onboard` homes (endpoint 1) while `homing-onboard record` records
the camera and telemetry (endpoint 2) until it is SIGKILLed at a random moment. Judged:
- home: the truth file comes within 0.25 m of the nest while homing (as the mission does);
- faults_injected by kind, forbidden_setpoints (the stub's judgement, faults.PeerView);
- crashes: a process that died of an exception or a signal we did not send, a traceback in
  a log, the SITL not exiting cleanly, homing-onboard hanging past its time budget;
- recorder_frames_lost: frames written to the recording folder that its reader does not
  return after the SIGKILL (at most the frame being written).
soak/summary.json has the totals and every mission; the table goes to stdout.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from homing.deploy.formats.cli import ExitCode, run_module
from homing.deploy.formats.homing_log import read_log
from homing.deploy.formats.jsonl import read_jsonl
from homing.deploy.formats.learning_flight import FlightError, read_flight
from homing.deploy.formats.truth import read_truth
from homing.sitl.fault_schedule import KINDS, random_schedule
from homing.sitl.gcs_driver import GcsDriver, GcsError
from homing.sitl.mission import (
    SUCCESS_RADIUS_M,
    build_memory,
    method_args,
    truth_track,
    write_json,
)
from homing.sitl.mission_tools import ToolError, ToolProcess, run_tool
from homing.sitl.process import SitlError, SitlProcess
from homing.sitl.world import KINDS as WORLD_KINDS
from homing.sitl.world import build_world

PROG: Final = "homing-sitl soak"
DESCRIPTION: Final = __doc__.split("\n\n")[0]
ALTITUDE_M: Final = 1.89
GCS, ONBOARD, RECORDER = 0, 1, 2      # the SITL's MAVLink endpoints


@dataclass(frozen=True)
class SoakConfig:
    out: Path
    missions: int = 6
    seed: int = 1
    faults_per_mission: int = 4
    window_s: float = 12.0            # faults start within this long after homing begins
    world: str = "landmarks"
    camera_size: int = 240
    max_steps: int = 40
    model: Path | None = None
    quiet: bool = False

    def __post_init__(self) -> None:
        checks = [(self.missions >= 1, f"--missions {self.missions}: must be >= 1"),
                  (self.faults_per_mission >= 0,
                   f"--faults-per-mission {self.faults_per_mission}: must be >= 0"),
                  (0 < self.window_s <= 600, f"--window {self.window_s}: 0 to 600 s"),
                  (self.world in WORLD_KINDS, f"--world {self.world!r}: one of "
                                              f"{', '.join(WORLD_KINDS)}"),
                  (64 <= self.camera_size <= 1080, f"--camera-size {self.camera_size}: "
                                                   "64 to 1080 px"),
                  (self.max_steps >= 1, f"--max-steps {self.max_steps}: must be >= 1"),
                  (self.model is None or self.model.is_file(),
                   f"--model {self.model}: no such file")]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)


def say(cfg: SoakConfig, text: str) -> None:
    if not cfg.quiet:
        print(f"{PROG}: {text}", file=sys.stderr, flush=True)


# --- the model ------------------------------------------------------------------------------------


def small_model(cfg: SoakConfig) -> Path:
    """A model for the SITL lens at cfg.camera_size, trained once into OUT/model/."""
    if cfg.model is not None:
        return cfg.model
    folder = cfg.out / "model"
    model = folder / "model.onnx"
    if model.exists():
        return model
    folder.mkdir(parents=True, exist_ok=True)
    say(cfg, f"training a small model ({folder})")
    steps = [("homing-sitl", ["learning-flight", "--world", cfg.world, "--seed", "1",
                              "--pattern", "grid", "--spacing", "1.5", "--grid-size", "6",
                              "--size", str(cfg.camera_size), "--out", folder / "flight",
                              "--quiet"]),
             ("homing-train", [folder / "flight", "--out", folder / "run", "--preset", "fast",
                               "--epochs", "1", "--force", "--quiet"]),
             ("homing-export", [folder / "run", "--out", model])]
    for name, args in steps:
        run_tool(name, args, folder / f"{name}.log", timeout_s=1800)
    return model


def soak_memory(cfg: SoakConfig) -> Path | None:
    """The small model's learning flight as a view memory (homing by view), or None with a
    given --model (no flight: the network alone)."""
    flight = cfg.out / "model" / "flight"
    if cfg.model is not None or not (flight / "poses.csv").exists():
        return None
    return build_memory(flight, cfg.out / "model" / "memory.npz")


# --- one mission ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class MissionPlan:
    index: int
    start_offset_en_m: tuple[float, float]   # (east, north) from the nest
    yaw_deg: float
    kill_recorder_after_s: float             # after homing starts


def plan(cfg: SoakConfig, index: int) -> MissionPlan:
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, index, 0x50AC]))
    r, phi = rng.uniform(1.5, 3.0), rng.uniform(-math.pi, math.pi)
    return MissionPlan(index, (round(r * math.sin(phi), 3), round(r * math.cos(phi), 3)),
                       round(float(rng.uniform(0, 360)), 1),
                       round(float(rng.uniform(2.0, cfg.window_s)), 2))


def recorder_loss(folder: Path) -> tuple[int, int, str | None]:
    """(frames written, frames lost, error) of a recording cut by SIGKILL: frame files that
    the reader does not return (it stops at the last complete record)."""
    written = len(list((folder / "frames").glob("*.png"))) if (folder / "frames").is_dir() else 0
    if not (folder / "poses.csv").exists():
        return written, written, None if written == 0 else "no poses.csv"
    try:
        records = len(read_flight(folder))
    except FlightError as e:
        return written, written, str(e)
    return written, max(0, written - records), None


def crashed_in(log_text: str) -> bool:
    return "Traceback (most recent call last)" in log_text


def run_mission(cfg: SoakConfig, model: Path, index: int) -> dict[str, Any]:
    p = plan(cfg, index)
    folder = cfg.out / "missions" / f"{index:03d}"
    folder.mkdir(parents=True, exist_ok=True)
    schedule = random_schedule(cfg.seed * 1000 + index, count=cfg.faults_per_mission,
                               window_s=cfg.window_s, link_endpoint=ONBOARD)
    schedule.write(folder / "faults.yaml")
    world = build_world(cfg.world, seed=1)
    nest = (float(world.nest_enu_m[0]), float(world.nest_enu_m[1]))
    start = (nest[0] + p.start_offset_en_m[0], nest[1] + p.start_offset_en_m[1])
    result: dict[str, Any] = {"index": index, "start_offset_en_m": p.start_offset_en_m,
                              "yaw_deg": p.yaw_deg, "faults": schedule.to_dict()["faults"],
                              "crashes": [], "home": False}
    crashes: list[str] = result["crashes"]
    fault_log, truth = folder / "faults.jsonl", folder / "truth.jsonl"
    sitl = SitlProcess("--faults", str(folder / "faults.yaml"), "--fault-log", str(fault_log),
                       world=cfg.world, seed=1, start=start, yaw_deg=p.yaw_deg, peers=3,
                       camera_size=cfg.camera_size, truth=True, calib=True)
    t0 = time.monotonic()
    try:
        with sitl:
            (folder / "calib.yaml").write_bytes(Path(sitl.calib_path).read_bytes())
            with GcsDriver.connect(sitl.peer_urls[GCS], timeout_s=30.0) as gcs:
                gcs.guided_takeoff(ALTITUDE_M)
            result.update(_homing(cfg, sitl, model, folder, p, crashes))
            (folder / "truth.jsonl").write_bytes(Path(sitl.truth_path).read_bytes())
            code = sitl.stop()
            (folder / "sitl.log").write_text(sitl.stderr, encoding="utf-8")
            if code != 0 or crashed_in(sitl.stderr):
                crashes.append(f"homing-sitl run exited with {code}")
    except (SitlError, GcsError, ToolError, OSError) as e:
        crashes.append(f"mission setup failed: {type(e).__name__}: {e}")
    result["time_s"] = round(time.monotonic() - t0, 1)
    faults = read_jsonl(fault_log, missing_ok=True)
    stats = next((r for r in reversed(faults) if r.get("event") == "stats"), None)
    if stats is None:
        crashes.append("the SITL wrote no stats line (it did not exit cleanly)")
        stats = {}
    result["faults_injected"] = stats.get("faults_injected", {})
    result["forbidden_setpoints"] = stats.get("forbidden_setpoints", 0)
    result["setpoints"] = stats.get("setpoints", 0)
    records = read_truth(truth, missing_ok=True)
    if "homing_t_s" in result and records:
        track = truth_track(records, result["homing_t_s"][0], result["homing_t_s"][1])
        if len(track):
            d = np.hypot(track[:, 1] - nest[0], track[:, 2] - nest[1])
            result["home"] = bool(d.min() <= SUCCESS_RADIUS_M)
            result["final_distance_m"] = round(float(d[-1]), 3)
            result["start_distance_m"] = round(float(d[0]), 3)
    write_json(folder / "mission.json", result)
    return result


def _homing(cfg: SoakConfig, sitl: SitlProcess, model: Path, folder: Path, p: MissionPlan,
            crashes: list[str]) -> dict[str, Any]:
    log = folder / "homing.jsonl"
    recording = folder / "recording"
    recorder = ToolProcess("homing-onboard", [
        "record", "--mavlink", sitl.peer_urls[RECORDER], "--camera", sitl.camera_url,
        "--calib", folder / "calib.yaml", "--out", recording], folder / "recorder.log")
    memory = soak_memory(cfg)
    onboard = ToolProcess("homing-onboard", [
        "--mavlink", sitl.peer_urls[ONBOARD], "--camera", sitl.camera_url, "--model", model,
        "--calib", folder / "calib.yaml", "--log", log, "--max-steps", str(cfg.max_steps),
        "--settle-timeout", "4", *method_args("view" if memory else "network", memory)],
        folder / "onboard.log")
    t_start = time.monotonic()
    budget_s = 60.0 + 12.0 * cfg.max_steps
    killed = False
    out: dict[str, Any] = {}
    try:
        while onboard.poll() is None:
            time.sleep(0.1)
            now = time.monotonic() - t_start
            if not killed and now >= p.kill_recorder_after_s:
                if recorder.poll() is not None:
                    crashes.append(f"homing-onboard record exited early ({recorder.poll()})")
                recorder.stop(signal.SIGKILL)
                killed = True
            if now > budget_s:
                crashes.append(f"homing-onboard hung: still running after {budget_s:.0f} s")
                break
    finally:
        onboard_code = onboard.stop()
        if not killed:
            if recorder.poll() is not None:
                crashes.append(f"homing-onboard record exited early ({recorder.poll()})")
            recorder.stop(signal.SIGKILL)
    out["homing_t_s"] = (t_start, time.monotonic())
    records = read_log(log, missing_ok=True)
    summary = next((r for r in reversed(records) if r.get("event") == "summary"), {})
    out["onboard"] = {"exit_code": onboard_code, "outcome": summary.get("outcome"),
                      "reason": summary.get("reason"), "steps": summary.get("steps"),
                      "refusals": sum(1 for r in records
                                      if r.get("event") == "step" and r.get("refusal"))}
    if onboard_code not in (0, 3) or any(r.get("event") == "error" for r in records):
        crashes.append(f"homing-onboard exited with {onboard_code} "
                       f"({summary.get('outcome')}: {summary.get('reason')})")
    for name in ("onboard.log", "recorder.log"):
        if crashed_in((folder / name).read_text(errors="replace")):
            crashes.append(f"a traceback in {name}")
    written, lost, error = recorder_loss(recording)
    out["recorder"] = {"frames_written": written, "frames_lost": lost, "error": error}
    if error:
        crashes.append(f"the recording is unreadable after SIGKILL: {error}")
    return out


# --- the soak -------------------------------------------------------------------------------------


def summarize(results: list[dict[str, Any]]) -> dict[str, Any]:
    injected: dict[str, int] = {k: 0 for k in KINDS}
    for r in results:
        for kind, n in r.get("faults_injected", {}).items():
            injected[kind] = injected.get(kind, 0) + n
    lost = [r.get("recorder", {}).get("frames_lost", 0) for r in results]
    return {
        "missions": len(results),
        "home": sum(1 for r in results if r.get("home")),
        "faults_injected": injected,
        "faults_injected_total": sum(injected.values()),
        "forbidden_setpoints": sum(r.get("forbidden_setpoints", 0) for r in results),
        "setpoints": sum(r.get("setpoints", 0) for r in results),
        "crashes": sum(len(r.get("crashes", [])) for r in results),
        "recorder_frames_lost": sum(lost),
        "recorder_frames_lost_max_per_mission": max(lost, default=0),
        "recorder_frames_written": sum(r.get("recorder", {}).get("frames_written", 0)
                                       for r in results),
    }


def table(summary: dict[str, Any]) -> str:
    rows = [("missions", summary["missions"]), ("missions home", summary["home"])]
    rows += [(f"faults injected: {k}", n) for k, n in summary["faults_injected"].items()]
    rows += [("faults injected: total", summary["faults_injected_total"]),
             ("setpoints received by the vehicle", summary["setpoints"]),
             ("setpoints sent while forbidden (must be 0)", summary["forbidden_setpoints"]),
             ("crashes (must be 0)", summary["crashes"]),
             ("recorder frames written", summary["recorder_frames_written"]),
             ("recorder frames lost (at most 1 per mission)",
              f"{summary['recorder_frames_lost']} (max "
              f"{summary['recorder_frames_lost_max_per_mission']} per mission)")]
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)


def run_soak(cfg: SoakConfig) -> dict[str, Any]:
    cfg.out.mkdir(parents=True, exist_ok=True)
    model = small_model(cfg)
    soak_memory(cfg)   # built once, before the first mission
    results = []
    for i in range(cfg.missions):
        r = run_mission(cfg, model, i)
        results.append(r)
        kinds = ", ".join(f["kind"] for f in r["faults"]) or "none"
        say(cfg, f"mission {i + 1}/{cfg.missions}: {'home' if r['home'] else 'not home'} "
                 f"({kinds}; forbidden {r['forbidden_setpoints']}, crashes "
                 f"{len(r['crashes'])}, {r['time_s']:.0f} s)")
        summary = {**summarize(results), "config": _config_doc(cfg), "model": str(model),
                   "runs": results}
        write_json(cfg.out / "summary.json", summary)
    return summary


def _config_doc(cfg: SoakConfig) -> dict[str, Any]:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in cfg.__dict__.items()}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--missions", type=int, default=6, help="homing missions (6)")
    p.add_argument("--seed", type=int, default=1, help="seed of the faults and starts (1)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--faults-per-mission", type=int, default=4, help="random faults each (4)")
    p.add_argument("--window", type=float, default=12.0, metavar="S",
                   help="faults start within S s of homing's first setpoint (12)")
    p.add_argument("--world", default="landmarks", help="SITL world (landmarks)")
    p.add_argument("--camera-size", type=int, default=240, metavar="PX", help="(240)")
    p.add_argument("--max-steps", type=int, default=40, help="homing step budget (40)")
    p.add_argument("--model", type=Path, default=None,
                   help="a model for the SITL lens at --camera-size (default: train one)")
    p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    try:
        cfg = SoakConfig(out=args.out, missions=args.missions, seed=args.seed,
                         faults_per_mission=args.faults_per_mission, window_s=args.window,
                         world=args.world, camera_size=args.camera_size,
                         max_steps=args.max_steps, model=args.model, quiet=args.quiet)
    except ValueError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return ExitCode.USAGE
    try:
        summary = run_soak(cfg)
    except ToolError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return ExitCode.ERROR
    print(table(summary))
    print(f"summary: {cfg.out / 'summary.json'}")
    clean = summary["forbidden_setpoints"] == 0 and summary["crashes"] == 0
    return ExitCode.OK if clean else ExitCode.ERROR


if __name__ == "__main__":
    sys.exit(run_module(PROG, sys.modules[__name__], sys.argv[1:], config=True))
