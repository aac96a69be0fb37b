"""Acceptance (issue 18): `homing-onboard` flies 0.25 m steps that are 0.25 m long in the end,
on the SITL vehicle's default model and on its slow one (`--vehicle-model slow`: the measured
ArduCopter 4.8-dev GUIDED step, which creeps into its target), and the flight log says so
(`achieved_step_m`, the distance between consecutive settled positions).

The model is a seeded untrained BearingNet with the SITL calibration (the test needs steps in
reproducible directions, not a good model); the arrival test is switched off (a window longer
than the flight), so that every flight is its full number of steps. Nothing is asserted on
wall-clock time: the flights are bounded by their step count and a generous timeout.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from onboard_sitl_support import full_steps_flight, untrained_model

from homing.deploy.formats.homing_log import read_log
from homing.sitl.process import SitlProcess
from homing.sitl.world import build_world

pytestmark = pytest.mark.slow

WORLD, SEED, SIZE, ALT_M, STEP_M, STEPS = "landmarks", 1, 240, 1.89, 0.25, 10
NEST_ENU = tuple(build_world(WORLD, seed=SEED).nest_enu_m)


def fly(vehicle_model: str, tmp: Path, *onboard_args: str) -> list[dict]:
    """One homing flight of STEPS steps on a fresh SITL vehicle; the log's step lines."""
    start = (NEST_ENU[0] - 2.0, NEST_ENU[1] - 1.5)
    with SitlProcess("--vehicle-model", vehicle_model, world=WORLD, seed=SEED, start=start,
                     camera_size=SIZE, peers=2) as sitl:
        calib = tmp / "calib.yaml"
        calib.write_bytes(sitl.calib_path.read_bytes())
        model = tmp / "model.onnx"
        if not model.exists():
            untrained_model(calib, model)
        log = tmp / f"homing-{vehicle_model}-{len(onboard_args)}.jsonl"
        result = full_steps_flight(sitl, model, calib, log, alt_m=ALT_M, step_m=STEP_M,
                                   steps=STEPS, extra=onboard_args, timeout_s=240)
    assert result.returncode == 3, result.stderr[-2000:]      # max_steps: all steps flown
    return [r for r in read_log(log) if r["event"] == "step"]


def achieved(steps: list[dict]) -> np.ndarray:
    return np.array([s["achieved_step_m"] for s in steps if s.get("achieved_step_m")])


@pytest.fixture(scope="module")
def tmp(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("steps")


@pytest.fixture(scope="module")
def flights(tmp: Path) -> Iterator[dict[str, list[dict]]]:
    yield {model: fly(model, tmp) for model in ("default", "slow")}


@pytest.mark.parametrize("vehicle_model", ["default", "slow"])
def test_mean_achieved_step_is_the_commanded_step(flights, vehicle_model: str) -> None:
    steps = flights[vehicle_model]
    lengths = achieved(steps)
    assert len(lengths) == STEPS - 1          # each look after a flown step measures it
    print(f"{vehicle_model}: achieved steps mean {lengths.mean():.3f} min {lengths.min():.3f} "
          f"max {lengths.max():.3f} m (n = {len(lengths)})")
    assert abs(lengths.mean() - STEP_M) <= 0.03
    assert all(s["settled"] for s in steps)   # every look waited for the vehicle to settle
    assert {s["step_from"] for s in steps[1:] if s["decision"] == "step"} == {"target"}


def test_the_old_settle_rule_flies_short_steps_on_the_slow_model(tmp: Path) -> None:
    """Issue 18's ArduCopter measurement, reproduced: 0.1 m / 0.2 m/s and every step from the
    estimate (the rule off) stop each step short (0.19 m on ArduCopter)."""
    lengths = achieved(fly("slow", tmp, "--settle-tol", "0.1", "--settle-speed", "0.2",
                           "--step-origin-tol", "0"))
    print(f"slow, old rule: achieved steps mean {lengths.mean():.3f} m (n = {len(lengths)})")
    assert lengths.mean() < STEP_M - 0.03
