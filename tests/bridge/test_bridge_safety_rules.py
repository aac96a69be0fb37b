"""The setpoint rules as pure functions of a telemetry snapshot."""

from __future__ import annotations

import dataclasses
import math

import pytest

from homing.firmware_bridge import (
    FenceCentre,
    PositionStep,
    PositionTarget,
    SafetyLimits,
    SafetyRefusal,
    Telemetry,
    target_from_step,
)
from homing.firmware_bridge.safety import (
    hold_target,
    link_refusal,
    setpoint_refusal,
    stream_setpoint,
)

LIMITS = SafetyLimits(max_distance_m=10.0, max_altitude_change_m=2.0, max_step_m=1.0,
                      link_timeout_s=1.5)
FENCE = FenceCentre(0.0, 0.0, -2.0)


def telemetry(**changes) -> Telemetry:
    base = Telemetry(
        t_s=100.0, autopilot="ardupilot", system_id=1, component_id=1, mode="GUIDED",
        custom_mode=4, base_mode=129, system_status=4, armed=True, north_m=1.0, east_m=2.0,
        down_m=-2.0, north_m_s=0.0, east_m_s=0.0, down_m_s=0.0, yaw_rad=0.3,
        origin_known=True, heartbeat_t_s=99.5, position_t_s=99.95, attitude_t_s=99.95,
        heard_t_s=99.95, heartbeat_age_s=0.5, position_age_s=0.05, attitude_age_s=0.05,
        heard_age_s=0.05, link_ok=True, link_losses=0, pilot_override=False,
        homing_active=True)
    return dataclasses.replace(base, **changes)


def code(t: Telemetry, target: PositionTarget) -> str | None:
    refusal = setpoint_refusal(t, target, "GUIDED", LIMITS, FENCE)
    return None if refusal is None else refusal.code


NEAR = PositionTarget(1.25, 2.0, -2.0, 0.5)


def test_a_good_setpoint_passes() -> None:
    assert code(telemetry(), NEAR) is None


@pytest.mark.parametrize(("changes", "expected"), [
    ({"mode": "LOITER"}, "mode"),
    ({"mode": "STABILIZE"}, "mode"),
    ({"armed": False}, "disarmed"),
    ({"heard_age_s": 1.51}, "stale_link"),
    ({"heard_age_s": math.inf}, "stale_link"),
    ({"heard_age_s": math.nan}, "stale_link"),
    ({"north_m": None}, "no_position"),
    ({"east_m": math.nan}, "no_position"),
    ({"position_age_s": 2.0}, "stale_position"),
])
def test_link_rules(changes, expected) -> None:
    assert code(telemetry(**changes), NEAR) == expected


def test_the_mode_check_comes_first_and_names_both_modes() -> None:
    refusal = link_refusal(telemetry(mode="LOITER", armed=False), "GUIDED", LIMITS)
    assert refusal is not None and refusal.code == "mode"
    assert "LOITER" in refusal.reason and "GUIDED" in refusal.reason


@pytest.mark.parametrize(("target", "expected"), [
    (PositionTarget(2.0, 2.0, -2.0, 0.0), None),                 # exactly max_step away
    (PositionTarget(2.01, 2.0, -2.0, 0.0), "step_too_long"),
    (PositionTarget(1.0, 2.0, -3.1, 0.0), "step_too_long"),      # steps are 3-D
    (PositionTarget(1.0, 2.0, -2.0, math.nan), "not_finite"),
    (PositionTarget(math.inf, 2.0, -2.0, 0.0), "not_finite"),
])
def test_step_rules(target, expected) -> None:
    assert code(telemetry(), target) == expected


def test_geofence_distance_and_altitude() -> None:
    edge = telemetry(north_m=9.5, east_m=0.0)
    assert code(edge, PositionTarget(10.0, 0.0, -2.0, 0.0)) is None
    refusal = setpoint_refusal(edge, PositionTarget(10.2, 0.0, -2.0, 0.0), "GUIDED", LIMITS,
                               FENCE)
    assert refusal is not None and refusal.code == "geofence_distance"
    assert "10.20 m from where homing started" in refusal.reason
    high = telemetry(down_m=-3.8)
    assert code(high, PositionTarget(1.0, 2.0, -4.0, 0.0)) is None
    assert code(high, PositionTarget(1.0, 2.0, -4.1, 0.0)) == "geofence_altitude"


def test_step_and_hold_targets_come_from_the_estimate() -> None:
    t = telemetry()
    assert target_from_step(t, PositionStep(0.25, -0.1, 1.0)) == PositionTarget(1.25, 1.9,
                                                                                -2.0, 1.0)
    assert hold_target(t) == PositionTarget(1.0, 2.0, -2.0, 0.3)
    with pytest.raises(SafetyRefusal) as e:
        target_from_step(telemetry(north_m=None), PositionStep(0.25, 0, 0))
    assert e.value.code == "no_position"
    with pytest.raises(SafetyRefusal):
        hold_target(telemetry(yaw_rad=None))


def test_telemetry_is_immutable() -> None:
    t = telemetry()
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.north_m = 5.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        t.last_heard_t_s["HEARTBEAT"] = 1.0  # type: ignore[index]


# PX4's OFFBOARD stream, one tick: (phase, mode, armed) -> what goes out
OLD = PositionTarget(5.0, 5.0, -3.0, 1.0)       # an earlier target, far from the vehicle
HERE = PositionTarget(1.0, 2.0, -2.0, 0.3)      # telemetry()'s estimate and yaw


@pytest.mark.parametrize(("phase", "mode", "armed", "expected"), [
    ("priming", "LOITER", False, OLD),     # the hold it primed with, in any mode
    ("priming", "LOITER", True, OLD),
    ("engaged", "OFFBOARD", True, OLD),    # flying: the last setpoint
    ("engaged", "OFFBOARD", False, HERE),  # disarmed in OFFBOARD: a hold where it stands
    ("engaged", "LOITER", True, "mode"),   # left OFFBOARD: the stream stops
    ("standby", "LOITER", True, HERE),     # for the pilot's switch: a hold, renewed
    ("standby", "POSCTL", False, HERE),
    ("standby", "OFFBOARD", True, OLD),    # the pilot switched: it holds where it was
])
def test_the_offboard_stream_tick(phase, mode, armed, expected) -> None:
    t = telemetry(autopilot="px4", mode=mode, armed=armed)
    sent = stream_setpoint(t, OLD, "OFFBOARD", LIMITS, phase)
    if isinstance(expected, str):
        assert isinstance(sent, SafetyRefusal) and sent.code == expected
    else:
        assert sent == expected


@pytest.mark.parametrize("phase", ["priming", "engaged", "standby"])
def test_the_offboard_stream_stops_on_a_stale_link_in_every_phase(phase) -> None:
    t = telemetry(autopilot="px4", mode="OFFBOARD", heard_age_s=2.0)
    sent = stream_setpoint(t, OLD, "OFFBOARD", LIMITS, phase)
    assert isinstance(sent, SafetyRefusal) and sent.code == "stale_link"
