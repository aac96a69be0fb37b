"""A small ground-station driver in raw pymavlink: what a pilot's mission script does.

The mission flies the learning flight and the outbound/inbound legs with this, never with
`homing.firmware_bridge` (design.md: sitl/ speaks MAVLink with its own code). It does what an
ArduCopter user does by hand: wait for the heartbeat and a position estimate, GUIDED, arm,
take off, SET_POSITION_TARGET_LOCAL_NED with type_mask 2552 (position + yaw: measured on a real
ArduCopter), and confirm arrival from LOCAL_POSITION_NED (setpoints are never acked).

    with GcsDriver.connect("udpin:127.0.0.1:14551") as gcs:
        gcs.guided_takeoff(1.89)
        gcs.goto(NedTarget(5.0, 0.0, -1.89, 0.0))
        gcs.wait_arrived(target, tol_m=0.05, timeout_s=20)
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402  (after MAVLINK20: MAVLink 2 framing)

MAV = mavutil.mavlink
GUIDED_MODE: Final = 4            # ArduCopter custom_mode numbers
LOITER_MODE: Final = 5
MODE_NAMES: Final = {0: "STABILIZE", 4: "GUIDED", 5: "LOITER", 6: "RTL", 9: "LAND"}
TYPE_MASK_POSITION_YAW: Final = 2552   # 0x09F8: x, y, z and yaw used; velocity, accel, rate not
TELEMETRY_HZ: Final = 20.0
ON_GROUND_M: Final = 0.3          # below this height above the origin the vehicle is landed


class GcsError(RuntimeError):
    """The vehicle refused or did not do what the driver asked; the message says what."""


@dataclass(frozen=True)
class NedTarget:
    """A position target, local NED metres from the EKF origin, NED yaw (0 north, cw +)."""

    north_m: float
    east_m: float
    down_m: float
    yaw_rad: float


@dataclass(frozen=True)
class GcsView:
    """What the ground station last heard: the autopilot's *estimate* (with drift)."""

    t_s: float                  # time.monotonic() of the last LOCAL_POSITION_NED
    north_m: float
    east_m: float
    down_m: float
    speed_h_m_s: float
    yaw_rad: float
    mode: str
    armed: bool


