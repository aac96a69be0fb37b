"""The autopilot stub: an ArduCopter-like (or PX4-like) MAVLink 2 flight controller around the
simulated vehicle.

Raw pymavlink, its own code (never homing.firmware_bridge), so that a test of the bridge
against it tests something. What it reproduces, and the ArduPilot and PX4 sources each
behaviour was taken from, is in docs/sitl.md. The flight stack's own rules are a
`Personality` (autopilot_personality.py): ArduCopter's (arducopter.py, the default) or PX4's
(px4.py). As ArduCopter, in short:

- HEARTBEAT as ArduCopter sends it (QUADROTOR, ARDUPILOTMEGA, base_mode flags, custom_mode
  in ArduCopter's numbering), system 1, component 1.
- SET_MODE (acked as COMMAND_ACK command 11, as ArduPilot does) and MAV_CMD_DO_SET_MODE;
  COMPONENT_ARM_DISARM, NAV_TAKEOFF (GUIDED, armed, landed), CONDITION_YAW,
  SET_MESSAGE_INTERVAL / GET_MESSAGE_INTERVAL / REQUEST_MESSAGE, REQUEST_DATA_STREAM (no ack),
  NAV_LAND / NAV_RETURN_TO_LAUNCH / NAV_LOITER_UNLIM, DO_CHANGE_SPEED, GET_HOME_POSITION,
  REQUEST_AUTOPILOT_CAPABILITIES; any other command is acked UNSUPPORTED.
- SET_POSITION_TARGET_LOCAL_NED with ArduCopter's type_mask and frame semantics; dropped
  without an ack outside GUIDED, before the EKF origin, or on the ground.
- No position estimate (no LOCAL_POSITION_NED, GUIDED and arming refused) until the EKF
  origin is set, `origin_delay_s` after boot. Armed on the ground for DISARM_DELAY (10 s):
  disarms itself.
- Per-link stream rates (each link is a MAVLink channel, as ArduPilot's serial ports are);
  HEARTBEAT and STATUSTEXT go to every link, a COMMAND_ACK to the link that asked.

Time is whatever the caller passes (a SimClock's simulated time in `serve`: time.monotonic()
at speedup 1; a virtual clock in tests).

This module is the mode core (links, the clock, the vehicle and its drift, the EKF origin,
what a mode does by its role, setpoint application, telemetry requests, the PARAM_* protocol);
around it: the personalities, autopilot_modes (ArduCopter's mode numbers), autopilot_streams
(per-link telemetry rates), autopilot_params (the PARAM_* table) and autopilot_messages (the
telemetry each message carries).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from homing.deploy.conventions import wrap_angle
from homing.sitl._mavlink_io import Link, MavlinkHub
from homing.sitl.arducopter import ARDUCOPTER
from homing.sitl.autopilot_messages import build
from homing.sitl.autopilot_params import Param, param_name, param_value_message
from homing.sitl.autopilot_personality import GUIDED, LAND, RTL, TAKEOFF, Personality
from homing.sitl.autopilot_streams import Streams, requested_interval_s
from homing.sitl.drift import OdometryDrift
from homing.sitl.dynamics import PointMassCopter, VehicleState
from homing.sitl.sim_clock import SimClock

M = mav2  # MAVLink constants and message classes (ardupilotmega v2.0 dialect)


@dataclass(frozen=True)
class AutopilotConfig:
    origin_delay_s: float = 1.0            # boot -> EKF origin (the real one: 20-40 s)
    origin_lat_deg: float = -35.363262     # ArduPilot SITL's default home (CMAC)
    origin_lon_deg: float = 149.165237
    origin_alt_m: float = 584.0
    disarm_delay_s: float = 10.0           # DISARM_DELAY
    rtl_alt_m: float = 15.0                # RTL_ALT 1500 cm
    system_id: int = 1
    component_id: int = 1
    version: tuple[int, int, int] = (4, 8, 0)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.origin_delay_s) and self.origin_delay_s >= 0):
            raise ValueError(f"origin_delay_s must be >= 0, got {self.origin_delay_s}")
        if not (-90 <= self.origin_lat_deg <= 90 and -180 <= self.origin_lon_deg <= 180):
            raise ValueError(f"origin lat/lon out of range: {self.origin_lat_deg}, "
                             f"{self.origin_lon_deg}")


@dataclass(frozen=True)
class Event:
    """Something the autopilot did, for tests and the log (not sent anywhere)."""

    t_s: float
    kind: str       # "mode", "arm", "disarm", "takeoff", "origin", "setpoint", "refused"
    detail: str


class Autopilot:
    """The flight controller's logic: `handle` a message from a link, `tick` the clock. The
    flight stack it speaks as is its `personality` (ArduCopter unless given)."""

    def __init__(self, config: AutopilotConfig, vehicle: PointMassCopter, drift: OdometryDrift,
                 *, boot_s: float, personality: Personality | None = None) -> None:
        self.config = config
        self.vehicle = vehicle
        self.drift = drift
        self.personality = personality or ARDUCOPTER
        self.boot_s = boot_s
        self.now_s = boot_s
        # Unix time on the simulated clock (SYSTEM_TIME), as ArduPilot's SITL simulates GPS time
        self.unix_offset_s = time.time() - boot_s
        self.mode = self.personality.boot_mode
        self.armed = False
        self.origin_set = False
        self.events: list[Event] = []
        self.lock = threading.Lock()  # held by `serve` around handle/tick; readers may take it
        self._links: dict[Link, Streams] = {}
        self._text_id = 0
        self.landed_since_s = boot_s       # on the ground (armed) since, for auto disarm
        self.armed_since_s = boot_s
        self.target_ned: tuple[float, float, float] | None = None   # the guided target
        self.rtl_phase = ""
        self.rtl_start_down_m = 0.0
        self._params = self.personality.default_params(self.config, self.vehicle.p)

    # --- links ---------------------------------------------------------------------------

    def add_link(self, link: Link) -> None:
        self._links[link] = self._new_streams()
        self._send_banner(link)

    def _new_streams(self) -> Streams:
        return Streams(dict(self.personality.default_intervals_s))

    def remove_link(self, link: Link) -> None:
        self._links.pop(link, None)

    @property
    def links(self) -> list[Link]:
        return [link for link in self._links if not link.closed]

    def broadcast(self, msg: Any) -> None:
        for link in self.links:
            link.send(msg)

    def status_text(self, severity: int, text: str) -> None:
        """STATUSTEXT to every link (ArduPilot's gcs().send_text, PX4's mavlink_log_*); a
        text over 50 characters goes in MAVLink 2 chunks (one id, chunk_seq 0, 1, ...)."""
        raw = text.encode()
        if len(raw) <= 50:
            self.broadcast(M.MAVLink_statustext_message(severity, raw, 0, 0))
            return
        self._text_id = self._text_id % 0xFFFF + 1
        for seq, i in enumerate(range(0, len(raw), 50)):
            self.broadcast(M.MAVLink_statustext_message(severity, raw[i:i + 50],
                                                        self._text_id, seq))

    def _send_banner(self, link: Link) -> None:
        for text in self.personality.banner(self):
            link.send(M.MAVLink_statustext_message(M.MAV_SEVERITY_INFO, text.encode(), 0, 0))

    def event(self, kind: str, detail: str) -> None:
        self.events.append(Event(self.now_s, kind, detail))

    # --- state ---------------------------------------------------------------------------

    @property
    def time_boot_ms(self) -> int:
        return int((self.now_s - self.boot_s) * 1000) & 0xFFFFFFFF

    def truth(self) -> VehicleState:
        return self.vehicle.state()

    def estimate_ned(self) -> tuple[float, float, float]:
        s = self.vehicle.state()
        n, e = self.drift.estimate_from_truth(s.north_m, s.east_m)
        return n, e, s.down_m

    @property
    def flying(self) -> bool:
        return self.vehicle.flying

    @property
    def role(self) -> str:
        """What the current mode does (autopilot_personality: GUIDED, HOLD, LAND, ...)."""
        return self.personality.role(self.mode)

    @property
    def guided_target(self) -> tuple[float, float, float] | None:
        """The guided position target (north, east, down m), None outside the guided mode
        (GUIDED, OFFBOARD) or before one."""
        return self.target_ned if self.role == GUIDED else None

    @property
    def mode_name(self) -> str:
        return self.personality.mode_name(self.mode)

    # --- the clock -----------------------------------------------------------------------

    def tick(self, now_s: float) -> None:
        """Advance the simulation to `now_s`, run the mode logic, send due telemetry."""
        if now_s < self.now_s:
            return
        while self.vehicle.t_s + 0.02 < now_s:  # drift follows the path every 20 ms
            self._advance_vehicle(self.vehicle.t_s + 0.02)
        self._advance_vehicle(now_s)
        self.now_s = now_s
        if not self.origin_set and now_s - self.boot_s >= self.config.origin_delay_s:
            self._set_origin()
        self._mode_logic()
        self._send_due()

    def _advance_vehicle(self, t_s: float) -> None:
        was_flying = self.vehicle.flying
        self.vehicle.advance(t_s)
        self.drift.update(self.vehicle.distance_flown_m)
        self.vehicle.estimate_offset_ne_m = self.drift.error_ne_m
        if was_flying and not self.vehicle.flying:
            self.landed_since_s = self.vehicle.t_s
            self.event("landed", self.mode_name)

    def _set_origin(self) -> None:
        self.origin_set = True
        self.event("origin", "EKF origin and home set")
        for text in self.personality.origin_texts():
            self.status_text(M.MAV_SEVERITY_INFO, text)
        # GCS::send_home_all / send_ekf_origin: announced on every link when they get set
        for msg_id in (M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, M.MAVLINK_MSG_ID_HOME_POSITION):
            msg = build(self, msg_id)
            if msg is not None:
                self.broadcast(msg)

    def _mode_logic(self) -> None:
        if self.armed and self.vehicle.flying:
            self.landed_since_s = self.now_s
            if self.role == RTL:
                self._rtl_step()
        self.personality.mode_logic(self)

    def _rtl_step(self) -> None:
        n, e, d = self.estimate_ned()
        s = self.vehicle.state()
        alt = self.personality.rtl_alt_m(self)
        if self.rtl_phase == "climb" and -d >= alt - 0.1:
            self.rtl_phase = "return"
            self.vehicle.command_position(0.0, 0.0, -alt)
        elif (self.rtl_phase == "return" and math.hypot(n, e) < 0.2
              and math.hypot(s.vn_m_s, s.ve_m_s) < 0.1):
            self.rtl_phase = "land"
            self.vehicle.land()

    # --- incoming messages ---------------------------------------------------------------

    def handle(self, link: Link, msg: Any) -> None:
        kind = msg.get_type()
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.config.system_id) and kind != "HEARTBEAT":
            return  # for another vehicle (MAVLink routing would forward it)
        handler = _HANDLERS.get(kind)
        if handler is not None:
            handler(self, link, msg)

    def ack(self, link: Link, msg: Any, command: int, result: int) -> None:
        link.send(M.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                                msg.get_srcComponent()))

    def _on_set_mode(self, link: Link, msg: Any) -> None:
        self.personality.on_set_mode(self, link, msg)

    def _on_command_long(self, link: Link, msg: Any) -> None:
        result = self._command(link, msg, msg.command,
                               (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                                msg.param6, msg.param7))
        if result is not None:
            self.ack(link, msg, msg.command, result)

    def _on_command_int(self, link: Link, msg: Any) -> None:
        # COMMAND_INT carries x, y as integers (degrees * 1e7); none of the commands the stub
        # serves uses them, so they pass through as numbers.
        result = self._command(link, msg, msg.command,
                               (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x),
                                float(msg.y), msg.z))
        if result is not None:
            self.ack(link, msg, msg.command, result)

    def _command(self, link: Link, msg: Any, command: int, p: tuple[float, ...]) -> int | None:
        own = self.personality.command(self, link, msg, command, p)
        if own is not None:
            return own
        if command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(link, int(p[0]), int(p[1]))
        if command == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            return self._get_message_interval(link, int(p[0]))
        if command == M.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(link, int(p[0]))
        if command == M.MAV_CMD_GET_HOME_POSITION:
            if not self.origin_set:
                return M.MAV_RESULT_FAILED
            for msg_id in (M.MAVLINK_MSG_ID_HOME_POSITION, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN):
                link.send(build(self, msg_id))
            return M.MAV_RESULT_ACCEPTED
        if command == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            link.send(build(self, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
            return M.MAV_RESULT_ACCEPTED
        self.event("refused", f"command {command} unsupported")
        return M.MAV_RESULT_UNSUPPORTED

    # --- modes ---------------------------------------------------------------------------

    def set_mode(self, mode: int) -> bool:
        """Ask for `mode` as a ground station would: True when the vehicle is (now) in it."""
        return (self.personality.request_mode(self, mode) == M.MAV_RESULT_ACCEPTED
                and self.mode == mode)

    def switch_mode(self, mode: int) -> None:
        """Change the mode (the personality has judged the request) and do what it does."""
        if mode == self.mode:
            return
        self.mode = mode
        self.event("mode", self.mode_name)
        self.enter_mode()
        if self.personality.announces_mode_change():
            self.broadcast(build(self, M.MAVLINK_MSG_ID_HEARTBEAT))

    def enter_mode(self) -> None:
        """What entering the current mode does to the vehicle, by the mode's role."""
        self.target_ned = None
        self.rtl_phase = ""
        if not self.vehicle.flying:
            return
        role = self.role
        if role == LAND:
            self.vehicle.land()
        elif role == RTL:
            self.rtl_phase = "climb"
            n, e, d = self.estimate_ned()
            self.rtl_start_down_m = d
            self.vehicle.clear_commands()
            self.vehicle.command_position(n, e, -self.personality.rtl_alt_m(self))
        elif role != TAKEOFF:
            # the guided mode starts at the stopping point; the others hold with centred sticks
            self.vehicle.clear_commands()
            self.vehicle.command_hold()

    def reboot(self, now_s: float) -> None:
        """A new boot on the same links (power cycle, watchdog; for fault injection): the state
        of an autopilot that has just started; the motors stop if it was flying."""
        self.armed = False
        if self.vehicle.flying:
            self.vehicle.land()
        self.boot_s = self.now_s = max(self.now_s, now_s)
        self.mode = self.personality.boot_mode
        self.origin_set = False
        self.target_ned = None
        self.rtl_phase = ""
        self.landed_since_s = self.now_s
        self._params = self.personality.default_params(self.config, self.vehicle.p)
        self.event("reboot", "new boot")
        for link in list(self._links):
            self._links[link] = self._new_streams()
            self._send_banner(link)

    # --- arming --------------------------------------------------------------------------

    def arm(self) -> None:
        """Arm (the personality has judged the request)."""
        self.armed = True
        self.landed_since_s = self.armed_since_s = self.now_s
        self.event("arm", self.mode_name)
        self.status_text(M.MAV_SEVERITY_INFO, self.personality.arm_text())

    def disarm(self, reason: str) -> None:
        self.armed = False
        self.event("disarm", reason)
        self.status_text(M.MAV_SEVERITY_INFO, self.personality.disarm_text(reason))
        if self.vehicle.flying:  # a forced disarm in the air: the motors stop
            self.vehicle.land()
        self.target_ned = None

    # --- setpoints -----------------------------------------------------------------------

    def _on_position_target(self, link: Link, msg: Any) -> None:
        self.personality.on_position_target(self, msg)

    def apply_setpoint(self, msg: Any, *, body: bool, position: bool, offset: bool,
                       yaw_relative: bool | None = None) -> None:
        """Fly to a SET_POSITION_TARGET_LOCAL_NED the personality has accepted: its position
        (added to the estimate when `offset`) if `position`, else its velocity; its yaw, or
        yaw rate, unless the type_mask ignores them. `body`: x, y are forward/right;
        `yaw_relative` (default `body`): yaw is a turn from the current heading."""
        mask = msg.type_mask
        yaw_now = self.vehicle.yaw

        def to_ne(x: float, y: float) -> tuple[float, float]:
            if not body:
                return x, y
            c, s = math.cos(yaw_now), math.sin(yaw_now)
            return c * x - s * y, s * x + c * y

        if position:
            n, e = to_ne(msg.x, msg.y)
            d = msg.z
            if offset:
                en, ee, ed = self.estimate_ned()
                n, e, d = n + en, e + ee, d + ed
            self.vehicle.command_position(n, e, d)
            self.target_ned = (n, e, d)
            self.event("setpoint", f"pos {n:.3f} {e:.3f} {d:.3f}")
        else:
            vn, ve = to_ne(msg.vx, msg.vy)
            self.vehicle.command_velocity(vn, ve, msg.vz)
            self.target_ned = None
            self.event("setpoint", f"vel {vn:.3f} {ve:.3f} {msg.vz:.3f}")
        relative = body if yaw_relative is None else yaw_relative
        if not mask & M.POSITION_TARGET_TYPEMASK_YAW_IGNORE:
            turn = msg.yaw if relative else float(wrap_angle(msg.yaw - yaw_now))
            self.vehicle.command_yaw(turn)
        elif not mask & M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE:
            self.vehicle.command_yaw_rate(msg.yaw_rate)

    # --- telemetry requests --------------------------------------------------------------

    def _on_request_data_stream(self, link: Link, msg: Any) -> None:
        # GCS_MAVLINK::handle_request_data_stream: no ack; start_stop 0 stops the group
        if not self.personality.handles_request_data_stream() or msg.start_stop not in (0, 1):
            return
        streams = self._links.get(link)
        if streams is not None:
            streams.set_group(msg.req_stream_id,
                              msg.req_message_rate if msg.start_stop == 1 else 0, self.now_s,
                              self.personality.stream_groups)

    def _set_message_interval(self, link: Link, msg_id: int, interval_us: int) -> int:
        interval = requested_interval_s(msg_id, interval_us,
                                        self.personality.default_intervals_s)
        if interval is None:
            return M.MAV_RESULT_FAILED
        streams = self._links.get(link)
        if streams is not None:
            streams.set(msg_id, interval, self.now_s)
        return M.MAV_RESULT_ACCEPTED

    def _get_message_interval(self, link: Link, msg_id: int) -> int:
        streams = self._links.get(link)
        if msg_id not in self.personality.default_intervals_s or streams is None:
            link.send(M.MAVLink_message_interval_message(msg_id, 0))
            return M.MAV_RESULT_FAILED
        interval = streams.intervals_s.get(msg_id, 0.0)
        link.send(M.MAVLink_message_interval_message(
            msg_id, int(interval * 1e6) if interval > 0 else -1))
        return M.MAV_RESULT_ACCEPTED

    def _request_message(self, link: Link, msg_id: int) -> int:
        if msg_id not in self.personality.default_intervals_s:
            return M.MAV_RESULT_FAILED
        msg = build(self, msg_id)
        if msg is not None:
            link.send(msg)
        return M.MAV_RESULT_ACCEPTED

    def _send_due(self) -> None:
        built: dict[int, Any] = {}
        for link, streams in list(self._links.items()):
            if link.closed:
                continue
            for msg_id in streams.take_due(self.now_s):
                if msg_id not in built:   # built once per tick, sent to every link due
                    built[msg_id] = build(self, msg_id)
                if built[msg_id] is not None:
                    link.send(built[msg_id])

    # --- parameters ----------------------------------------------------------------------

    def param(self, name: str) -> float:
        return self._params[name].value

    def set_param(self, name: str, value: float) -> None:
        self._params[name] = Param(float(value), self._params[name].kind)
        self.vehicle.p = self.personality.vehicle_with_param(self.vehicle.p, name, value)

    def _on_param_request_list(self, link: Link, msg: Any) -> None:
        for name in self._params:
            link.send(param_value_message(self._params, name))

    def _on_param_request_read(self, link: Link, msg: Any) -> None:
        names = list(self._params)
        name = param_name(msg.param_id)
        if msg.param_index >= 0:
            name = names[msg.param_index] if msg.param_index < len(names) else ""
        if name in self._params:
            link.send(param_value_message(self._params, name))

    def _on_param_set(self, link: Link, msg: Any) -> None:
        name = param_name(msg.param_id)
        if name not in self._params or not math.isfinite(msg.param_value):
            return
        self.set_param(name, msg.param_value)
        # both stacks announce a change on every link
        self.broadcast(param_value_message(self._params, name))


