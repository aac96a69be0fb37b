"""Steps that have their length in the end (issue 18): where a step starts
(`decisions.step_origin`), the settle test the controller asks of the link, and the achieved
step lengths in the flight log, over a fake vehicle that stops short of each target as a real
position controller does."""

from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from onboard_fakes import FakeVehicle  # tests/onboard (conftest.py puts it on sys.path)

from homing.deploy.camera import Frame
from homing.deploy.controller import ControllerConfig, HomingController
from homing.deploy.conventions import bearing_rad, relative_home_angle
from homing.deploy.decisions import ESTIMATE, TARGET, step_origin
from homing.deploy.formats.homing_log import HomingLog, read_log
from homing.deploy.lens import LensModel
from homing.deploy.pipeline import Pipeline

LENS = LensModel(64, 64, 31.5, 31.5, 10.0, 30.0)
NEST_NE = (0.0, 0.0)


# --- the pure rule ---------------------------------------------------------------------------


def test_step_origin_is_the_target_when_the_vehicle_stopped_short() -> None:
    assert step_origin((1.96, 0.0), (2.0, 0.0), 0.1) == ((2.0, 0.0), TARGET)
    assert step_origin((2.0, 0.1), (2.0, 0.0), 0.1) == ((2.0, 0.0), TARGET)   # on the bound


def test_step_origin_is_the_estimate_when_far_off_or_without_a_target() -> None:
    assert step_origin((2.0, 0.3), (2.0, 0.0), 0.1) == ((2.0, 0.3), ESTIMATE)   # pushed
    assert step_origin((1.5, -0.5), None, 0.1) == ((1.5, -0.5), ESTIMATE)      # first look
    assert step_origin((1.96, 0.0), (2.0, 0.0), 0.0) == ((1.96, 0.0), ESTIMATE)  # rule off


def test_config_checks_the_settle_and_origin_values() -> None:
    with pytest.raises(ValueError, match="settle"):
        ControllerConfig(settle_speed_m_s=0)
    with pytest.raises(ValueError, match="step origin"):
        ControllerConfig(step_origin_tol_m=0.3)       # more than a step: always the target
    cfg = ControllerConfig()
    assert (cfg.settle_tol_m, cfg.settle_speed_m_s, cfg.step_origin_tol_m) == (0.05, 0.05, 0.1)


# --- the loop over a vehicle that stops short -------------------------------------------------


class ShortVehicle(FakeVehicle):
    """Rests `short_m` before each target along the step (a position controller's resting
    error), then is moved by `push_ne` once after the step numbered `push_at` (wind)."""

    def __init__(self, north_m: float, east_m: float, short_m: float,
                 push_at: int | None = None, push_ne: tuple[float, float] = (0.0, 0.0)) -> None:
        super().__init__(north_m, east_m)
        self.short_m, self.push_at, self.push_ne = short_m, push_at, push_ne
        self.settle_asks: list[tuple[float, float]] = []

    def goto(self, target) -> None:
        n0, e0 = self.tel.north_m, self.tel.east_m
        super().goto(target)
        d = math.hypot(target.north_m - n0, target.east_m - e0)
        k = max(0.0, d - self.short_m) / d if d > 0 else 1.0
        n, e = n0 + (target.north_m - n0) * k, e0 + (target.east_m - e0) * k
        if len([c for c in self.commands if c[0] == "goto"]) == self.push_at:
            n, e = n + self.push_ne[0], e + self.push_ne[1]
        self.tel = replace(self.tel, north_m=n, east_m=e)

    def wait_settled(self, target, tol_m, timeout_s, *, max_speed_m_s: float = 0.2,
                     yaw_tol_rad: float | None = None) -> bool:
        self.settle_asks.append((tol_m, max_speed_m_s))
        return True


class Camera:
    def __init__(self) -> None:
        self.seq = 0

    def read_latest(self, max_age_s, *, newer_than_s=None, timeout_s=0.0) -> Frame:
        self.seq += 1
        noise = np.random.default_rng(self.seq).integers(0, 4, (64, 64), dtype=np.uint8)
        return Frame(noise, time.monotonic(), self.seq)


