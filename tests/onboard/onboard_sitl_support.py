"""What the onboard SITL tests share: a seeded untrained model with the SITL calibration (the
tests need steps in reproducible directions, not a good model), waiting for a homing-onboard
process, and reading the truth file and the flight log back."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from homing.deploy.formats.calib import load_calibration
from homing.deploy.formats.homing_log import read_log
from homing.sitl.process import SitlProcess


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
