"""The rules every setpoint must pass, as pure functions of a telemetry snapshot.

The bridge calls these itself before it sends anything; callers cannot skip them. Each rule
returns a SafetyRefusal (not raised) so that the caller of the rules decides how to log and
surface it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from homing.firmware_bridge.codec import finite
from homing.firmware_bridge.types import (
    PositionStep,
    PositionTarget,
    SafetyLimits,
    SafetyRefusal,
    Telemetry,
)


@dataclass(frozen=True)
class FenceCentre:
    """Where the homing session began (local NED metres)."""

    north_m: float
    east_m: float
    down_m: float


def link_refusal(t: Telemetry, expected_mode: str, limits: SafetyLimits,
                 require_armed: bool = True) -> SafetyRefusal | None:
    """Mode, armed, link freshness and a fresh position: what any setpoint needs."""
    if t.mode != expected_mode:
        return SafetyRefusal(f"mode is {t.mode}, setpoints are only sent in {expected_mode}",
                             "mode")
    if require_armed and not t.armed:
        return SafetyRefusal("vehicle is disarmed", "disarmed")
    if not t.heard_age_s <= limits.link_timeout_s:
        return SafetyRefusal(f"autopilot last heard {t.heard_age_s:.2f} s ago "
                             f"(limit {limits.link_timeout_s:.2f} s)", "stale_link")
    if not t.position_known or not finite(t.north_m, t.east_m, t.down_m):
        return SafetyRefusal("no local position estimate (EKF origin not set?)", "no_position")
    if not t.position_age_s <= limits.link_timeout_s:
        return SafetyRefusal(f"local position is {t.position_age_s:.2f} s old "
                             f"(limit {limits.link_timeout_s:.2f} s)", "stale_position")
    return None


def target_refusal(t: Telemetry, target: PositionTarget, limits: SafetyLimits,
                   fence: FenceCentre) -> SafetyRefusal | None:
    """Step length and geofence for a target; assumes link_refusal passed."""
    if not finite(target.north_m, target.east_m, target.down_m, target.yaw_rad):
        return SafetyRefusal(f"target is not finite: {target}", "not_finite")
    assert t.north_m is not None and t.east_m is not None and t.down_m is not None
    step = math.dist((t.north_m, t.east_m, t.down_m),
                     (target.north_m, target.east_m, target.down_m))
    if step > limits.max_step_m:
        return SafetyRefusal(f"step of {step:.2f} m exceeds the {limits.max_step_m:.2f} m "
                             "limit", "step_too_long")
    radius = math.hypot(target.north_m - fence.north_m, target.east_m - fence.east_m)
    if radius > limits.max_distance_m:
        return SafetyRefusal(f"target is {radius:.2f} m from where homing started (geofence "
                             f"{limits.max_distance_m:.2f} m)", "geofence_distance")
    climb = abs(target.down_m - fence.down_m)
    if climb > limits.max_altitude_change_m:
        return SafetyRefusal(f"target altitude differs by {climb:.2f} m from where homing "
                             f"started (limit {limits.max_altitude_change_m:.2f} m)",
                             "geofence_altitude")
    return None


def setpoint_refusal(t: Telemetry, target: PositionTarget, expected_mode: str,
                     limits: SafetyLimits, fence: FenceCentre) -> SafetyRefusal | None:
    return link_refusal(t, expected_mode, limits) or target_refusal(t, target, limits, fence)


def target_from_step(t: Telemetry, step: PositionStep) -> PositionTarget:
    """The absolute LOCAL_NED target of a step from the current estimate (altitude kept)."""
    if not t.position_known:
        raise SafetyRefusal("no local position estimate (EKF origin not set?)", "no_position")
    assert t.north_m is not None and t.east_m is not None and t.down_m is not None
    return PositionTarget(t.north_m + step.north_m, t.east_m + step.east_m, t.down_m,
                          step.yaw_rad)


def hold_target(t: Telemetry) -> PositionTarget:
    """Hold: the current estimate and the current yaw."""
    if not t.position_known or t.yaw_rad is None:
        raise SafetyRefusal("no position or yaw estimate to hold at", "no_position")
    assert t.north_m is not None and t.east_m is not None and t.down_m is not None
    return PositionTarget(t.north_m, t.east_m, t.down_m, t.yaw_rad)


# What PX4's OFFBOARD stream is for at the moment (link.py): priming our own OFFBOARD request,
# standing by for the pilot's, or flying in OFFBOARD (engaged).
StreamPhase = Literal["priming", "standby", "engaged"]


def stream_setpoint(t: Telemetry, last: PositionTarget, guided_mode: str,
                    limits: SafetyLimits, phase: StreamPhase) -> PositionTarget | SafetyRefusal:
    """PX4's OFFBOARD stream, one tick: the setpoint to resend, or why the stream stops.

    PX4 needs the stream (its offboard "proof of life") before it accepts OFFBOARD, before it
    arms in OFFBOARD and all the while in OFFBOARD: offboardCheck.cpp counts the signal lost
    once the last setpoint is older than COM_OF_LOSS_T (1 s), and PX4's docs
    (flight_modes/offboard.md) say the stream must be active "before arming in offboard mode
    or switching to offboard mode when flying". PX4 flies a setpoint only in OFFBOARD and only
    armed (mavlink_receiver.cpp publishes it "only ... once in OFFBOARD"; the controllers run
    armed). So:

    - priming (before our own OFFBOARD request): the hold target, in the current mode, armed
      or not;
    - standby (for the pilot's switch to OFFBOARD; the bridge asks for no mode): outside
      OFFBOARD a hold at the current estimate, refreshed every tick, so that the vehicle holds
      where it is when the switch comes; in OFFBOARD the last one (it holds there);
    - engaged in OFFBOARD and armed: the last setpoint, as every setpoint (mode, link and
      position rules);
    - engaged in OFFBOARD and disarmed: a hold at the current estimate, so that the stream
      lives on through the arming, and an armed vehicle holds where it stands rather than fly
      to an old target.
    """
    engaged = phase == "engaged"
    refusal = link_refusal(t, guided_mode if engaged else t.mode, limits, require_armed=False)
    if refusal is not None:
        return refusal
    if phase == "priming" or (engaged and t.armed) or (
            phase == "standby" and t.mode == guided_mode):
        return last
    try:
        return hold_target(t)
    except SafetyRefusal as refusal:
        return refusal
