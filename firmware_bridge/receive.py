"""The receive path without the socket: bytes -> MAVLink 2 frames -> signature check -> the
telemetry cache. The receive thread feeds it; tests and the fuzz test feed it directly."""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from types import MappingProxyType

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from homing.firmware_bridge.codec import SignatureChecker, is_signed
from homing.firmware_bridge.flavours import Flavour
from homing.firmware_bridge.types import StatusText, Telemetry

log = logging.getLogger("homing.firmware_bridge")

Message = mavlink2.MAVLink_message
# A time_boot_ms that goes back by more than this means the autopilot rebooted.
REBOOT_BACKSTEP_MS = 1000
STATUS_TEXTS_KEPT = 20
ATTITUDES_KEPT = 40   # 2 s of ATTITUDE at the 20 Hz the bridge asks for


def new_parser() -> mavlink2.MAVLink:
    parser = mavlink2.MAVLink(None, srcSystem=0, srcComponent=0)
    parser.robust_parsing = True   # bad bytes become BAD_DATA messages, never exceptions
    return parser


class Inbound:
    """Frames out of a byte stream, with MAVLink 2 signatures checked.

    With a key, a frame whose signature is wrong (or replayed) is always dropped; an unsigned
    frame is dropped only with `require_signed`. Every parsed frame, kept or dropped, is passed
    to `on_frame` (the tlog).
    """

    def __init__(self, key: bytes | None = None, require_signed: bool = False,
                 on_frame: Callable[[bytes], None] | None = None) -> None:
        self._parser = new_parser()
        self._checker = SignatureChecker(key) if key is not None else None
        self._require_signed = require_signed
        self._on_frame = on_frame
        self.bad_data = 0
        self.dropped_unsigned = 0
        self.dropped_bad_signature = 0
        self.parser_resets = 0
        self.frames = 0

    @property
    def max_peer_timestamp(self) -> int:
        return self._checker.max_timestamp if self._checker is not None else 0

    def feed(self, data: bytes, our_timestamp: int = 0, datagram: bool = False) -> list[Message]:
        """The frames in `data` that pass the signature rules. With `datagram` (UDP) a frame
        never continues into the next datagram, so a partial frame left at the end is dropped:
        a garbage datagram cannot swallow the valid frames of the next one."""
        try:
            parsed = self._parser.parse_buffer(data) or []
        except Exception as e:  # pymavlink's robust mode should not raise; never die if it does
            log.warning("MAVLink parser failed (%s: %s); resetting it", type(e).__name__, e)
            self._parser = new_parser()
            self.parser_resets += 1
            return []
        if datagram and self._parser.buf_len() > 0:
            self._parser = new_parser()
            self.bad_data += 1
        kept: list[Message] = []
        for msg in parsed:
            if msg.get_type() == "BAD_DATA":
                self.bad_data += 1
                continue
            buf = bytes(msg.get_msgbuf())
            self.frames += 1
            if self._on_frame is not None:
                self._on_frame(buf)
            if self._checker is not None:
                if is_signed(buf):
                    if not self._checker.verify(buf, our_timestamp):
                        self.dropped_bad_signature += 1
                        continue
                elif self._require_signed:
                    self.dropped_unsigned += 1
                    continue
            kept.append(msg)
        return kept


@dataclass
class CacheUpdate:
    """What one message changed that the bridge must react to."""

    mode_change: tuple[str, str] | None = None      # (old, new)
    armed_change: bool | None = None
    rebooted: bool = False
    ack: Message | None = None
    text: StatusText | None = None
    position: bool = False


