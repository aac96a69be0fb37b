"""The homing controller: its pure decisions, and its loop over a fake vehicle and camera."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
from onboard_fakes import FakeVehicle, Tel  # tests/onboard (conftest.py puts it on sys.path)

from homing.deploy.camera import Frame, StaleFrameError, frame_refusal
from homing.deploy.controller import ControllerConfig, HomingController
from homing.deploy.conventions import bearing_rad, relative_home_angle
from homing.deploy.decisions import (
    ArrivalTest,
    arrival,
    inbound_target,
    look_refusal,
    override_reason,
    plan_step,
    readiness,
    yaw_at,
)
from homing.deploy.formats.cli import ExitCode
from homing.deploy.formats.homing_log import HomingLog, read_log
from homing.deploy.home import exit_code
from homing.deploy.lens import LensModel
from homing.deploy.pipeline import Look, Pipeline, home_bearing_from_look
from homing.firmware_bridge import CommandResult, SafetyRefusal

EXIT_OK, EXIT_NOT_HOME = ExitCode.OK, ExitCode.NOT_HOME


def _look(relative: float, confidence: float = 0.9, yaw: float = 0.0, offset: float = 0.0
          ) -> Look:
    gaze, bearing = home_bearing_from_look(yaw, offset, relative)
    return Look(relative, confidence, (confidence * math.cos(relative),
                                       confidence * math.sin(relative)), yaw, gaze, bearing)


# --- pure decisions ---------------------------------------------------------------------------


def test_readiness_waits_for_the_pilots_guided_and_arming() -> None:
    assert readiness(Tel()) is None
    assert "LOITER" in readiness(Tel(mode="LOITER"))
    assert readiness(Tel(armed=False)) == "not armed"
    assert "position" in readiness(Tel(north_m=None))
    assert "old" in readiness(Tel(position_age_s=3.0))
    assert "yaw" in readiness(Tel(yaw_rad=None))
    assert "link" in readiness(Tel(link_ok=False))


def test_override_is_a_mode_change_or_the_bridges_flag() -> None:
    assert override_reason(Tel(), False) is None
    assert "LOITER" in override_reason(Tel(mode="LOITER"), False)
    assert override_reason(Tel(), True) == "pilot override"


def test_confidence_gating() -> None:
    assert look_refusal(_look(0.3, 0.9), 0.3) is None
    assert "low confidence 0.20" in look_refusal(_look(0.3, 0.2), 0.3)
    assert "non-finite" in look_refusal(_look(float("nan"), 0.9), 0.3)


def test_stale_frame_refusal() -> None:
    settled = 100.0
    assert frame_refusal(100.05, 100.1, 0.5, settled) is None
    assert "before it may be" in frame_refusal(99.9, 100.1, 0.5, settled)   # pre-settle view
    assert "old" in frame_refusal(100.05, 101.0, 0.5, settled)
    assert frame_refusal(None, 100.0, 0.5, None) == "no frame yet"


def test_plan_step_uses_the_gaze_with_the_mounting_offset() -> None:
    # Body faces north, camera mounted 90 deg to the right (gaze east); home 90 deg right of
    # the gaze = south: yaw to south and step 0.25 m south.
    look = _look(math.pi / 2, yaw=0.0, offset=math.pi / 2)
    plan = plan_step(10.0, 5.0, look, 0.25)
    assert plan.yaw_rad == pytest.approx(math.pi)
    assert (plan.north_m, plan.east_m) == pytest.approx((9.75, 5.0))


def test_arrival_needs_a_tight_cluster_and_a_vanishing_home_vector() -> None:
    test = ArrivalTest(window=6, radius_m=0.5, max_mean_vector=0.3)
    conf = [0.9] * 14
    # straight approach: the vectors agree
    line = [(0.25 * i, 0.0) for i in range(8)]
    assert arrival(line, [0.0] * 8, conf, test) is None
    # oscillating about the nest: back and forth, confidently
    osc = [(0.125 * (-1) ** i, 0.0) for i in range(8)]
    bearings = [math.pi if i % 2 == 0 else 0.0 for i in range(8)]
    assert "cancel" in arrival(osc, bearings, conf, test)
    # same reversals, but wandering over 3 m: not home
    wide = [(1.5 * (-1) ** i, 0.0) for i in range(8)]
    assert arrival(wide, bearings, conf, test) is None
    # too few looks
    assert arrival(osc[:5], bearings[:5], conf, test) is None
    # only the last window counts: a long approach followed by oscillation
    assert arrival(line + osc, [0.0] * 8 + bearings, conf + conf, test) is not None
    # held in place, the confidence collapsed (what a model does at the nest)
    held = [(0.0, 0.01 * i) for i in range(6)]
    scattered = [0.7, 1.2, 1.8, 1.8, 0.9, 1.0]
    assert arrival(held, scattered, [0.1] * 6, test) is not None
    # held in place but pointing one way confidently (e.g. a step refused): not home
    assert arrival(held, [0.5] * 6, [0.6] * 6, test) is None


def test_inbound_setpoint_moves_at_the_speed_and_never_leads_too_far() -> None:
    start, goal = (0.0, 0.0), (10.0, 0.0)
    assert inbound_target(start, goal, 1.0, 2.0, (2.0, 0.0), 0.8) == pytest.approx((2.0, 0.0))
    # the vehicle lags: the carrot stays within 0.8 m of it
    assert inbound_target(start, goal, 1.0, 5.0, (1.0, 0.0), 0.8) == pytest.approx((1.8, 0.0))
    assert inbound_target(start, goal, 1.0, 99.0, (9.9, 0.0), 0.8) == pytest.approx((10.0, 0.0))


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="on_arrival"):
        ControllerConfig(on_arrival="crash")
    with pytest.raises(ValueError, match="step_m"):
        ControllerConfig(step_m=0)
    with pytest.raises(ValueError, match="window"):
        ArrivalTest(window=1)


# --- the loop over fakes ----------------------------------------------------------------------


class FakeCamera:
    def __init__(self) -> None:
        self.fail = False
        self.seq = 0

    def read_latest(self, max_age_s, *, newer_than_s=None, timeout_s=0.0) -> Frame:
        if self.fail:
            raise StaleFrameError("camera fake: no frame yet")
        self.seq += 1  # a live sensor's noise: no two frames are the same (frozen = same)
        noise = np.random.default_rng(self.seq).integers(0, 4, (64, 64), dtype=np.uint8)
        return Frame(noise, time.monotonic(), self.seq)


@dataclass(frozen=True)
class Inf:
    angle_rad: float
    confidence: float
    output_xy: tuple[float, float]


class TrueEngine:
    """Answers with the true relative home direction (a perfect model), or low confidence."""

    def __init__(self, vehicle: FakeVehicle, nest_ne: tuple[float, float], lens: LensModel,
                 noise_rad: float = 0.0) -> None:
        self.vehicle, self.nest, self.lens = vehicle, nest_ne, lens
        self.confidence = 0.95
        self.rng = np.random.default_rng(0)
        self.noise_rad = noise_rad

    def infer(self, pano) -> Inf:
        t = self.vehicle.tel
        gaze = t.yaw_rad + math.radians(self.lens.yaw_offset_deg)
        bearing = bearing_rad((t.north_m, t.east_m), self.nest)
        a = float(relative_home_angle(bearing, gaze)) + self.rng.normal(0, self.noise_rad)
        c = self.confidence
        return Inf(a, c, (c * math.cos(a), c * math.sin(a)))


LENS = LensModel(64, 64, 31.5, 31.5, 10.0, 30.0, yaw_offset_deg=30.0)


class VirtualTime(threading.Event):
    """The controller's stop event and clock in one: its waits (`stop.wait(s)`) move the clock
    on by s at once and run what is scheduled by then, so that a test of timing sleeps never
    and sees the same interleaving on a loaded machine as on an idle one."""

    def __init__(self) -> None:
        super().__init__()
        self.now_s = 0.0
        self._due: list[tuple[float, Callable[[], None]]] = []

    def clock(self) -> float:
        return self.now_s

    def at(self, t_s: float, action: Callable[[], None]) -> None:
        self._due = sorted([*self._due, (t_s, action)], key=lambda d: d[0])

    def wait(self, timeout: float | None = None) -> bool:
        if not self.is_set():
            self.now_s += timeout or 0.0
            while self._due and self._due[0][0] <= self.now_s + 1e-9:
                self._due.pop(0)[1]()
        return self.is_set()


def _run(tmp_path: Path, vehicle: FakeVehicle, engine=None, camera=None,
         stop: threading.Event | None = None, clock: Callable[[], float] = time.monotonic,
         **cfg):
    engine = engine or TrueEngine(vehicle, (0.0, 0.0), LENS, noise_rad=0.05)
    config = ControllerConfig(**{"camera_lost_s": 0.3, **cfg})
    with HomingLog(tmp_path / "homing.jsonl") as log:
        ctl = HomingController(vehicle, camera or FakeCamera(), Pipeline(LENS, engine), log,
                               config, stop, clock)
        outcome = ctl.run()
    return outcome, read_log(tmp_path / "homing.jsonl")


def test_brings_a_perfectly_guided_vehicle_home(tmp_path: Path) -> None:
    vehicle = FakeVehicle(2.0, -1.5, yaw_rad=1.0)
    outcome, records = _run(tmp_path, vehicle)
    assert outcome.outcome == "arrived" and exit_code(outcome.outcome) == EXIT_OK
    t = vehicle.tel
    assert math.hypot(t.north_m, t.east_m) < 0.4
    assert outcome.steps <= 2.5 / 0.25 + 8          # straight in, then a few oscillations
    assert vehicle.commands[-1] == ("mode", "LOITER")
    steps = [r for r in records if r["event"] == "step" and r["command"]]
    assert len(steps) == outcome.steps
    first = steps[0]
    # the first step heads for the nest from (2, -1.5): bearing atan2(1.5, -2)
    assert first["command"]["yaw_rad"] == pytest.approx(math.atan2(1.5, -2.0), abs=0.2)
    assert records[-1]["event"] == "phase" and records[-1]["phase"] == "arrived"
    assert any("arrived" in text for text in vehicle.texts)


def test_lands_on_arrival_when_asked(tmp_path: Path) -> None:
    vehicle = FakeVehicle(1.0, 0.0)
    outcome, _ = _run(tmp_path, vehicle, on_arrival="land")
    assert outcome.outcome == "arrived" and vehicle.commands[-1] == ("mode", "LAND")


def test_low_confidence_holds_and_never_steps(tmp_path: Path) -> None:
    vehicle = FakeVehicle(2.0, 0.0)
    engine = TrueEngine(vehicle, (0.0, 0.0), LENS)
    engine.confidence = 0.35   # below the gate, but a consistent direction: not home
    outcome, records = _run(tmp_path, vehicle, engine=engine, max_refusals=4,
                            min_confidence=0.5)
    assert outcome.outcome == "refused" and exit_code(outcome.outcome) == EXIT_NOT_HOME
    assert not [c for c in vehicle.commands if c[0] == "goto"]
    assert [c for c in vehicle.commands if c[0] == "hold"]
    refusals = [r["refusal"] for r in records if r["event"] == "step"]
    assert len(refusals) == 4 and all("low confidence" in r for r in refusals)


def test_pilot_override_stops_at_once_without_commands(tmp_path: Path) -> None:
    vehicle = FakeVehicle(3.0, 0.0)

    def pilot(v: FakeVehicle) -> None:
        if len(v.commands) == 3:
            v.tel = replace(v.tel, mode="LOITER")   # the pilot flips the switch

    vehicle.on_goto = pilot
    outcome, _ = _run(tmp_path, vehicle)
    assert outcome.outcome == "pilot_override" and exit_code(outcome.outcome) == EXIT_OK
    assert len(vehicle.commands) == 3 and all(c[0] == "goto" for c in vehicle.commands)


def test_camera_loss_holds_then_stops(tmp_path: Path) -> None:
    vehicle = FakeVehicle(2.0, 0.0)
    camera = FakeCamera()
    camera.fail = True
    outcome, records = _run(tmp_path, vehicle, camera=camera)
    assert outcome.outcome == "camera_lost" and exit_code(outcome.outcome) == EXIT_NOT_HOME
    assert vehicle.commands and all(c[0] == "hold" for c in vehicle.commands)
    assert all("camera" in r["refusal"] for r in records if r["event"] == "step")


def test_dry_run_sends_nothing(tmp_path: Path) -> None:
    vehicle = FakeVehicle(2.0, 0.0, yaw_rad=0.5)
    vehicle.tel = replace(vehicle.tel, mode="STABILIZE", armed=False)
    outcome, records = _run(tmp_path, vehicle, dry_run=True, max_steps=5)
    assert outcome.outcome == "max_steps" and vehicle.commands == []
    steps = [r for r in records if r["event"] == "step"]
    assert len(steps) == 5 and all(r["command"] is None for r in steps)
    assert all(r["would_send"]["north_m"] < 2.0 for r in steps)   # it would head home


def test_stop_signal_holds_and_exits_zero(tmp_path: Path) -> None:
    vehicle = FakeVehicle(3.0, 0.0)
    stop = threading.Event()
    vehicle.on_goto = lambda v: stop.set() if len(v.commands) == 2 else None
    outcome, records = _run(tmp_path, vehicle, stop=stop)
    assert outcome.outcome == "interrupted" and exit_code(outcome.outcome) == EXIT_OK
    assert vehicle.commands[-1] == ("hold",)
    assert records[-1]["phase"] == "stopped"


def test_max_steps_stops_and_holds(tmp_path: Path) -> None:
    vehicle = FakeVehicle(5.0, 0.0)
    outcome, _ = _run(tmp_path, vehicle, max_steps=3)
    assert outcome.outcome == "max_steps" and outcome.steps == 3
    assert vehicle.commands[-1] == ("hold",)


def test_waits_for_guided_and_armed(tmp_path: Path) -> None:
    vehicle = FakeVehicle(1.0, 0.0)
    vehicle.tel = replace(vehicle.tel, mode="LOITER", armed=False)
    virtual = VirtualTime()    # the pilot: GUIDED after 0.3 s, armed 0.3 s later
    virtual.at(0.3, lambda: setattr(vehicle, "tel", replace(vehicle.tel, mode="GUIDED")))
    virtual.at(0.6, lambda: setattr(vehicle, "tel", replace(vehicle.tel, armed=True)))
    virtual.at(60.0, virtual.set)    # a controller that never moves on is stopped, not hung
    first_goto_s: list[float] = []
    vehicle.on_goto = lambda v: first_goto_s.append(virtual.clock()) if not first_goto_s else None
    outcome, records = _run(tmp_path, vehicle, stop=virtual, clock=virtual.clock)
    assert first_goto_s and first_goto_s[0] >= 0.55    # it waited until the pilot had armed
    assert outcome.outcome == "arrived"
    waits = [r["reason"] for r in records if r["event"] == "waiting"]
    assert waits[0].startswith("mode is LOITER") and waits[-1] == "not armed"
    assert ("mode", "GUIDED") not in vehicle.commands    # never switches or arms by itself
    assert vehicle.stood_by == 1          # it stood by once for the pilot's hand-over (PX4)


def test_takeoff_waits_for_a_position_before_the_first_command(tmp_path: Path) -> None:
    """--takeoff on an autopilot that has just booted: no EKF origin yet (PX4 refuses OFFBOARD
    without a position, and the bridge primes PX4's stream from it)."""
    vehicle = FakeVehicle(1.0, 0.0)
    vehicle.tel = replace(vehicle.tel, mode="LOITER", armed=False, down_m=None, north_m=None,
                          east_m=None, origin_known=False)
    virtual = VirtualTime()    # the origin and the first position after 2 s
    virtual.at(2.0, lambda: setattr(vehicle, "tel", replace(
        vehicle.tel, north_m=1.0, east_m=0.0, down_m=0.0, origin_known=True)))
    virtual.at(60.0, virtual.set)
    first_command_s: list[float] = []
    mode = vehicle.set_mode
    vehicle.set_mode = lambda m: (first_command_s.append(virtual.clock()), mode(m))[1]
    outcome, records = _run(tmp_path, vehicle, stop=virtual, clock=virtual.clock,
                            takeoff_alt_m=2.0)
    assert first_command_s[0] >= 1.99 and vehicle.commands[:3] == [
        ("mode", "GUIDED"), ("arm",), ("takeoff", 2.0)]
    assert [r["reason"] for r in records if r["event"] == "waiting"] == [
        "no local position estimate yet"]
    assert outcome.outcome == "arrived"


def test_takeoff_refused_by_the_bridge_stops_without_an_error(tmp_path: Path) -> None:
    vehicle = FakeVehicle(1.0, 0.0)
    vehicle.tel = replace(vehicle.tel, mode="LOITER", armed=False)

    def refuse(mode: str) -> CommandResult:
        raise SafetyRefusal("local position is 2.00 s old (limit 1.50 s)", "stale_position")

    vehicle.set_mode = refuse
    outcome, _ = _run(tmp_path, vehicle, takeoff_alt_m=2.0)
    assert outcome.outcome == "refused" and exit_code(outcome.outcome) == EXIT_NOT_HOME
    assert outcome.reason.startswith("set_mode GUIDED refused: local position is 2.00 s old")
    assert vehicle.commands == []


def test_every_outcome_the_controller_returns_has_an_exit_code() -> None:
    import ast
    import inspect

    import homing.deploy.controller as controller

    names = set()
    for node in ast.walk(ast.parse(inspect.getsource(controller))):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                and node.func.id in ("_Stop", "Outcome") and node.args
                and isinstance(node.args[0], ast.Constant)):
            names.add(node.args[0].value)
    assert names == {"arrived", "interrupted", "pilot_override", "safety", "refused",
                     "max_steps", "camera_lost"}
    assert {name: exit_code(name) for name in names | {"error", "no_link"}} == {
        "arrived": 0, "interrupted": 0, "pilot_override": 0, "error": 1, "no_link": 1,
        "safety": 3, "refused": 3, "max_steps": 3, "camera_lost": 3}
    with pytest.raises(ValueError, match="'landed'"):
        exit_code("landed")


def test_the_gaze_is_the_yaw_at_the_frames_capture_time() -> None:
    """A look while the vehicle turns: the yaw the frame was captured at, carried back from
    the last ATTITUDE at its yaw rate (the snapshot is later than the frame by the look's
    latency, N times longer in simulated seconds at --speedup N)."""
    from dataclasses import replace

    tel = replace(Tel(north_m=0.0, east_m=0.0), yaw_rad=3.1, yaw_rate_rad_s=1.0,
                  attitude_t_s=100.0)
    assert yaw_at(tel, 99.9) == pytest.approx(3.0)
    assert yaw_at(tel, 100.2) == pytest.approx(3.3 - 2 * math.pi)      # wrapped
    assert yaw_at(tel, 90.0) == 3.1                # too far from the ATTITUDE: as it is
    assert yaw_at(replace(tel, yaw_rate_rad_s=None), 99.9) == 3.1
    assert yaw_at(replace(tel, yaw_rad=None), 99.9) is None
