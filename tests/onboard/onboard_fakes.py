"""The onboard tests' fake vehicle: a `VehicleLink` (homing.deploy.vehicle_link) without an
autopilot. tests/onboard/test_onboard_vehicle_link.py checks that it implements the Protocol."""

from __future__ import annotations

from dataclasses import dataclass, replace

from homing.firmware_bridge import CommandResult, PositionTarget


@dataclass(frozen=True)
class Tel:
    mode: str = "GUIDED"
    armed: bool = True
    north_m: float | None = 0.0
    east_m: float | None = 0.0
    down_m: float | None = -2.0
    yaw_rad: float | None = 0.0
    yaw_rate_rad_s: float | None = None
    origin_known: bool = True
    position_age_s: float = 0.05
    link_ok: bool = True
    roll_rad: float | None = 0.0
    pitch_rad: float | None = 0.0
    attitudes: tuple[tuple[float, float, float], ...] = ()
    # what the recorder reads (vehicle_link.PoseTelemetry)
    t_s: float = 0.0
    position_t_s: float | None = None
    attitude_t_s: float | None = None
    autopilot: str = "ardupilot"
    system_id: int = 1


ACCEPTED = CommandResult(True, "ACCEPTED")


class FakeVehicle:
    """A VehicleLink (tests/onboard/test_onboard_vehicle_link.py checks it) that moves to each
    goto target at once and records every command; sessions (begin/end_homing) are not
    commands."""

    guided_mode = "GUIDED"

    def __init__(self, north_m: float, east_m: float, yaw_rad: float = 0.0) -> None:
        self.tel = Tel(north_m=north_m, east_m=east_m, yaw_rad=yaw_rad)
        self.commands: list[tuple] = []
        self.texts: list[str] = []
        self.pilot_override = False
        self.stood_by = 0
        self.on_goto = None   # hook: called after each goto

    def telemetry(self) -> Tel:
        return self.tel

    def arm(self) -> CommandResult:
        self.commands.append(("arm",))
        self.tel = replace(self.tel, armed=True)
        return ACCEPTED

    def takeoff(self, alt_m: float) -> CommandResult:
        self.commands.append(("takeoff", alt_m))
        self.tel = replace(self.tel, down_m=-alt_m)
        return ACCEPTED

    def begin_homing(self) -> PositionTarget:
        t = self.tel
        return PositionTarget(t.north_m, t.east_m, t.down_m, t.yaw_rad)

    def end_homing(self) -> None:
        pass

    def stand_by(self) -> None:
        self.stood_by += 1      # not a command: ArduPilot's GUIDED needs no stream

    def close(self) -> None:
        pass

    def goto(self, target) -> None:
        self.commands.append(("goto", target.north_m, target.east_m, target.yaw_rad))
        self.tel = replace(self.tel, north_m=target.north_m, east_m=target.east_m,
                           yaw_rad=target.yaw_rad)
        if self.on_goto:
            self.on_goto(self)

    def hold(self) -> None:
        self.commands.append(("hold",))

    def set_mode(self, mode: str) -> CommandResult:
        self.commands.append(("mode", mode))
        self.tel = replace(self.tel, mode=mode)
        return ACCEPTED

    def wait_settled(self, target, tol_m, timeout_s, *, max_speed_m_s: float = 0.2,
                     yaw_tol_rad: float | None = None) -> bool:
        return True

    def status_text(self, text: str, severity: int) -> None:
        self.texts.append(text)

    def named_value_float(self, name: str, value: float) -> None:
        pass