class HomeEngine:
    """The true relative home direction, full confidence (a perfect model)."""

    def __init__(self, vehicle: FakeVehicle) -> None:
        self.vehicle = vehicle

    def infer(self, pano):
        from types import SimpleNamespace

        t = self.vehicle.tel
        a = float(relative_home_angle(bearing_rad((t.north_m, t.east_m), NEST_NE), t.yaw_rad))
        return SimpleNamespace(angle_rad=a, confidence=0.95,
                               output_xy=(0.95 * math.cos(a), 0.95 * math.sin(a)))


def _fly(tmp_path: Path, vehicle: FakeVehicle, **cfg) -> list[dict]:
    config = ControllerConfig(**{"max_steps": 6, "camera_lost_s": 0.3, **cfg})
    with HomingLog(tmp_path / "homing.jsonl") as log:
        HomingController(vehicle, Camera(), Pipeline(LENS, HomeEngine(vehicle)), log,
                         config).run()
    return [r for r in read_log(tmp_path / "homing.jsonl") if r["event"] == "step"]


def _targets(vehicle: FakeVehicle) -> list[tuple[float, float]]:
    return [(c[1], c[2]) for c in vehicle.commands if c[0] == "goto"]


def test_steps_start_at_the_last_target_and_keep_their_length(tmp_path: Path) -> None:
    vehicle = ShortVehicle(3.0, 0.0, short_m=0.04)       # straight south, 4 cm short each time
    steps = _fly(tmp_path, vehicle)
    targets = _targets(vehicle)
    assert len(targets) == 6
    assert targets[0] == pytest.approx((2.75, 0.0), abs=1e-9)   # the first: from the estimate
    gaps = [math.dist(a, b) for a, b in zip(targets, targets[1:], strict=False)]
    assert gaps == pytest.approx([0.25] * 5, abs=1e-9)         # then each from the last target
    assert [s["step_from"] for s in steps] == [ESTIMATE] + [TARGET] * 5
    achieved = [s["achieved_step_m"] for s in steps if "achieved_step_m" in s]
    # consecutive settled positions: 0.25 - 0.04 for the first, then the full 0.25
    assert achieved == pytest.approx([0.21, 0.25, 0.25, 0.25, 0.25], abs=1e-9)
    assert "achieved_step_m" not in steps[0]
    assert vehicle.settle_asks and set(vehicle.settle_asks) == {(0.05, 0.05)}


def test_without_the_rule_every_step_inherits_the_shortfall(tmp_path: Path) -> None:
    vehicle = ShortVehicle(3.0, 0.0, short_m=0.04)
    steps = _fly(tmp_path, vehicle, step_origin_tol_m=0.0, settle_tol_m=0.1,
                 settle_speed_m_s=0.2)
    achieved = [s["achieved_step_m"] for s in steps if "achieved_step_m" in s]
    assert achieved == pytest.approx([0.21] * 5, abs=1e-9)     # the old behaviour: 16 % short
    assert {s["step_from"] for s in steps} == {ESTIMATE}
    assert set(vehicle.settle_asks) == {(0.1, 0.2)}


def test_a_vehicle_pushed_off_plans_from_where_it_is(tmp_path: Path) -> None:
    vehicle = ShortVehicle(3.0, 0.0, short_m=0.0, push_at=2, push_ne=(0.0, 0.3))
    steps = _fly(tmp_path, vehicle)
    looks = [s for s in steps if s["decision"] == "step"]
    assert [s["step_from"] for s in looks[:4]] == [ESTIMATE, TARGET, ESTIMATE, TARGET]
    pushed = looks[2]
    assert pushed["step_from_ne"] == pytest.approx([pushed["north_m"], pushed["east_m"]])
    assert pushed["achieved_step_m"] == pytest.approx(math.hypot(0.25, 0.3), abs=1e-9)
    third = _targets(vehicle)[2]
    assert math.dist(third, (pushed["north_m"], pushed["east_m"])) == pytest.approx(0.25)


def test_a_dry_run_reports_no_achieved_steps(tmp_path: Path) -> None:
    vehicle = ShortVehicle(3.0, 0.0, short_m=0.04)
    steps = _fly(tmp_path, vehicle, dry_run=True)
    assert steps and not any("achieved_step_m" in s for s in steps)
    assert {s["step_from"] for s in steps} == {ESTIMATE}
