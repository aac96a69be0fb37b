"""Values that cross the bridge's boundary: configuration, telemetry snapshots, targets, results.

Units are in field names; positions are local NED metres from the EKF origin; yaw is MAVLink's
NED yaw in radians (0 north, clockwise positive); times `*_t_s` are `time.monotonic()` seconds.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Final

MAV_COMP_ID_ONBOARD_COMPUTER: Final = 191

# What the bridge asks the autopilot to stream (message name -> Hz). ATTITUDE carries the yaw,
# LOCAL_POSITION_NED the position the setpoints are computed from; both want > 5 Hz so that a
# 0.25 m step (about 1.5 s) is seen settling. HOME_POSITION and GPS_GLOBAL_ORIGIN are slow.
DEFAULT_TELEMETRY_RATES_HZ: Final[tuple[tuple[str, float], ...]] = (
    ("ATTITUDE", 20.0),
    ("LOCAL_POSITION_NED", 20.0),
    ("GLOBAL_POSITION_INT", 5.0),
    ("SYS_STATUS", 2.0),
    ("HOME_POSITION", 0.5),
    ("GPS_GLOBAL_ORIGIN", 0.5),
)


class BridgeError(RuntimeError):
    """The link cannot do what was asked (no autopilot, closed link, bad configuration)."""


class ConnectTimeout(BridgeError):
    """No autopilot heartbeat within `LinkConfig.heartbeat_timeout_s`; the message says what
    was heard instead."""


class SafetyRefusal(BridgeError):
    """The bridge refused to send a command because a safety rule forbids it.

    `reason` is a sentence for people and logs; `code` is a stable key for programs
    (mode, disarmed, stale_link, no_position, stale_position, not_finite, step_too_long,
    geofence_distance, geofence_altitude, pilot_override, closed).
    """

    def __init__(self, reason: str, code: str = "refused") -> None:
        super().__init__(reason)
        self.reason = reason
        self.code = code


def _require(ok: bool, name: str, value: object, what: str) -> None:
    if not ok:
        raise ValueError(f"{name} must be {what}, got {value!r}")


def transport_kind(url: str) -> str:
    """udpin, udpout, tcp, tcpin, serial, or the URL's scheme for anything else pymavlink opens."""
    scheme, sep, _ = url.partition(":")
    if scheme == "udp":
        return "udpin"
    if sep and scheme in ("udpin", "udpout", "udpbcast", "tcp", "tcpin", "uds", "unix", "mcast",
                          "ws", "wss", "wsserver"):
        return scheme
    return "serial"


def parse_host_port(text: str, *, any_port: bool = False) -> tuple[str, int]:
    """'HOST:PORT' (an IPv4 address or a host name) -> (host, port); ValueError saying what is
    wrong with it. Port 0 (any free port) only with `any_port` (a port to bind)."""
    host, sep, port = text.rpartition(":")
    low = 0 if any_port else 1
    if not sep or not host.strip() or not port.isdigit() or not low <= int(port) <= 65535:
        raise ValueError(f"expected HOST:PORT with a port in {low}..65535, got {text!r}")
    return host.strip(), int(port)


