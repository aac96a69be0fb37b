"""The homing controller's decisions, as pure functions of telemetry and looks (tested without
a vehicle): `readiness`, `override_reason`, `telemetry_refusal`, `look_refusal`, `plan_step`,
`step_origin`, `arrival`, `inbound_target`, and `decide_look`, which strings the look rules
together (with a view memory: `decide_look_by_view`, refine.py's homing by view). The loop
that acts on them is controller.py's `HomingController`; `homing-onboard replay` (replay.py)
decides with the same `decide_look`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Protocol

import numpy as np

from homing.deploy.conventions import homing_step, wrap_angle
from homing.deploy.pipeline import Look
from homing.deploy.refine import NestFix, ViewHoming, decide_by_view
from homing.deploy.vehicle_link import TelemetryLike

GUIDED: Final = "GUIDED"


def telemetry_refusal(tel: TelemetryLike, max_position_age_s: float = 1.0) -> str | None:
    """Why the telemetry cannot place a step (None: it can): no or stale position, no yaw."""
    if not tel.origin_known or tel.north_m is None or tel.east_m is None or tel.down_m is None:
        return "no local position estimate yet"
    if not tel.position_age_s <= max_position_age_s:
        return f"position estimate is {tel.position_age_s:.1f} s old"
    if tel.yaw_rad is None:
        return "no attitude (yaw) yet"
    return None


MAX_YAW_EXTRAPOLATION_S: Final = 0.5   # farther from the last ATTITUDE: its yaw as it is


def yaw_at(tel: TelemetryLike, t_s: float) -> float | None:
    """The vehicle's yaw at `t_s` (a frame's capture time, on the telemetry's clock): the last
    ATTITUDE's yaw carried over the time between at its yaw rate. A look is often taken while
    the vehicle still turns; the snapshot's yaw is then later than the frame by the look's
    latency (N times longer in the vehicle's seconds at a SITL's --speedup N)."""
    if tel.yaw_rad is None:
        return None
    if tel.yaw_rate_rad_s is None or tel.attitude_t_s is None:
        return tel.yaw_rad
    dt = t_s - tel.attitude_t_s
    if not abs(dt) <= MAX_YAW_EXTRAPOLATION_S:
        return tel.yaw_rad
    return float(wrap_angle(tel.yaw_rad + tel.yaw_rate_rad_s * dt))


def readiness(tel: TelemetryLike, max_position_age_s: float = 1.0,
              guided_mode: str = GUIDED) -> str | None:
    """Why homing may not start yet (None: it may): the pilot's guided mode (GUIDED on
    ArduPilot, OFFBOARD on PX4) + armed, a link, a position estimate."""
    if not tel.link_ok:
        return "no link to the autopilot"
    if tel.mode != guided_mode:
        return f"mode is {tel.mode}, waiting for {guided_mode}"
    if not tel.armed:
        return "not armed"
    return telemetry_refusal(tel, max_position_age_s)


def override_reason(tel: TelemetryLike, bridge_says: bool, guided_mode: str = GUIDED
                    ) -> str | None:
    """The pilot took the vehicle back: the mode left the guided one (or the bridge noticed
    it)."""
    if tel.mode != guided_mode:
        return f"pilot override: mode changed to {tel.mode}"
    if bridge_says:
        return "pilot override"
    return None


def look_refusal(look: Look, min_confidence: float) -> str | None:
    """Why a look must not become a step (None: step)."""
    if not all(math.isfinite(v) for v in (look.relative_rad, look.confidence, look.bearing_rad)):
        return "inference gave a non-finite angle"
    if look.confidence < min_confidence:
        return f"low confidence {look.confidence:.2f} < {min_confidence:g}"
    return None


@dataclass(frozen=True)
class StepPlan:
    yaw_rad: float               # the vehicle's new yaw: the home bearing
    north_m: float               # the step's target, local NED
    east_m: float
    settle_yaw: bool = False     # look again only once this yaw is reached (homing by view
                                 # pairs near-home looks of opposite gazes)


def plan_step(north_m: float, east_m: float, look: Look, step_m: float) -> StepPlan:
    """conventions.homing_step from the look's gaze and predicted angle."""
    new_yaw, target = homing_step((north_m, east_m), look.gaze_yaw_rad, look.relative_rad,
                                  step_m)
    return StepPlan(float(new_yaw), float(target[0]), float(target[1]))