@dataclass
class _State:
    mav_type: int = 0
    autopilot: int = 0
    mode: str = "UNKNOWN"
    custom_mode: int = 0
    base_mode: int = 0
    system_status: int = 0
    armed: bool = False
    north_m: float | None = None
    east_m: float | None = None
    down_m: float | None = None
    north_m_s: float | None = None
    east_m_s: float | None = None
    down_m_s: float | None = None
    yaw_rad: float | None = None
    roll_rad: float | None = None
    pitch_rad: float | None = None
    # (arrival t_s on the link clock, roll, pitch) of the last ATTITUDE messages: the attitude
    # at a frame's capture time is interpolated from them (deploy/attitude.py)
    attitudes: deque[tuple[float, float, float]] = field(
        default_factory=lambda: deque(maxlen=ATTITUDES_KEPT))
    yaw_rate_rad_s: float | None = None
    origin_known: bool = False
    heartbeat_t_s: float | None = None
    position_t_s: float | None = None
    attitude_t_s: float | None = None
    heard_t_s: float | None = None
    # the same arrivals on the wall clock: an age is never less than its wall age
    walls: dict[str, float] = field(default_factory=dict)
    battery_voltage_v: float | None = None
    battery_remaining_pct: int | None = None
    global_alt_m: float | None = None
    relative_alt_m: float | None = None
    boot_ms: int | None = None
    last_heard: dict[str, float] = field(default_factory=dict)
    texts: deque[StatusText] = field(default_factory=lambda: deque(maxlen=STATUS_TEXTS_KEPT))


# the messages whose arrival has an age in the snapshot (besides "heard": any message)
_AGED = {"HEARTBEAT": "heartbeat", "LOCAL_POSITION_NED": "position", "ATTITUDE": "attitude"}


def _f(value: float) -> float:
    return float(value)