@dataclass(frozen=True)
class LinkConfig:
    """How to reach the autopilot.

    `url` is any pymavlink connection string: `udpin:HOST:PORT` (listen), `udpout:HOST:PORT`
    (send first), `udp:` (= udpin), `tcp:HOST:PORT`, `tcpin:HOST:PORT`, or a serial device
    `/dev/ttyAMA0,921600` (device, baud; `baud` is used when the URL has none).
    `system_id=None` uses the autopilot's system id, as a companion computer should.
    `target_system`/`target_component` pin the autopilot when several share the link
    (default: the first autopilot heartbeat heard).
    `peer` ("HOST:PORT", udpin only): the one address a listening UDP endpoint hears and
    answers; without it the endpoint locks to the address of the autopilot's first heartbeat
    (docs/bridge.md, "UDP peer lock").
    """

    url: str
    heartbeat_timeout_s: float = 10.0
    signing_key: bytes | None = None
    require_signed: bool = False
    tlog_path: str | None = None
    system_id: int | None = None
    component_id: int = MAV_COMP_ID_ONBOARD_COMPUTER
    target_system: int | None = None
    target_component: int | None = None
    baud: int = 115200
    command_timeout_s: float = 1.0
    command_retries: int = 3
    link_lost_after_s: float = 3.0
    reconnect_interval_s: float = 1.0
    telemetry_rates_hz: tuple[tuple[str, float], ...] = DEFAULT_TELEMETRY_RATES_HZ
    signing_link_id: int = 0
    setpoint_stream_hz: float = 10.0
    peer: str | None = None

    def __post_init__(self) -> None:
        _require(isinstance(self.url, str) and self.url.strip() != "", "LinkConfig.url",
                 self.url, "a pymavlink connection string")
        for name in ("heartbeat_timeout_s", "command_timeout_s", "link_lost_after_s",
                     "reconnect_interval_s", "setpoint_stream_hz"):
            v = getattr(self, name)
            _require(isinstance(v, int | float) and math.isfinite(v) and v > 0,
                     f"LinkConfig.{name}", v, "a positive number")
        _require(self.setpoint_stream_hz >= 2.0, "LinkConfig.setpoint_stream_hz",
                 self.setpoint_stream_hz, ">= 2 (PX4 leaves OFFBOARD below 2 Hz)")
        _require(isinstance(self.command_retries, int) and self.command_retries >= 1,
                 "LinkConfig.command_retries", self.command_retries, "an integer >= 1")
        for name, lo, hi in (("system_id", 1, 255), ("component_id", 1, 255),
                             ("target_system", 1, 255), ("target_component", 1, 255),
                             ("signing_link_id", 0, 255)):
            v = getattr(self, name)
            if v is None and name in ("system_id", "target_system", "target_component"):
                continue
            _require(isinstance(v, int) and lo <= v <= hi, f"LinkConfig.{name}", v,
                     f"an integer in [{lo}, {hi}]")
        if self.signing_key is not None:
            _require(isinstance(self.signing_key, bytes) and len(self.signing_key) == 32,
                     "LinkConfig.signing_key", "<redacted>", "32 bytes")
        _require(not (self.require_signed and self.signing_key is None),
                 "LinkConfig.require_signed", self.require_signed,
                 "False when there is no signing_key")
        if self.peer is not None:
            _require(isinstance(self.peer, str), "LinkConfig.peer", self.peer, "'HOST:PORT'")
            try:
                parse_host_port(self.peer)
            except ValueError as e:
                raise ValueError(f"LinkConfig.peer: {e}") from None
            _require(transport_kind(self.url) == "udpin", "LinkConfig.peer", self.peer,
                     f"None for {self.url!r} (a peer is set only for a udpin:/udp: listening "
                     "endpoint)")
        for item in self.telemetry_rates_hz:
            ok = (isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str)
                  and isinstance(item[1], int | float) and math.isfinite(item[1])
                  and item[1] > 0)
            _require(ok, "LinkConfig.telemetry_rates_hz", item, "(message name, Hz > 0)")


@dataclass(frozen=True)
class SafetyLimits:
    """Rules the bridge enforces before it sends any setpoint.

    The geofence is centred where the current homing session began (`MavlinkLink.begin_homing`,
    or the first setpoint of a session): horizontal distance at most `max_distance_m`, the
    altitude within `max_altitude_change_m` of that start. `max_step_m` bounds the distance
    from the current estimate to a target. `link_timeout_s` is how recently the autopilot must
    have been heard (any message) for a setpoint to be sent.
    """

    max_distance_m: float = 15.0
    max_altitude_change_m: float = 2.0
    max_step_m: float = 1.0
    link_timeout_s: float = 1.5

    def __post_init__(self) -> None:
        for name in ("max_distance_m", "max_altitude_change_m", "max_step_m", "link_timeout_s"):
            v = getattr(self, name)
            _require(isinstance(v, int | float) and math.isfinite(v) and v > 0,
                     f"SafetyLimits.{name}", v, "a positive number")