TARGET: Final = "target"
ESTIMATE: Final = "estimate"


def step_origin(estimate_ne: tuple[float, float], last_target_ne: tuple[float, float] | None,
                max_offset_m: float) -> tuple[tuple[float, float], str]:
    """Where the next step starts, and why: (point, TARGET or ESTIMATE).

    A position controller rests a little short of a step's target (ArduCopter: 0.5-2 cm, and
    more when settling is declared while it still creeps in), and a step planned from where
    the vehicle rests would inherit that shortfall every time: 0.25 m steps flown as 0.19 m
    ones on a real ArduCopter SITL (issue 18). So when the estimate lies within
    `max_offset_m` of the last commanded target, the step starts at the target and has its
    full length in the end. Farther off, the vehicle did not get there (wind, a pilot's nudge,
    an estimate reset): the step starts where the vehicle is. No target yet (the first look,
    or after a hold, which targets the vehicle's own position): the estimate."""
    if last_target_ne is None or not max_offset_m > 0:
        return (float(estimate_ne[0]), float(estimate_ne[1])), ESTIMATE
    if math.dist(estimate_ne, last_target_ne) <= max_offset_m:
        return (float(last_target_ne[0]), float(last_target_ne[1])), TARGET
    return (float(estimate_ne[0]), float(estimate_ne[1])), ESTIMATE


@dataclass(frozen=True)
class ArrivalTest:
    """Home = the last `window` looks were taken within `radius_m` of their centroid and the
    mean of their predicted home vectors (world frame, length = confidence) is at most
    `max_mean_vector` long: the home vector field vanishes there. That is so both when the
    vehicle oscillates about the nest (the predicted directions reverse and cancel) and when
    the network's confidence collapses at the nest (near home every direction was trained).
    A straight approach (vectors agree, mean ~ confidence) or a wander (spread too wide) is
    not home. Looks refused for low confidence count (they are evidence); failed ones not."""

    window: int = 6
    radius_m: float = 0.5
    max_mean_vector: float = 0.3

    def __post_init__(self) -> None:
        if self.window < 2:
            raise ValueError(f"arrival window must be at least 2 looks, got {self.window}")
        if not self.radius_m > 0 or not 0 <= self.max_mean_vector < 1:
            raise ValueError("arrival radius must be > 0 and max mean vector in [0, 1)")


def arrival(points_ne: Sequence[tuple[float, float]], bearings_rad: Sequence[float],
            confidences: Sequence[float], test: ArrivalTest) -> str | None:
    """A reason (the arrival's evidence) when home, else None."""
    n = test.window
    if min(len(points_ne), len(bearings_rad), len(confidences)) < n:
        return None
    # Python floats: for a window of a few looks, numpy's per-call cost (about 30 us for
    # these dozen calls) is most of the homing step's decision time
    pts = [(float(p[0]), float(p[1])) for p in points_ne[-n:]]
    centre_n, centre_e = math.fsum(p[0] for p in pts) / n, math.fsum(p[1] for p in pts) / n
    spread = max(math.hypot(p[0] - centre_n, p[1] - centre_e) for p in pts)
    bc = list(zip(bearings_rad[-n:], confidences[-n:], strict=True))
    mean = math.hypot(math.fsum(c * math.cos(b) for b, c in bc) / n,
                      math.fsum(c * math.sin(b) for b, c in bc) / n)
    if spread <= test.radius_m and mean <= test.max_mean_vector:
        confidence = math.fsum(c for _, c in bc) / n
        return (f"home: last {n} looks within {spread:.2f} m, home vectors cancel "
                f"(mean {mean:.2f}, confidence {confidence:.2f})")
    return None


def inbound_target(start_ne: tuple[float, float], goal_ne: tuple[float, float],
                   speed_m_s: float, elapsed_s: float, position_ne: tuple[float, float],
                   max_lead_m: float) -> tuple[float, float]:
    """A setpoint moving from start to goal at `speed_m_s`, never more than `max_lead_m`
    ahead of the vehicle (the bridge refuses long steps)."""
    start, goal, pos = (np.asarray(p, dtype=np.float64) for p in (start_ne, goal_ne, position_ne))
    length = float(np.hypot(*(goal - start)))
    if length < 1e-9:
        return float(goal[0]), float(goal[1])
    carrot = start + (goal - start) * min(1.0, speed_m_s * elapsed_s / length)
    lead = carrot - pos
    dist = float(np.hypot(*lead))
    if dist > max_lead_m:
        carrot = pos + lead * (max_lead_m / dist)
    return float(carrot[0]), float(carrot[1])


