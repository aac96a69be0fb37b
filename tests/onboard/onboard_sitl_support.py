"""What the onboard SITL tests share: a seeded untrained model with the SITL calibration (the
tests need steps in reproducible directions, not a good model), waiting for a homing-onboard
process, and reading the truth file and the flight log back."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from homing.deploy.formats.calib import load_calibration
from homing.deploy.formats.homing_log import read_log
from homing.firmware_bridge import LinkConfig, MavlinkLink
from homing.sitl.process import SitlProcess

SITL_WORLD, SITL_SEED, SITL_SIZE = "landmarks", 1, 240   # the onboard SITL tests' vehicle


def console(module: str, func: str, argv: list[str], cwd: Path, timeout_s: float
            ) -> subprocess.CompletedProcess:
    """Run a console script's entry point in a fresh interpreter (as the installed script)."""
    code = f"import sys; from {module} import {func}; sys.exit({func}({argv!r}))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=timeout_s, cwd=cwd)


def train_small_model(tmp: Path) -> Path:
    """A model trained on a small rendered learning flight (4 x 4 locations 1.5 m apart around
    the nest, SITL_SIZE px frames: the SITL camera's calibration), one epoch of the fast preset
    (5,400 samples: the test budget); the flight stays in tmp/flight."""
    steps = [
        ("homing.sitl.cli", "main", ["learning-flight", "--world", SITL_WORLD, "--seed",
                                     str(SITL_SEED), "--pattern", "grid", "--spacing", "1.5",
                                     "--grid-size", "6", "--size", str(SITL_SIZE),
                                     "--out", "flight"]),
        ("homing.train.cli", "train_main", ["flight", "--out", "run", "--preset", "fast",
                                            "--epochs", "1", "--quiet"]),
        ("homing.train.export_cli", "main", ["run", "--out", "model.onnx"]),
    ]
    for module, func, argv in steps:
        result = console(module, func, argv, tmp, 150)
        assert result.returncode == 0, f"{module} {argv}: {result.stderr[-2000:]}"
    return tmp / "model.onnx"


def airborne(url: str, alt_m: float) -> MavlinkLink:
    """A test pilot's link: GUIDED, armed and at `alt_m` (generous wall-clock deadlines)."""
    v = MavlinkLink.connect(LinkConfig(url=url))
    deadline = time.monotonic() + 30
    while v.telemetry().north_m is None:
        assert time.monotonic() < deadline, "no position from the SITL"
        time.sleep(0.1)
    assert v.set_mode("GUIDED").accepted and v.arm().accepted and v.takeoff(alt_m).accepted
    while -(v.telemetry().down_m or 0.0) < alt_m - 0.1:
        assert time.monotonic() < deadline, "takeoff did not complete"
        time.sleep(0.05)
    return v


def finish(proc: subprocess.Popen, timeout_s: float) -> tuple[int, str]:
    """Wait for a homing-onboard process: (exit code, stderr); a test failure on timeout."""
    try:
        _, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"homing-onboard did not finish in {timeout_s} s: {err[-2000:]}")
    return proc.returncode, err


def truth(sitl: SitlProcess) -> list[dict]:
    return [json.loads(line) for line in sitl.truth_path.read_text().splitlines() if line]


def steps_sent(log: Path) -> list[dict]:
    """The flight log's steps that sent a command."""
    if not log.exists():
        return []
    return [r for r in read_log(log) if r["event"] == "step" and r.get("command")]


def untrained_model(calib: Path, out: Path, seed: int = 0) -> Path:
    """A seeded untrained BearingNet exported with `calib`, its last layer scaled up so that
    its outputs are confident."""
    import torch

    from homing.train.export import export_onnx
    from homing.train.model import BearingNet

    torch.manual_seed(seed)
    state = {k: v.detach().numpy().astype(np.float32) for k, v in BearingNet().state_dict().items()}
    state["fc1.weight"] = state["fc1.weight"] * np.float32(40.0)   # confident outputs
    export_onnx(state, load_calibration(calib), out, dataset=None,
                training={"note": "untrained test model", "seed": seed})
    return out


def full_steps_flight(sitl: SitlProcess, model: Path, calib: Path, log: Path, *, alt_m: float,
                      step_m: float, steps: int, extra: tuple[str, ...] = (),
                      timeout_s: float = 300.0) -> subprocess.CompletedProcess:
    """A test pilot takes off, then `homing-onboard` flies exactly `steps` steps (no
    confidence floor, the arrival test off: a window longer than the flight); the pilot takes
    the vehicle back (LOITER) once it exits."""
    pilot = airborne(sitl.peer_urls[1], alt_m)
    pilot.end_homing()
    argv = [sys.executable, "-m", "homing.deploy.onboard", "--mavlink", sitl.peer_urls[0],
            "--camera", sitl.camera_url, "--model", str(model), "--calib", str(calib),
            "--log", str(log), "--step-m", str(step_m), "--max-steps", str(steps),
            "--min-confidence", "0", "--arrival-window", str(steps + 5),
            # the first frames of a fresh SITL camera can take seconds on a loaded machine
            "--camera-lost", "60", *extra]
    try:
        return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s)
    finally:
        pilot.set_mode("LOITER")
        pilot.close()