_HANDLERS: dict[str, Callable[[Autopilot, Link, Any], None]] = {
    "SET_MODE": Autopilot._on_set_mode,
    "COMMAND_LONG": Autopilot._on_command_long,
    "COMMAND_INT": Autopilot._on_command_int,
    "SET_POSITION_TARGET_LOCAL_NED": Autopilot._on_position_target,
    "REQUEST_DATA_STREAM": Autopilot._on_request_data_stream,
    "PARAM_REQUEST_LIST": Autopilot._on_param_request_list,
    "PARAM_REQUEST_READ": Autopilot._on_param_request_read,
    "PARAM_SET": Autopilot._on_param_set,
}

def serve(hub: MavlinkHub, autopilot: Autopilot, stop: threading.Event, *,
          tick_s: float = 0.01, on_tick: Callable[[Autopilot], None] | None = None,
          clock: SimClock | None = None) -> None:
    """The autopilot's main loop: read every link, handle, step the vehicle, send telemetry.
    The loop is paced on the wall (a tick every `tick_s`); the autopilot lives on `clock`'s
    simulated time (sim_clock.py; default: the wall, speedup 1)."""
    clock = clock or SimClock()
    next_tick = clock.wall()
    while not stop.is_set():
        wall = clock.wall()
        arrived = hub.poll(max(0.0, next_tick - wall))
        with autopilot.lock:
            now = clock.advance()
            for link, msg in arrived:
                autopilot.now_s = max(autopilot.now_s, now)
                autopilot.handle(link, msg)
            wall = clock.wall()
            if wall >= next_tick:
                autopilot.tick(clock.advance())
                next_tick += tick_s
                if next_tick < wall:  # overloaded: skip, do not burst
                    next_tick = wall + tick_s
                if on_tick is not None:
                    on_tick(autopilot)
        hub.flush()