STEP: Final = "step"
HOLD: Final = "hold"
ARRIVED: Final = "arrived"


@dataclass
class LookHistory:
    """The looks that count as arrival evidence, in order (positions in local NED); homing by
    view: the last look's nest fix when it was near home (refine.NestFix)."""

    points_ne: list[tuple[float, float]] = field(default_factory=list)
    bearings_rad: list[float] = field(default_factory=list)
    confidences: list[float] = field(default_factory=list)
    nest_fix: NestFix | None = None


@dataclass(frozen=True)
class LookDecision:
    decision: str                  # STEP, HOLD or ARRIVED
    refusal: str | None            # why not a step (HOLD; ARRIVED on a low-confidence look)
    arrival: str | None            # the arrival test's evidence (ARRIVED)
    plan: StepPlan | None          # the step (STEP)
    view: dict[str, Any] | None = None   # homing by view: the evidence (for the log)


class LookRules(Protocol):
    """What decide_look needs of the controller's configuration (ControllerConfig)."""

    @property
    def min_confidence(self) -> float: ...
    @property
    def step_m(self) -> float: ...
    @property
    def arrival(self) -> ArrivalTest: ...


def decide_look(look: Look, north_m: float, east_m: float, history: LookHistory,
                cfg: LookRules, origin_ne: tuple[float, float] | None = None,
                view: ViewHoming | None = None) -> LookDecision:
    """What one look means: step, hold and look again, or home. Appends the look to `history`
    when it is arrival evidence (at the estimate (north_m, east_m)). A step starts at
    `origin_ne` (step_origin's choice; None: the estimate). The controller and
    `homing-onboard replay` both decide here, so a replay with the same model reproduces the
    flight's decisions exactly."""
    if view is not None:
        return decide_look_by_view(look, north_m, east_m, cfg, origin_ne, view, history)
    reason = look_refusal(look, cfg.min_confidence)
    if reason is None or "low confidence" in reason:
        history.points_ne.append((north_m, east_m))
        history.bearings_rad.append(look.bearing_rad)
        history.confidences.append(look.confidence)
        home = arrival(history.points_ne, history.bearings_rad, history.confidences,
                       cfg.arrival)
        if home:
            return LookDecision(ARRIVED, reason, home, None)
    if reason:
        return LookDecision(HOLD, reason, None, None)
    start = (north_m, east_m) if origin_ne is None else origin_ne
    return LookDecision(STEP, None, None, plan_step(start[0], start[1], look, cfg.step_m))


def decide_look_by_view(look: Look, north_m: float, east_m: float, cfg: LookRules,
                        origin_ne: tuple[float, float] | None, view: ViewHoming,
                        history: LookHistory | None = None) -> LookDecision:
    """Homing by view (refine.py): home when the look matches the nest view closely enough or
    two looks with opposite gazes localise it at the nest, a straight step to the nest from
    where it localises near home, and farther out the network's bearing (perfect memory:
    the best match's) with an adaptive step. A look below --min-confidence does not hold:
    near home the network's confidence collapses by design and the views decide; farther
    out the best-matching stored view's home direction stands in. `history` keeps the last
    near-home look's nest fix (None: no pairing)."""
    if look.panorama is None:
        raise ValueError("homing by view needs the look's panorama")
    reason = look_refusal(look, cfg.min_confidence)
    if reason and "low confidence" not in reason:
        return LookDecision(HOLD, reason, None, None)
    d = decide_by_view(view, look.panorama, (north_m, east_m), look.gaze_yaw_rad,
                       look.relative_rad, cfg.step_m, origin_ne, confident=reason is None,
                       last_fix=None if history is None else history.nest_fix)
    if history is not None:
        history.nest_fix = d.fix
    evidence = {"mode": d.mode, **d.evidence}
    if d.arrived:
        where = ("localised at the nest, twice" if "nest_offset_n_m" in d.evidence else
                 f"nest difference {d.nest_ratio:.2f} x its 1 m value")
        return LookDecision(ARRIVED, None, f"home by view: {where}", None, evidence)
    return LookDecision(STEP, None, None, StepPlan(d.yaw_rad, d.target_ne[0], d.target_ne[1],
                                                   settle_yaw=d.mode == "localised"),
                        evidence)