class TelemetryCache:
    """The latest state of one autopilot, updated message by message, read as snapshots."""

    def __init__(self, flavour: Flavour, system_id: int, component_id: int) -> None:
        self.flavour = flavour
        self.system_id = system_id
        self.component_id = component_id
        self._s = _State()
        self._lock = threading.Lock()

    def update(self, msg: Message, now: float, wall_s: float | None = None) -> CacheUpdate:
        """`now`: the arrival on the link clock (clock.py); `wall_s`: on the wall (default
        `now`, as when both are the wall)."""
        up = CacheUpdate()
        kind = msg.get_type()
        wall = now if wall_s is None else wall_s
        with self._lock:
            s = self._s
            s.heard_t_s = now
            s.walls["heard"] = wall
            if kind in _AGED:
                s.walls[_AGED[kind]] = wall
            s.last_heard[kind] = now
            if kind == "HEARTBEAT":
                self._heartbeat(msg, now, up)
            elif kind == "LOCAL_POSITION_NED":
                self._boot_time(int(msg.time_boot_ms), up)
                s.north_m, s.east_m, s.down_m = _f(msg.x), _f(msg.y), _f(msg.z)
                s.north_m_s, s.east_m_s, s.down_m_s = _f(msg.vx), _f(msg.vy), _f(msg.vz)
                s.position_t_s = now
                s.origin_known = True      # the autopilot sends it only with an EKF origin
                up.position = True
            elif kind == "ATTITUDE":
                self._boot_time(int(msg.time_boot_ms), up)
                s.yaw_rad = _f(msg.yaw) if math.isfinite(msg.yaw) else None
                roll, pitch = _f(msg.roll), _f(msg.pitch)
                if math.isfinite(roll) and math.isfinite(pitch):
                    s.roll_rad, s.pitch_rad = roll, pitch
                    s.attitudes.append((now, roll, pitch))
                else:
                    s.roll_rad = s.pitch_rad = None
                    s.attitudes.clear()   # never interpolate across an unknown attitude
                s.yaw_rate_rad_s = _f(msg.yawspeed) if math.isfinite(msg.yawspeed) else None
                s.attitude_t_s = now
            elif kind == "GPS_GLOBAL_ORIGIN":
                s.origin_known = True
            elif kind == "GLOBAL_POSITION_INT":
                s.global_alt_m = msg.alt / 1000.0
                s.relative_alt_m = msg.relative_alt / 1000.0
            elif kind == "SYS_STATUS":
                s.battery_voltage_v = (None if msg.voltage_battery == 0xFFFF
                                       else msg.voltage_battery / 1000.0)
                s.battery_remaining_pct = (None if msg.battery_remaining < 0
                                           else int(msg.battery_remaining))
            elif kind == "STATUSTEXT":
                up.text = StatusText(now, int(msg.severity), str(msg.text))
                s.texts.append(up.text)
            elif kind == "COMMAND_ACK":
                up.ack = msg
        return up

    def _heartbeat(self, msg: Message, now: float, up: CacheUpdate) -> None:
        s = self._s
        s.mav_type, s.autopilot = int(msg.type), int(msg.autopilot)
        s.custom_mode, s.base_mode = int(msg.custom_mode), int(msg.base_mode)
        s.system_status = int(msg.system_status)
        mode = self.flavour.mode_name(s.mav_type, s.custom_mode)
        armed = bool(s.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
        if s.heartbeat_t_s is not None and mode != s.mode:
            up.mode_change = (s.mode, mode)
        if s.heartbeat_t_s is not None and armed != s.armed:
            up.armed_change = armed
        s.mode, s.armed = mode, armed
        s.heartbeat_t_s = now

    def _boot_time(self, boot_ms: int, up: CacheUpdate) -> None:
        s = self._s
        if s.boot_ms is not None and boot_ms + REBOOT_BACKSTEP_MS < s.boot_ms:
            # the old estimate referred to an EKF origin that no longer exists
            up.rebooted = True
            s.origin_known = False
            s.north_m = s.east_m = s.down_m = None
            s.north_m_s = s.east_m_s = s.down_m_s = None
            s.position_t_s = None
        s.boot_ms = boot_ms

    @property
    def mav_type(self) -> int:
        return self._s.mav_type

    @property
    def global_alt_m(self) -> float | None:
        return self._s.global_alt_m

    @property
    def relative_alt_m(self) -> float | None:
        return self._s.relative_alt_m

    def snapshot(self, now: float, *, link_ok: bool, link_losses: int, pilot_override: bool,
                 homing_active: bool, dropped_unsigned: int = 0, dropped_bad_signature: int = 0,
                 ignored_other_sources: int = 0, bad_data: int = 0,
                 ignored_other_peers: int = 0, udp_peer: str | None = None,
                 wall_now: float | None = None) -> Telemetry:
        """The state at link time `now` (wall time `wall_now`, default `now`). Each age is the
        larger of its link age and its wall age: the autopilot's time decides, a frozen link
        is stale on the wall."""
        wall = now if wall_now is None else wall_now

        def age(t: float | None, name: str) -> float:
            if t is None:
                return math.inf
            t_wall = s.walls.get(name, t)
            return max(0.0, now - t, wall - t_wall)

        with self._lock:
            s = self._s
            return Telemetry(
                t_s=now, autopilot=self.flavour.name, system_id=self.system_id,
                component_id=self.component_id, mode=s.mode, custom_mode=s.custom_mode,
                base_mode=s.base_mode, system_status=s.system_status, armed=s.armed,
                north_m=s.north_m, east_m=s.east_m, down_m=s.down_m, north_m_s=s.north_m_s,
                east_m_s=s.east_m_s, down_m_s=s.down_m_s, yaw_rad=s.yaw_rad,
                roll_rad=s.roll_rad, pitch_rad=s.pitch_rad, attitudes=tuple(s.attitudes),
                origin_known=s.origin_known, heartbeat_t_s=s.heartbeat_t_s,
                position_t_s=s.position_t_s, attitude_t_s=s.attitude_t_s,
                heard_t_s=s.heard_t_s, heartbeat_age_s=age(s.heartbeat_t_s, "heartbeat"),
                position_age_s=age(s.position_t_s, "position"),
                attitude_age_s=age(s.attitude_t_s, "attitude"),
                heard_age_s=age(s.heard_t_s, "heard"), link_ok=link_ok, link_losses=link_losses,
                pilot_override=pilot_override, homing_active=homing_active,
                yaw_rate_rad_s=s.yaw_rate_rad_s, battery_voltage_v=s.battery_voltage_v,
                battery_remaining_pct=s.battery_remaining_pct,
                last_heard_t_s=MappingProxyType(dict(s.last_heard)),
                status_texts=tuple(s.texts), dropped_unsigned=dropped_unsigned,
                dropped_bad_signature=dropped_bad_signature,
                ignored_other_sources=ignored_other_sources, bad_data=bad_data,
                ignored_other_peers=ignored_other_peers, udp_peer=udp_peer)
