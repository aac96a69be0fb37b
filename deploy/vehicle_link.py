"""`VehicleLink`: what deploy uses of the link to the autopilot.

The controller (controller.py), the recorder (recorder.py) and the status reporter (status.py)
talk to the vehicle only through these members. `homing.firmware_bridge.MavlinkLink` is the
real one; the tests' fake vehicle (tests/onboard/test_onboard_controller.py) is another, and
tests/onboard/test_onboard_vehicle_link.py checks that both have every member with a
compatible signature. Positions are local NED metres, yaws NED radians (0 north, clockwise +).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from homing.firmware_bridge import CommandResult, PositionTarget


class TelemetryLike(Protocol):
    """The telemetry snapshot fields the controller reads."""

    mode: str
    armed: bool
    north_m: float | None        # None until the autopilot has a local position
    east_m: float | None
    down_m: float | None
    yaw_rad: float | None
    yaw_rate_rad_s: float | None  # with yaw_rad: the yaw at a frame's capture time
    attitude_t_s: float | None   # arrival of the last ATTITUDE (the link clock)
    origin_known: bool
    position_age_s: float
    link_ok: bool
    roll_rad: float | None       # ATTITUDE (right wing down +, nose up +); None until heard
    pitch_rad: float | None
    attitudes: tuple[tuple[float, float, float], ...]   # recent (t_s, roll, pitch), oldest first


class PoseTelemetry(Protocol):
    """The telemetry snapshot fields the recorder reads: the pose and when each part of it
    arrived (on the link clock: the autopilot's time, firmware_bridge/clock.py), and who sent
    it."""

    t_s: float                   # when the snapshot was taken
    north_m: float | None
    east_m: float | None
    down_m: float | None
    yaw_rad: float | None
    position_t_s: float | None   # arrival of the last LOCAL_POSITION_NED (None: never)
    autopilot: str               # 'ardupilot' | 'px4' | 'generic'
    system_id: int


class LinkTelemetry(TelemetryLike, PoseTelemetry, Protocol):
    """A snapshot from `VehicleLink.telemetry()`: what the controller and the recorder read."""


@runtime_checkable
class VehicleLink(Protocol):
    """The vehicle, as deploy sees it. Every command may raise the bridge's SafetyRefusal."""

    @property
    def guided_mode(self) -> str:
        """The autopilot's mode for external setpoints: GUIDED (ArduPilot), OFFBOARD (PX4)."""
        ...

    @property
    def pilot_override(self) -> bool:
        """Latched once the pilot took the vehicle out of the guided mode while homing."""
        ...

    def telemetry(self) -> LinkTelemetry:
        """A frozen snapshot of what the autopilot last said."""
        ...

    def set_mode(self, mode: str) -> CommandResult:
        """Change the mode, confirmed from the heartbeat."""
        ...

    def arm(self) -> CommandResult:
        ...

    def takeoff(self, alt_m: float) -> CommandResult:
        """Climb `alt_m` above the current position (armed, in the guided mode)."""
        ...

    def begin_homing(self) -> object:
        """A homing session: the geofence is centred here, a pilot override is cleared."""
        ...

    def end_homing(self) -> None:
        """End the session: later mode changes are not pilot overrides."""
        ...

    def stand_by(self) -> object:
        """Let the pilot hand the vehicle over by selecting the guided mode (PX4: a hold stream
        without a mode command, as OFFBOARD needs one; nothing on ArduPilot)."""
        ...

    def goto(self, target: PositionTarget) -> None:
        """An absolute local-NED position and yaw target, after the bridge's safety rules."""
        ...

    def hold(self) -> object:
        """Hold at the current estimate and yaw."""
        ...

    def wait_settled(self, target: PositionTarget, tol_m: float, timeout_s: float, *,
                     max_speed_m_s: float = 0.2, yaw_tol_rad: float | None = None) -> bool:
        """True once telemetry puts the vehicle within `tol_m` of `target`, slower than
        `max_speed_m_s` (LOCAL_POSITION_NED's velocity) and, if given, within `yaw_tol_rad`
        of its yaw."""
        ...

    def status_text(self, text: str, severity: int) -> None:
        """STATUSTEXT to the ground station (MAV_SEVERITY 0..7)."""
        ...

    def named_value_float(self, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT (name at most 10 ASCII characters) for a ground-station graph."""
        ...

    def close(self) -> None:
        ...