class GcsDriver:
    """One MAVLink peer; a thread keeps the latest telemetry and sends a 1 Hz GCS heartbeat."""

    def __init__(self, master: Any, *, timeout_s: float = 15.0) -> None:
        self.master = master
        self._lock = threading.Lock()        # pymavlink's sender is not thread-safe
        self._state: dict[str, Any] = {}
        self._acks: list[Any] = []
        self.texts: list[str] = []
        self._stop = threading.Event()
        heartbeat = master.wait_heartbeat(timeout=timeout_s)
        if heartbeat is None:
            raise GcsError(f"no heartbeat from the vehicle within {timeout_s:g} s")
        self.autopilot = int(heartbeat.autopilot)   # MAV_AUTOPILOT_*: ArduPilot 3, PX4 12
        self.target_system = master.target_system or 1
        self.target_component = master.target_component or 1
        self._handle(heartbeat)   # the mode and arming state are known from the start
        self._thread = threading.Thread(target=self._receive, name="gcs-rx", daemon=True)
        self._thread.start()
        for msg_id in (MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, MAV.MAVLINK_MSG_ID_ATTITUDE):
            self._command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / TELEMETRY_HZ,
                          wait_ack=False)

    @classmethod
    def connect(cls, url: str, timeout_s: float = 15.0) -> GcsDriver:
        master = mavutil.mavlink_connection(url, source_system=255, source_component=190,
                                            dialect="ardupilotmega")
        try:
            return cls(master, timeout_s=timeout_s)
        except BaseException:
            master.close()
            raise

    # --- receiving ----------------------------------------------------------------------------

    def _receive(self) -> None:
        next_heartbeat = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_heartbeat:
                with self._lock:
                    self.master.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID,
                                                   0, 0, MAV.MAV_STATE_ACTIVE)
                next_heartbeat = now + 1.0
            try:
                msg = self.master.recv_match(blocking=True, timeout=0.05)
            except (OSError, ValueError):
                continue
            if msg is not None:
                self._handle(msg)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if msg.get_srcSystem() != self.target_system:
            return
        with self._lock:
            if kind == "LOCAL_POSITION_NED":
                self._state["position"] = (time.monotonic(), msg.x, msg.y, msg.z,
                                           math.hypot(msg.vx, msg.vy))
            elif kind == "ATTITUDE":
                self._state["yaw"] = msg.yaw
            elif kind == "HEARTBEAT" and msg.get_srcComponent() == self.target_component:
                self._state["mode"] = MODE_NAMES.get(msg.custom_mode, str(msg.custom_mode))
                self._state["armed"] = bool(msg.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)
            elif kind == "COMMAND_ACK":
                self._acks.append(msg)
            elif kind == "STATUSTEXT":
                self.texts.append(msg.text)

    def view(self) -> GcsView | None:
        """The latest estimate, or None before the first LOCAL_POSITION_NED (no EKF origin)."""
        with self._lock:
            pos = self._state.get("position")
            if pos is None or "yaw" not in self._state:
                return None
            t, n, e, d, v = pos
            return GcsView(t, n, e, d, v, self._state["yaw"], self._state.get("mode", "?"),
                               self._state.get("armed", False))

    def wait_view(self, timeout_s: float, what: str = "a position estimate") -> GcsView:
        return _wait(self.view, timeout_s, f"no {what} within {timeout_s:g} s")

    # --- commands -----------------------------------------------------------------------------

    def _command(self, command: int, *params: float, wait_ack: bool = True,
                 timeout_s: float = 3.0) -> Any:
        p = list(params) + [0.0] * (7 - len(params))
        with self._lock:
            seen = len(self._acks)
            self.master.mav.command_long_send(self.target_system, self.target_component,
                                              command, 0, *p)
        if not wait_ack:
            return None

        def ack() -> Any:
            with self._lock:
                return next((a for a in self._acks[seen:] if a.command == command), None)

        return _wait(ack, timeout_s, f"no COMMAND_ACK for command {command}")

    def _accepted(self, what: str, command: int, *params: float, timeout_s: float = 10.0
                  ) -> None:
        """Send until accepted (GUIDED and arming are refused until there is an estimate)."""
        deadline = time.monotonic() + timeout_s
        while True:
            ack = self._command(command, *params)
            if ack.result == MAV.MAV_RESULT_ACCEPTED:
                return
            if time.monotonic() > deadline:
                raise GcsError(f"{what} refused (result {ack.result}; vehicle says: "
                               f"{' | '.join(self.texts[-3:]) or 'nothing'})")
            time.sleep(0.3)

    def set_mode(self, custom_mode: int) -> None:
        self._accepted(f"mode {MODE_NAMES.get(custom_mode, custom_mode)}",
                       MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                       custom_mode)

    def guided_takeoff(self, altitude_m: float, timeout_s: float = 30.0) -> GcsView:
        """GUIDED, arm, take off to `altitude_m` above the origin, wait until there.

        A vehicle already armed is taken only as this script left it, in GUIDED (then it
        climbs or descends to `altitude_m` where it is); armed in any other mode a pilot
        has it, and nothing is sent. A PX4 vehicle is refused: GUIDED and this takeoff are
        ArduCopter's (PX4's custom modes and OFFBOARD stream differ)."""
        view = self.wait_view(timeout_s)
        if self.autopilot == MAV.MAV_AUTOPILOT_PX4:
            raise GcsError("the vehicle is PX4: this ground-station script flies ArduCopter's "
                           "GUIDED only (docs/mission.md)")
        if view.armed and view.mode != "GUIDED":
            raise GcsError(f"the vehicle is armed in {view.mode}: a pilot has it; "
                           "not taking over")
        if view.armed and -view.down_m > ON_GROUND_M:   # airborne, as this script left it
            target = NedTarget(view.north_m, view.east_m, -altitude_m, view.yaw_rad)
            return self.wait_arrived(target, tol_m=0.1, timeout_s=timeout_s)
        if not view.armed:
            self.set_mode(GUIDED_MODE)
            # ArduPilot refuses arming while a pre-arm check fails (STATUSTEXT "PreArm: ...")
            self._accepted("arming", MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout_s=30.0)
        self._accepted("takeoff", MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude_m)
        return _wait(lambda: _reached_altitude(self.view(), altitude_m), timeout_s,
                     f"takeoff to {altitude_m} m not reached within {timeout_s:g} s")

    def goto(self, target: NedTarget) -> None:
        with self._lock:
            self.master.mav.set_position_target_local_ned_send(
                0, self.target_system, self.target_component, MAV.MAV_FRAME_LOCAL_NED,
                TYPE_MASK_POSITION_YAW, target.north_m, target.east_m, target.down_m,
                0, 0, 0, 0, 0, 0, target.yaw_rad, 0)

    def wait_arrived(self, target: NedTarget, tol_m: float, timeout_s: float,
                     max_speed_m_s: float = 0.1, resend_s: float = 1.0) -> GcsView:
        """Until the estimate is within `tol_m` (horizontally and vertically) of the target
        and slower than `max_speed_m_s`; the setpoint is re-sent every `resend_s` (a lost UDP
        datagram must not stall the flight)."""
        self.goto(target)
        last_sent = time.monotonic()

        def there() -> GcsView | None:
            nonlocal last_sent
            view = self.view()
            if view is not None and view.mode != "GUIDED":
                raise GcsError(f"the vehicle left GUIDED (now {view.mode}): a pilot has it")
            if time.monotonic() - last_sent > resend_s:
                self.goto(target)
                last_sent = time.monotonic()
            if view is None or not arrived(view, target, tol_m, max_speed_m_s):
                return None
            return view

        return _wait(there, timeout_s, f"target ({target.north_m:.2f}, {target.east_m:.2f}) "
                                       f"not reached within {timeout_s:g} s", poll_s=0.02)

    def fly_to(self, target: NedTarget, tol_m: float, speed_m_s: float = 5.0) -> GcsView:
        """A leg of any length; the time allowed follows from the distance and the speed."""
        view = self.wait_view(5.0)
        distance = math.hypot(target.north_m - view.north_m, target.east_m - view.east_m)
        return self.wait_arrived(target, tol_m, timeout_s=20.0 + 3.0 * distance / speed_m_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.master.close()

    def __enter__(self) -> GcsDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def arrived(view: GcsView, target: NedTarget, tol_m: float, max_speed_m_s: float) -> bool:
    return (math.hypot(view.north_m - target.north_m, view.east_m - target.east_m) <= tol_m
            and abs(view.down_m - target.down_m) <= max(tol_m, 0.1)
            and view.speed_h_m_s <= max_speed_m_s)


def _reached_altitude(view: GcsView | None, altitude_m: float) -> GcsView | None:
    return view if view is not None and -view.down_m >= altitude_m - 0.05 else None


def _wait(probe: Callable[[], Any], timeout_s: float, message: str, poll_s: float = 0.05
          ) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        value = probe()
        if value is not None:
            return value
        if time.monotonic() > deadline:
            raise GcsError(message)
        time.sleep(poll_s)