@dataclass(frozen=True)
class PositionTarget:
    """An absolute LOCAL_NED position with an absolute yaw."""

    north_m: float
    east_m: float
    down_m: float
    yaw_rad: float


@dataclass(frozen=True)
class PositionStep:
    """A horizontal step relative to the current estimate, with an absolute yaw; the altitude
    stays where the vehicle is."""

    north_m: float
    east_m: float
    yaw_rad: float


@dataclass(frozen=True)
class CommandResult:
    """The autopilot's answer to a command. `result_name` is MAV_RESULT without its prefix
    (ACCEPTED, DENIED, UNSUPPORTED, ...) or TIMEOUT (no ack) or NOT_CONFIRMED (acked but the
    heartbeat never showed the change); `text` holds the STATUSTEXTs the autopilot sent while
    the command was pending (ArduPilot explains refusals there)."""

    accepted: bool
    result_name: str
    text: str = ""


@dataclass(frozen=True)
class StatusText:
    t_s: float
    severity: int
    text: str


@dataclass(frozen=True)
class LinkEvent:
    """Something the caller should know about the link: kind is one of connected,
    link_lost, link_restored, transport_error, reopened, autopilot_rebooted, pilot_override,
    stream_fallback, peer_changed (a udpin link without a fixed peer heard the autopilot from
    a new address after a link loss, and answers there now)."""

    kind: str
    t_s: float
    detail: str = ""


_EMPTY: Mapping[str, float] = MappingProxyType({})


@dataclass(frozen=True)
class Telemetry:
    """An immutable snapshot of what the bridge knows about the autopilot.

    Positions and velocities are None until LOCAL_POSITION_NED has been heard (the autopilot
    sends it only once its EKF has an origin); yaw is None until ATTITUDE (or
    GLOBAL_POSITION_INT's heading) has been heard. Ages are seconds since the matching `*_t_s`
    at the snapshot's `t_s`, inf when never heard.
    """

    t_s: float
    autopilot: str                  # 'ardupilot' | 'px4' | 'generic'
    system_id: int
    component_id: int
    mode: str                       # flavour's name, e.g. 'GUIDED', 'LOITER', 'OFFBOARD'
    custom_mode: int
    base_mode: int
    system_status: int              # MAV_STATE
    armed: bool
    north_m: float | None
    east_m: float | None
    down_m: float | None
    north_m_s: float | None
    east_m_s: float | None
    down_m_s: float | None
    yaw_rad: float | None
    origin_known: bool
    heartbeat_t_s: float | None
    position_t_s: float | None
    attitude_t_s: float | None
    heard_t_s: float | None         # any message from the autopilot
    heartbeat_age_s: float
    position_age_s: float
    attitude_age_s: float
    heard_age_s: float
    link_ok: bool
    link_losses: int
    pilot_override: bool
    homing_active: bool
    battery_voltage_v: float | None = None
    battery_remaining_pct: int | None = None
    last_heard_t_s: Mapping[str, float] = field(default_factory=lambda: _EMPTY)
    status_texts: tuple[StatusText, ...] = ()
    dropped_unsigned: int = 0
    dropped_bad_signature: int = 0
    ignored_other_sources: int = 0
    bad_data: int = 0
    ignored_other_peers: int = 0    # udpin: datagrams from an address that is not the peer
    udp_peer: str | None = None     # udpin: "HOST:PORT" the link hears and answers (None: none)
    # ATTITUDE's roll (right wing down +) and pitch (nose up +), radians; None until heard
    roll_rad: float | None = None
    pitch_rad: float | None = None
    # the last ATTITUDEs as (arrival t_s on the link clock, roll_rad, pitch_rad), oldest first
    # (about 2 s)
    attitudes: tuple[tuple[float, float, float], ...] = ()
    yaw_rate_rad_s: float | None = None   # ATTITUDE's yawspeed (body z rate), with yaw_rad

    @property
    def position_known(self) -> bool:
        return self.north_m is not None and self.east_m is not None and self.down_m is not None
