"""The homing controller, as in the paper: look, yaw to the home direction, step, again, until
the vehicle oscillates about the nest.

Its decisions are pure functions in decisions.py (tested without a vehicle). `HomingController`
is the loop that acts on them over a `VehicleLink` (vehicle_link.py; the bridge's
`MavlinkLink`), a frame source and a `Pipeline`:

    waiting  -> the pilot puts the vehicle in GUIDED and arms it (or --takeoff does)
    inbound  -> optional: fly straight to the odometry's home estimate at a set speed
    homing   -> settle; take a frame captured after settling; infer; step `step_m` that way
    arrived / stopped -> hold (LOITER) or land; why goes to the GCS as STATUSTEXT and the log

A refused or unconfident look is never a step: the vehicle holds and looks again. A run ends in
an `Outcome` named by what happened; the exit code of it is the command line's business
(onboard.py).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Final

from homing.deploy.attitude import attitude_at_capture
from homing.deploy.camera import (
    CameraError,
    Frame,
    FrameSource,
    StaleFrameError,
    identical_images,
)
from homing.deploy.conventions import bearing_rad
from homing.deploy.decisions import (
    ARRIVED,
    HOLD,
    STEP,
    ArrivalTest,
    LookHistory,
    decide_look,
    inbound_target,
    override_reason,
    readiness,
    step_origin,
    telemetry_refusal,
    yaw_at,
)
from homing.deploy.engine import BlankView, InferenceRefused
from homing.deploy.formats.homing_log import FrameStore, HomingLog
from homing.deploy.pipeline import Look, Pipeline
from homing.deploy.refine import ViewHoming
from homing.deploy.status import StatusBoard
from homing.deploy.unwarp import FrameError
from homing.deploy.vehicle_link import TelemetryLike, VehicleLink
from homing.firmware_bridge import PositionTarget, SafetyRefusal

# MAVLink MAV_SEVERITY values used for STATUSTEXT.
SEVERITY_ERROR: Final = 3
SEVERITY_WARNING: Final = 4
SEVERITY_NOTICE: Final = 5
SEVERITY_INFO: Final = 6
# a step whose next look needs its yaw (StepPlan.settle_yaw) settles within this of it too
SETTLE_YAW_TOL_RAD: Final = math.radians(10.0)


class Phase(StrEnum):
    WAITING = "waiting"
    TAKEOFF = "takeoff"
    INBOUND = "inbound"
    HOMING = "homing"
    ARRIVED = "arrived"
    STOPPED = "stopped"


@dataclass(frozen=True)
class ControllerConfig:
    step_m: float = 0.25
    max_steps: int = 200
    min_confidence: float = 0.3
    on_arrival: str = "loiter"             # "loiter" or "land"
    dry_run: bool = False
    takeoff_alt_m: float | None = None
    inbound_ne: tuple[float, float] | None = None
    inbound_speed_m_s: float = 1.0
    inbound_tol_m: float = 0.3
    inbound_lead_m: float = 0.8           # below the bridge's max step (1 m by default)
    max_frame_age_s: float = 0.5           # a frame older than this is never used
    frame_timeout_s: float = 1.0           # wait for a frame captured after settling
    camera_lost_s: float = 10.0            # no usable frame for this long: stop homing
    # Settled = within settle_tol_m of the commanded target and slower than settle_speed_m_s.
    # ArduCopter's GUIDED position target goes through AC_PosControl::input_pos_xyz, a
    # jerk-limited kinematic path (AP_Math/control.cpp shape_pos_vel_accel: a sqrt controller
    # whose linear gain is 0.5 * PSC_JERK_XY / WPNAV_ACCEL, 1 /s with the defaults 5 m/s^3
    # and 2.5 m/s^2), tracked by PSC_POSXY_P (1) and PSC_VELXY_P/I/D (2, 1, 0.5): near the
    # target the vehicle creeps in at a few times its remaining distance per second. So
    # 0.1 m and 0.2 m/s declared a 0.25 m step settled ~6 cm short (measured on ArduCopter
    # 4.8-dev SITL, issue 18), while it rests 0.5-2 cm from the target after ~1.5 s. 5 cm is
    # 2.5 x that resting error plus hover wobble; 0.05 m/s is the creep at 2.5-5 cm from the
    # target, so a look is taken within ~3 cm of it. In gusty air raise both (--settle-tol,
    # --settle-speed), or each look waits settle_timeout_s. Sources and the parameters:
    # docs/sitl.md, "How ArduCopter flies a step".
    settle_tol_m: float = 0.05
    settle_speed_m_s: float = 0.05
    settle_timeout_s: float = 8.0
    # settled also needs the yaw within this of the step's (None: the position alone, so a
    # look may come while the vehicle still turns; its yaw is then taken at the frame's
    # capture time, decisions.yaw_at)
    settle_yaw_tol_deg: float | None = None
    # the next step starts at the last target when the estimate is within this of it
    # (decisions.step_origin); farther off (wind, a pilot's nudge) at the estimate
    step_origin_tol_m: float = 0.1
    max_position_age_s: float = 1.0
    max_refusals: int = 20                 # looks refused in a row before giving up
    arrival: ArrivalTest = field(default_factory=ArrivalTest)

    def __post_init__(self) -> None:
        if self.on_arrival not in ("loiter", "land"):
            raise ValueError(f"on_arrival must be loiter or land, got {self.on_arrival!r}")
        if not 0 < self.step_m <= 2.0:
            raise ValueError(f"step_m must be in (0, 2] m, got {self.step_m}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {self.max_steps}")
        if not 0 <= self.min_confidence < 1.5:
            raise ValueError(f"min_confidence must be in [0, 1.5), got {self.min_confidence}")
        if self.takeoff_alt_m is not None and not 0.5 <= self.takeoff_alt_m <= 100:
            raise ValueError(f"takeoff altitude must be in [0.5, 100] m, got "
                             f"{self.takeoff_alt_m}")
        if not self.inbound_speed_m_s > 0:
            raise ValueError(f"inbound speed must be positive, got {self.inbound_speed_m_s}")
        if not self.settle_tol_m > 0 or not self.settle_speed_m_s > 0:
            raise ValueError(f"settle tolerance and speed must be positive, got "
                             f"{self.settle_tol_m} m, {self.settle_speed_m_s} m/s")
        if self.settle_yaw_tol_deg is not None and not 0 < self.settle_yaw_tol_deg <= 180:
            raise ValueError(f"--settle-yaw must be in (0, 180] degrees, got "
                             f"{self.settle_yaw_tol_deg}")
        if not 0 <= self.step_origin_tol_m <= self.step_m:
            raise ValueError(f"step origin tolerance must be in [0, step_m = {self.step_m}] m, "
                             f"got {self.step_origin_tol_m}")


@dataclass(frozen=True)
class Outcome:
    # arrived | max_steps | pilot_override | interrupted | camera_lost | refused | safety
    # (and, from onboard.py, error)
    outcome: str
    reason: str
    steps: int
    looks: int


class _Stop(Exception):
    def __init__(self, outcome: str, reason: str, hold: bool = True) -> None:
        super().__init__(reason)
        self.outcome, self.reason, self.hold = outcome, reason, hold


class HomingController:
    """One homing run. `stop` is set by the signal handler; every wait checks it."""

    def __init__(self, vehicle: VehicleLink, camera: FrameSource, pipeline: Pipeline,
                 log: HomingLog, config: ControllerConfig, stop: threading.Event | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 status: StatusBoard | None = None, frames: FrameStore | None = None,
                 view: ViewHoming | None = None) -> None:
        self.vehicle, self.camera, self.pipeline, self.log = vehicle, camera, pipeline, log
        self.view = view          # homing by view (refine.py); None: by the network alone
        self.cfg = config
        self.status = status      # the live status (status page, NAMED_VALUE_FLOAT)
        self.frames = frames      # --save-frames: every look's raw frame, named in its line
        self.stop = stop or threading.Event()
        self.clock = clock
        self.phase = Phase.WAITING
        self.steps = 0
        self.looks = 0
        self.history = LookHistory()    # the looks the arrival test weighs
        self._down_m = 0.0
        self._active = False     # setpoints were sent: a pilot's mode change is an override
        self._last_look_frame: Frame | None = None   # a frozen stream repeats its pixels
        self._last_target_ne: tuple[float, float] | None = None  # the last step's target
        self._step_start_ne: tuple[float, float] | None = None   # estimate at that step's look
        self.guided = vehicle.guided_mode

    # messages ----------------------------------------------------------------------------
    def _say(self, text: str, severity: int = SEVERITY_INFO) -> None:
        prefix = "homing(dry): " if self.cfg.dry_run else "homing: "
        try:
            self.vehicle.status_text((prefix + text)[:150], severity)  # bridge chunks it
        except Exception as e:  # telling the GCS must never stop the controller
            self.log.write("warning", text=f"status_text failed: {e}")

    def _set_phase(self, phase: Phase, reason: str) -> None:
        self.phase = phase
        self.log.write("phase", phase=str(phase), reason=reason)
        if self.status is not None:
            self.status.set_phase(str(phase), reason)
        self._say(f"{phase}: {reason}",
                  SEVERITY_NOTICE if phase in (Phase.ARRIVED, Phase.STOPPED) else SEVERITY_INFO)

    # checks ------------------------------------------------------------------------------
    def _check(self) -> TelemetryLike:
        """Telemetry, after the stop flag and the pilot's override have been honoured."""
        if self.stop.is_set():
            raise _Stop("interrupted", "interrupted by a signal")
        tel = self.vehicle.telemetry()
        if self._active and not self.cfg.dry_run:
            reason = override_reason(tel, bool(self.vehicle.pilot_override), self.guided)
            if reason:
                raise _Stop("pilot_override", reason, hold=False)
        return tel

    def _sleep(self, seconds: float) -> None:
        if self.stop.wait(seconds):
            raise _Stop("interrupted", "interrupted by a signal")

    # commands ----------------------------------------------------------------------------
    def _goto(self, north_m: float, east_m: float, yaw_rad: float) -> dict[str, float] | None:
        command = {"north_m": north_m, "east_m": east_m, "down_m": self._down_m,
                   "yaw_rad": yaw_rad}
        if self.cfg.dry_run:
            return None
        self.vehicle.goto(PositionTarget(north_m=north_m, east_m=east_m, down_m=self._down_m,
                                         yaw_rad=yaw_rad))
        self._active = True
        return command

    def hold(self) -> None:
        """Hold where the vehicle is; a refusal (the pilot has it, the link is stale) is
        logged, not raised: holding is what we do when something is wrong already."""
        if self.cfg.dry_run:
            return
        self._last_target_ne = None   # the hold targets where it is: the next step starts there
        try:
            self.vehicle.hold()
        except SafetyRefusal as e:
            self.log.write("warning", text=f"hold refused: {e}")

    def _begin(self) -> None:
        """A homing session in the bridge: geofence centred here, override latch cleared."""
        if not self.cfg.dry_run:
            try:
                self.vehicle.begin_homing()
            except SafetyRefusal as e:
                raise _Stop("safety", f"cannot begin homing: {e}", hold=False) from None

    def _end(self) -> None:
        if not self.cfg.dry_run:
            self.vehicle.end_homing()

    # phases ------------------------------------------------------------------------------
    def _wait_ready(self) -> TelemetryLike:
        """Until the pilot has selected the guided mode and armed. Standing by first lets PX4
        take the pilot's OFFBOARD (it needs a setpoint stream); the controller never selects
        the mode itself here."""
        standing = False

        def why_not(tel: TelemetryLike) -> str | None:
            nonlocal standing
            standing = standing or self._stand_by()
            return readiness(tel, self.cfg.max_position_age_s, self.guided)

        return self._wait_until(why_not)

    def _stand_by(self) -> bool:
        """True once the vehicle stands by for the pilot's hand-over; a refusal (no position
        yet) is tried again on the next wait."""
        try:
            self.vehicle.stand_by()
        except SafetyRefusal:
            return False
        return True

    def _wait_until(self, why_not: Callable[[TelemetryLike], str | None]) -> TelemetryLike:
        """Telemetry once `why_not(telemetry)` is None; each new reason is logged, the first
        is also said to the GCS."""
        said = None
        while True:
            tel = self._check()
            reason = why_not(tel)
            if reason is None:
                return tel
            if reason != said:
                self.log.write("waiting", reason=reason)
                if said is None:
                    self._say(f"waiting: {reason}")
                said = reason
            self._sleep(0.2)

    def _takeoff(self, alt_m: float) -> TelemetryLike:
        self._set_phase(Phase.TAKEOFF, f"to {alt_m:g} m")
        # a position first: PX4's OFFBOARD (and its setpoint stream) needs one, and an
        # autopilot that has just booted sets its EKF origin some seconds later
        self._wait_until(lambda tel: telemetry_refusal(tel, self.cfg.max_position_age_s))
        for name, call in ((f"set_mode {self.guided}", lambda: self.vehicle.set_mode(self.guided)),
                           ("arm", self.vehicle.arm),
                           ("takeoff", lambda: self.vehicle.takeoff(alt_m))):
            try:
                result = call()
            except SafetyRefusal as refusal:   # the bridge's own rules said no
                raise _Stop("refused", f"{name} refused: {refusal}", hold=False) from None
            if not result.accepted:
                raise _Stop("refused", f"{name} refused: {result.text}", hold=False)
        deadline = self.clock() + 30.0 + 2.0 * alt_m
        while True:
            tel = self._check()
            if (tel.down_m is not None and -tel.down_m >= alt_m - 0.3
                    and tel.mode == self.guided and tel.armed):
                self._active = True
                return tel
            if self.clock() > deadline:
                raise _Stop("refused", f"takeoff to {alt_m:g} m did not complete")
            self._sleep(0.1)

    def _inbound(self, tel: TelemetryLike, goal: tuple[float, float]) -> None:
        start = (tel.north_m, tel.east_m)
        self._set_phase(Phase.INBOUND, f"to N {goal[0]:.1f} E {goal[1]:.1f} at "
                        f"{self.cfg.inbound_speed_m_s:g} m/s")
        yaw = float(bearing_rad(start, goal))
        t0 = self.clock()
        while True:
            tel = self._check()
            pos = (tel.north_m, tel.east_m)
            if math.dist(pos, goal) <= self.cfg.inbound_tol_m:
                return
            target = inbound_target(start, goal, self.cfg.inbound_speed_m_s,
                                    self.clock() - t0, pos, self.cfg.inbound_lead_m)
            if self.cfg.dry_run:
                self.log.write("inbound", north_m=pos[0], east_m=pos[1],
                               would_send={"north_m": target[0], "east_m": target[1]})
                return  # nothing moves in a dry run: go straight to the looks
            self._goto(target[0], target[1], yaw)
            self._sleep(0.1)

    def _settle(self, target: tuple[float, float, float] | None, settle_yaw: bool = False
                ) -> tuple[float, bool]:
        """Wait (in short slices, honouring stop and override) until settled at the target,
        or where the vehicle is when there is none (after a hold); returns (time settled or
        gave up, settled?). `settle_yaw`: at the target's yaw too (SETTLE_YAW_TOL_RAD)."""
        # the tighter of a near step's own yaw settle and --settle-yaw (None: position only)
        tols = [SETTLE_YAW_TOL_RAD] if settle_yaw and target else []
        if self.cfg.settle_yaw_tol_deg is not None:
            tols.append(math.radians(self.cfg.settle_yaw_tol_deg))
        yaw_tol = min(tols) if tols else None
        deadline = self.clock() + self.cfg.settle_timeout_s
        while True:
            tel = self._check()
            if target is None and telemetry_refusal(tel, self.cfg.max_position_age_s) is None:
                target = (tel.north_m, tel.east_m, tel.yaw_rad)  # type: ignore[assignment]
            if target is not None:
                goal = PositionTarget(north_m=target[0], east_m=target[1],
                                      down_m=self._down_m, yaw_rad=target[2])
                if self.vehicle.wait_settled(goal, self.cfg.settle_tol_m, 0.25,
                                             max_speed_m_s=self.cfg.settle_speed_m_s,
                                             yaw_tol_rad=yaw_tol):
                    return self.clock(), True
            else:
                self._sleep(0.1)
            if self.clock() >= deadline:
                return self.clock(), False

    def _homing(self, tel: TelemetryLike) -> Outcome:
        self._set_phase(Phase.HOMING, f"step {self.cfg.step_m:g} m, max {self.cfg.max_steps}")
        target: tuple[float, float, float] | None = None   # settle where it is
        settle_yaw = False
        refusals = 0
        camera_ok_s = self.clock()
        while True:
            if self.steps >= self.cfg.max_steps:
                raise _Stop("max_steps", f"{self.steps} steps without arriving")
            settled_s, settled = self._settle(target, settle_yaw)
            target, settle_yaw = None, False   # after a refusal: settle (hold) where it is
            record: dict[str, Any] = {"step": self.steps, "phase": str(self.phase),
                                      "settled": settled}
            try:
                frame = self._read_new_view(settled_s)
            except CameraError as e:
                self._camera_fault(record, f"camera: {e}", camera_ok_s)
                continue
            tel = self._check()
            self.looks += 1
            record.update(frame_seq=frame.seq, frame_age_s=self.clock() - frame.t_capture_s)
            reason = telemetry_refusal(tel, self.cfg.max_position_age_s)
            if reason:   # no look is run on this frame: it is not saved either
                camera_ok_s = self.clock()    # the camera is fine, the telemetry is not
                refusals = self._refused(record, tel, reason, refusals)
                continue
            self._last_look_frame = frame
            attitude = attitude_at_capture(tel, frame.t_capture_s)   # logged whether used or not
            record.update(attitude.log_fields() if attitude else {})
            try:
                frame_yaw = yaw_at(tel, frame.t_capture_s)
                record.update(frame_yaw_rad=frame_yaw)   # what replay looks again with
                look = self.pipeline.look(frame.image, frame_yaw, attitude)
            except (BlankView, FrameError) as e:  # the camera shows no scene: a camera fault
                self._camera_fault(record, f"camera: no usable view ({e})", camera_ok_s, frame)
                self._sleep(0.2)   # until it comes back (sun, dark), without spinning
                continue
            except InferenceRefused as e:  # the model gave no answer on this view
                refusals = self._refused(record, tel, f"inference refused: {e}", refusals,
                                         frame)
                continue
            camera_ok_s = self.clock()
            record.update(predicted_rad=look.relative_rad, confidence=look.confidence,
                          gaze_yaw_rad=look.gaze_yaw_rad, bearing_rad=look.bearing_rad,
                          output_xy=look.output_xy,
                          timings_ms={"decode": frame.decode_ms, **look.timings_ms})
            origin, origin_kind = step_origin((tel.north_m, tel.east_m), self._last_target_ne,
                                              self.cfg.step_origin_tol_m)
            record.update(step_from=origin_kind, step_from_ne=list(origin))
            decided = decide_look(look, tel.north_m, tel.east_m, self.history, self.cfg,
                                  origin, self.view)
            if decided.view is not None:
                record.update(view=decided.view)
            if decided.decision == ARRIVED:
                self._log_step(record, tel, frame, look, ARRIVED, command=None,
                               refusal=decided.refusal, arrival=decided.arrival)
                return self._arrive(decided.arrival or "")
            if decided.decision == HOLD:
                refusals = self._refused(record, tel, decided.refusal or "", refusals, frame,
                                         look)
                continue
            refusals = 0
            plan = decided.plan
            assert plan is not None
            try:
                command = self._goto(plan.north_m, plan.east_m, plan.yaw_rad)
            except SafetyRefusal as e:
                self._log_step(record, tel, frame, look, HOLD, command=None,
                               refusal=f"safety: {e}")
                raise _Stop("safety", f"bridge refused the step: {e}") from None
            t_sent = self.clock()
            self.steps += 1
            self._log_step(record, tel, frame, look, STEP, command=command,
                           would_send=None if command else {"north_m": plan.north_m,
                                                            "east_m": plan.east_m,
                                                            "yaw_rad": plan.yaw_rad},
                           latency_ms=(t_sent - frame.t_capture_s) * 1e3, refusal=None)
            # A dry run never moves: it settles (and looks again) where the vehicle is.
            target = None if self.cfg.dry_run else (plan.north_m, plan.east_m, plan.yaw_rad)
            settle_yaw = plan.settle_yaw
            if command is not None:
                self._last_target_ne = (plan.north_m, plan.east_m)

    def _read_new_view(self, settled_s: float) -> Frame:
        """The newest frame captured after settling whose pixels differ from the last look's:
        a frozen stream (a stuck sensor behind a live encoder) repeats them with fresh capture
        times, and a repeated view is not a new look. CameraError (a camera fault: hold, and
        `camera_lost_s` applies) when no new view comes within `frame_timeout_s`."""
        deadline = self.clock() + self.cfg.frame_timeout_s
        after, repeated = settled_s, None
        last = self._last_look_frame
        while True:
            try:
                frame = self.camera.read_latest(self.cfg.max_frame_age_s, newer_than_s=after,
                                                timeout_s=max(0.0, deadline - self.clock()))
            except StaleFrameError:
                if repeated is None or last is None:
                    raise
                frame = repeated
            if last is None or not identical_images(frame.image, last.image):
                return frame
            if frame is repeated or self.clock() >= deadline:
                raise CameraError(f"frozen: frame {frame.seq} has the same pixels as frame "
                                  f"{last.seq} of the last look")
            after, repeated = frame.t_capture_s, frame

    def _log_step(self, record: dict[str, Any], tel: TelemetryLike, frame: Any,
                  look: Look | None, decision: str, **fields: Any) -> None:
        """The step line (after saving its frame, so a line never names a missing file), and
        the live status."""
        if self.frames is not None and frame is not None:
            try:
                record["frame_file"] = self.frames.save(frame.image, self.looks)
            except Exception as e:  # a full disk must not stop homing: log and go on
                record["frame_file"] = None
                self.log.write("warning", text=f"saving the frame failed: {e}")
        self._achieved_step(record, tel, decision, fields.get("command"))
        line = self.log.write("step", **record, **_pose(tel), decision=decision, **fields)
        if self.status is not None:
            self.status.step(line, None if look is None else look.panorama, self.steps,
                             self.looks)

    def _achieved_step(self, record: dict[str, Any], tel: TelemetryLike, decision: str,
                       command: dict[str, float] | None) -> None:
        """`achieved_step_m` on the first look after a flown step: the distance between the
        estimates at that step's look and at this one (consecutive settled positions). A step
        sent from here starts the next measurement."""
        here = None if tel.north_m is None or tel.east_m is None else (tel.north_m, tel.east_m)
        if self._step_start_ne is not None and here is not None:
            record["achieved_step_m"] = math.dist(self._step_start_ne, here)
            self._step_start_ne = None
        if decision == STEP and command is not None:
            self._step_start_ne = here

    def _refuse(self, record: dict[str, Any], tel: TelemetryLike, reason: str,
                frame: Any = None, look: Look | None = None) -> None:
        self._log_step(record, tel, frame, look, HOLD, command=None, refusal=reason)
        self.hold()

    def _camera_fault(self, record: dict[str, Any], reason: str, ok_since_s: float,
                      frame: Any = None) -> None:
        """Hold on a camera fault; `camera_lost_s` after the last usable frame, stop."""
        lost_s = self.clock() - ok_since_s
        self._refuse(record, self._check(), reason, frame)
        if lost_s >= self.cfg.camera_lost_s:
            raise _Stop("camera_lost", f"no usable frame for {lost_s:.0f} s")

    def _refused(self, record: dict[str, Any], tel: TelemetryLike, reason: str,
                 refusals: int, frame: Any = None, look: Look | None = None) -> int:
        self._refuse(record, tel, reason, frame, look)
        refusals += 1
        if refusals == 1:
            self._say(f"hold: {reason}", SEVERITY_WARNING)
        if refusals >= self.cfg.max_refusals:
            raise _Stop("refused", f"{refusals} looks refused in a row ({reason})")
        return refusals

    def _arrive(self, reason: str) -> Outcome:
        self._set_phase(Phase.ARRIVED, reason)
        if not self.cfg.dry_run:
            self.hold()
            self._end()
            mode = "LAND" if self.cfg.on_arrival == "land" else "LOITER"
            result = self.vehicle.set_mode(mode)
            if not result.accepted:
                self._say(f"{mode} refused: holding in GUIDED", SEVERITY_WARNING)
        return Outcome("arrived", reason, self.steps, self.looks)

    # entry -------------------------------------------------------------------------------
    def run(self) -> Outcome:
        """Never raises for a stop: returns the outcome; unexpected errors propagate (the
        caller holds and logs them)."""
        try:
            if self.cfg.dry_run:
                self._set_phase(Phase.WAITING, "dry run: no setpoints, no mode changes")
                tel = self._check()
            elif self.cfg.takeoff_alt_m is not None:
                tel = self._takeoff(self.cfg.takeoff_alt_m)
            else:
                self._set_phase(Phase.WAITING, "for GUIDED and armed")
                tel = self._wait_ready()
            self._begin()
            self._active = True
            self._down_m = float(tel.down_m or 0.0)
            if self.cfg.inbound_ne is not None:
                self._inbound(tel, self.cfg.inbound_ne)
                tel = self._check()
            return self._homing(tel)
        except _Stop as stop:
            if stop.hold and self._active:
                self.hold()
            self._end()
            self._set_phase(Phase.STOPPED, stop.reason)
            return Outcome(stop.outcome, stop.reason, self.steps, self.looks)


def _pose(tel: TelemetryLike) -> dict[str, float]:
    return {"north_m": tel.north_m, "east_m": tel.east_m, "down_m": tel.down_m,
            "yaw_rad": tel.yaw_rad, "mode": tel.mode}
