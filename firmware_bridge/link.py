"""`MavlinkLink`: the companion computer's MAVLink link to one autopilot.

Threads: one receive thread owns every read of the port (and reopens it after a failure), one
timer thread sends the 1 Hz HEARTBEAT, watches for link loss and streams PX4 setpoints, one
event thread calls the caller's `on_event`. Every send goes through `_send` under one lock.

Safety rules live here, not in callers: a setpoint is sent only in the flavour's guided mode,
armed, with the autopilot heard within `SafetyLimits.link_timeout_s`, inside the geofence and
within the step limit. (PX4's OFFBOARD stream is the one exception, and only ever a hold at the
vehicle's own estimate: disarmed in OFFBOARD, and outside it while priming our OFFBOARD request
or standing by for the pilot's; PX4 flies no setpoint there, it only needs the stream; see
safety.stream_setpoint.) Once the mode leaves the guided mode while the bridge is engaged,
`pilot_override` latches: the bridge never switches the mode back (ArduPilot issue 1068), and
refuses setpoints and mode changes until the pilot has put the mode back and the caller starts a
new session with `begin_homing()`.

Beside it: commands.py (COMMAND_LONG and its ack), streams.py (the telemetry requests),
safety.py (the setpoint rules) and ownership.py (whose mode change it was), each pure or
self-contained; this module holds the state and the threads.
"""

from __future__ import annotations

import itertools
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, NoReturn

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from homing.firmware_bridge.clock import LinkClock
from homing.firmware_bridge.codec import (
    position_target_message,
    signing_timestamp,
    tlog_record,
)
from homing.firmware_bridge.commands import CommandChannel, ack_is_ours
from homing.firmware_bridge.flavours import Flavour, flavour_for, is_autopilot_heartbeat
from homing.firmware_bridge.ownership import (
    ModeCommand,
    begin_refusal,
    is_own_mode_change,
    latched_refusal,
    mode_change_verdict,
)
from homing.firmware_bridge.receive import CacheUpdate, Inbound, Message, TelemetryCache
from homing.firmware_bridge.safety import (
    FenceCentre,
    StreamPhase,
    hold_target,
    link_refusal,
    setpoint_refusal,
    stream_setpoint,
    target_from_step,
)
from homing.firmware_bridge.streams import REQUEST_DATA_STREAM, request_streams
from homing.firmware_bridge.transport import (
    Address,
    PeerLock,
    Port,
    TransportError,
    format_address,
    open_port,
    resolve_peer,
)
from homing.firmware_bridge.types import (
    BridgeError,
    CommandResult,
    ConnectTimeout,
    LinkConfig,
    LinkEvent,
    PositionStep,
    PositionTarget,
    SafetyLimits,
    SafetyRefusal,
    Telemetry,
    transport_kind,
)

log = logging.getLogger("homing.firmware_bridge")

HEARTBEAT_PERIOD_S = 1.0
# PX4 wants setpoints streaming before it accepts OFFBOARD; one second of them is plenty.
OFFBOARD_PRIME_S = 1.0
_SEVERITY = {entry.name.removeprefix("MAV_SEVERITY_"): value
             for value, entry in mavlink2.enums["MAV_SEVERITY"].items() if value <= 7}
EVENTS_KEPT = 50


@dataclass
class _Session:
    fence: FenceCentre
    started_t_s: float
    last_target: PositionTarget | None = None


class MavlinkLink:
    """The link to one autopilot. Create it with `MavlinkLink.connect(...)`."""

    def __init__(self, config: LinkConfig, limits: SafetyLimits,
                 on_event: Callable[[LinkEvent], None] | None,
                 clock: LinkClock | None = None) -> None:
        self.config = config
        self.limits = limits
        # the autopilot's time (clock.py): telemetry times and ages, waits for the vehicle
        self.clock = clock or LinkClock()
        self._on_event = on_event
        self._t0 = time.monotonic()
        self._send_lock = threading.Lock()
        self._state_lock = threading.RLock()        # session, override, link flags
        self._changed = threading.Condition()       # notified on every autopilot message
        self._stop = threading.Event()
        self._commands = CommandChannel(self._send, self._stop)
        self._events: queue.Queue[LinkEvent | None] = queue.Queue()
        self._recent_events: deque[LinkEvent] = deque(maxlen=EVENTS_KEPT)
        self._tlog: IO[bytes] | None = None
        self._tlog_lock = threading.Lock()
        self._inbound = Inbound(config.signing_key, config.require_signed, self._log_frame)
        self._tx = mavlink2.MAVLink(None, srcSystem=config.system_id or 1,
                                    srcComponent=config.component_id)
        if config.signing_key is not None:
            self._tx.signing.secret_key = config.signing_key
            self._tx.signing.sign_outgoing = True
            self._tx.signing.link_id = config.signing_link_id
            self._tx.signing.timestamp = signing_timestamp()
        self._transport: Port | None = None
        self._peers: PeerLock | None = None         # udpin only: the one address we answer
        self._reopen_due_t_s = 0.0
        self._reopen_requested = False
        # autopilot identity, fixed by the first autopilot heartbeat
        self._target: tuple[int, int] | None = None
        self._candidates: dict[tuple[int, int], str] = {}
        self._cache: TelemetryCache | None = None
        self.flavour: Flavour | None = None
        self._ignored = 0
        # link state
        self._link_ok = False
        self._link_losses = 0
        self._restream_pending = False
        # mode ownership and the homing session
        self._engaged = False
        self._override = False
        self._session: _Session | None = None
        self._own_mode: ModeCommand | None = None
        self._stream_target: PositionTarget | None = None
        self._priming = False
        self._standby = False       # PX4: streaming for the pilot's switch to OFFBOARD
        self._streams_requested_with = ""
        self._threads: list[threading.Thread] = []
        self._closed = False

    # ------------------------------------------------------------------ connecting

    @classmethod
    def connect(cls, config: LinkConfig, limits: SafetyLimits | None = None,
                on_event: Callable[[LinkEvent], None] | None = None,
                clock: LinkClock | None = None) -> MavlinkLink:
        """Open the port, wait for the autopilot's heartbeat, request telemetry. `clock`: the
        link clock to keep (shared with a camera whose frames it stamps; default a new one).

        Raises BridgeError when the port cannot be opened and ConnectTimeout when no autopilot
        heartbeat arrives within `config.heartbeat_timeout_s`.
        """
        link = cls(config, limits or SafetyLimits(), on_event, clock)
        try:
            link._open()
        except BaseException:
            link.close()
            raise
        return link

    def _open(self) -> None:
        cfg = self.config
        try:
            if transport_kind(cfg.url) == "udpin":
                self._peers = PeerLock(resolve_peer(cfg.peer) if cfg.peer else None)
            self._transport = open_port(cfg.url, cfg.baud, max(5.0, cfg.link_lost_after_s),
                                        self._peers)
        except TransportError as e:
            raise BridgeError(str(e.strerror or e)) from None
        if cfg.tlog_path is not None:
            path = Path(cfg.tlog_path)
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                self._tlog = path.open("ab")
            except OSError as e:
                raise BridgeError(f"cannot open tlog {path}: {e.strerror}") from None
        for name, target in (("mavlink-rx", self._receive_loop),
                             ("mavlink-timer", self._timer_loop),
                             ("mavlink-events", self._event_loop)):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        deadline = time.monotonic() + cfg.heartbeat_timeout_s
        with self._changed:
            while self._target is None and not self._stop.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ConnectTimeout(self._no_heartbeat_message())
                self._changed.wait(min(left, 0.1))
        self._request_streams()
        peer = self._peers.peer if self._peers is not None else None
        self._emit("connected", f"{self.flavour.name if self.flavour else '?'} system "
                                f"{self._target} on {cfg.url}"
                                + (f" from {format_address(peer)}" if peer else ""))

    def _no_heartbeat_message(self) -> str:
        cfg = self.config
        inb = self._inbound
        parts = [f"no autopilot heartbeat on {cfg.url} within {cfg.heartbeat_timeout_s:g} s"]
        if inb.frames == 0 and inb.bad_data == 0:
            parts.append("nothing was received (is the autopilot sending to this port?)")
        else:
            parts.append(f"received {inb.frames} MAVLink frame(s) and {inb.bad_data} bad chunk(s)")
        if self._candidates:
            seen = ", ".join(f"{s}/{c} {what}" for (s, c), what in self._candidates.items())
            parts.append(f"heartbeats from non-matching sources: {seen}")
        if inb.dropped_bad_signature:
            parts.append(f"{inb.dropped_bad_signature} dropped for a bad signature "
                         "(wrong signing key?)")
        if inb.dropped_unsigned:
            parts.append(f"{inb.dropped_unsigned} unsigned frame(s) dropped (require_signed)")
        if self._peers is not None and self._peers.ignored:
            parts.append(f"{self._peers.ignored} datagram(s) from other addresses ignored, the "
                         f"latest from {format_address(self._peers.last_ignored)} (peer "
                         f"{format_address(self._peers.peer)})")
        return "; ".join(parts)

    # ------------------------------------------------------------------ public API

    def telemetry(self) -> Telemetry:
        cache = self._require_cache()
        with self._state_lock:
            link_ok, losses = self._link_ok, self._link_losses
            override, active = self._override, self._session is not None
        inb = self._inbound
        peers = self._peers
        link_now, wall_now = self.clock.read()
        return cache.snapshot(link_now, wall_now=wall_now, link_ok=link_ok, link_losses=losses,
                              pilot_override=override, homing_active=active,
                              dropped_unsigned=inb.dropped_unsigned,
                              dropped_bad_signature=inb.dropped_bad_signature,
                              ignored_other_sources=self._ignored, bad_data=inb.bad_data,
                              ignored_other_peers=peers.ignored if peers else 0,
                              udp_peer=format_address(peers.peer) if peers else None)

    @property
    def pilot_override(self) -> bool:
        """True once the mode left the guided mode while the bridge was flying in it."""
        with self._state_lock:
            return self._override

    @property
    def events(self) -> tuple[LinkEvent, ...]:
        """The most recent link events, oldest first."""
        with self._state_lock:
            return tuple(self._recent_events)

    @property
    def guided_mode(self) -> str:
        return self._require_flavour().guided_mode

    def set_mode(self, mode: str) -> CommandResult:
        """Change the mode (DO_SET_MODE, SET_MODE when that is unsupported), confirmed from the
        heartbeat. Refused while `pilot_override` is latched."""
        flavour = self._require_flavour()
        cache = self._require_cache()
        param1, param2, param3 = flavour.mode_params(cache.mav_type, mode)
        with self._state_lock:
            if self._override:
                self._refuse("set_mode", latched_refusal(flavour.guided_mode, mode))
            self._own_mode = ModeCommand(mode, time.monotonic())
        if mode == flavour.guided_mode and flavour.streams_setpoints:
            self._prime_setpoint_stream()
        result = self._command_long(mavlink2.MAV_CMD_DO_SET_MODE, param1, param2, param3)
        if result.result_name == "UNSUPPORTED":
            # the legacy SET_MODE message has no ack: the heartbeat below confirms it
            assert self._target is not None
            custom = (int(param2) << 16 | int(param3) << 24 if flavour.name == "px4"
                      else int(param2))
            self._send(mavlink2.MAVLink_set_mode_message(self._target[0], int(param1), custom))
            result = CommandResult(True, "ACCEPTED", result.text)
        if result.accepted and not self._wait_for(lambda t: t.mode == mode,
                                                  self._confirm_timeout_s()):
            result = CommandResult(False, "NOT_CONFIRMED",
                                   (result.text + " " if result.text else "")
                                   + f"heartbeat still shows {self.telemetry().mode}")
        with self._state_lock:
            if result.accepted:
                if mode == flavour.guided_mode:
                    self._engaged = True
                else:
                    # we left the guided mode ourselves: the session is over, not overridden
                    self._engaged = False
                    self._session = None
                    self._stream_target = None
            self._priming = False
            self._standby = False   # our own mode command ends the stand-by
            if not result.accepted and not self._engaged:
                self._stream_target = None
        log.info("set_mode %s: %s %s", mode, result.result_name, result.text)
        return result

    def arm(self) -> CommandResult:
        """Arm (MAV_CMD_COMPONENT_ARM_DISARM), confirmed from the heartbeat."""
        return self._arm_disarm(True)

    def disarm(self) -> CommandResult:
        return self._arm_disarm(False)

    def takeoff(self, alt_m: float) -> CommandResult:
        """Take off to `alt_m` above the current position. Returns the ack; follow with
        wait_settled.

        ArduPilot: MAV_CMD_NAV_TAKEOFF, in GUIDED and armed, as ArduCopter requires. PX4 engaged
        in OFFBOARD (homing-onboard --takeoff's order: OFFBOARD, arm, takeoff): a position
        setpoint `alt_m` above the estimate, streamed like any other, so the vehicle never
        leaves OFFBOARD (`_offboard_takeoff`). PX4 otherwise (MAVSDK's order, from Hold):
        NAV_TAKEOFF, which PX4 flies in AUTO.TAKEOFF and ends in Hold; the bridge is not
        engaged then, so neither mode change is an override."""
        if not (math.isfinite(alt_m) and 0 < alt_m <= 100):
            raise ValueError(f"takeoff alt_m must be in (0, 100], got {alt_m!r}")
        flavour = self._require_flavour()
        t = self.telemetry()
        if not t.armed:
            self._refuse("takeoff", SafetyRefusal("vehicle is disarmed", "disarmed"))
        if flavour.streams_setpoints:
            with self._state_lock:
                if self._override:
                    self._refuse("takeoff", latched_refusal(flavour.guided_mode))
                in_offboard = self._engaged and t.mode == flavour.guided_mode
            if in_offboard:
                return self._offboard_takeoff(float(alt_m))
        altitude = float(alt_m)
        if flavour.name == "px4":
            cache = self._require_cache()
            if cache.global_alt_m is None:
                self._refuse("takeoff", SafetyRefusal("PX4 takeoff needs GLOBAL_POSITION_INT "
                                                      "(AMSL altitude)", "no_position"))
            altitude = cache.global_alt_m + alt_m     # PX4 takes an AMSL altitude
        elif t.mode != flavour.guided_mode:
            self._refuse("takeoff", SafetyRefusal(
                f"mode is {t.mode}, takeoff needs {flavour.guided_mode}", "mode"))
        nan = math.nan if flavour.name == "px4" else 0.0
        return self._command_long(mavlink2.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 0.0, nan, nan, nan,
                                  altitude)

    def begin_homing(self) -> PositionTarget:
        """Start a homing session here: the geofence is centred on the current estimate, and a
        latched pilot override is cleared, provided the pilot has put the vehicle back in the
        guided mode. Returns the start pose."""
        flavour = self._require_flavour()
        t = self.telemetry()
        refusal = begin_refusal(link_refusal(t, flavour.guided_mode, self.limits),
                                t.pilot_override)
        if refusal is not None:
            self._refuse("begin_homing", refusal)
        start = hold_target(t)
        with self._state_lock:
            self._session = _Session(FenceCentre(start.north_m, start.east_m, start.down_m),
                                     time.monotonic())
            self._engaged = True
            self._standby = False
            if flavour.streams_setpoints and self._stream_target is None:
                # PX4 leaves OFFBOARD a second after the last setpoint: hold here until the
                # first step (after an override the stream was stopped)
                self._stream_target = start
            if self._override:
                log.info("new homing session: pilot override cleared")
            self._override = False
        log.info("homing session started at N %.2f E %.2f D %.2f", start.north_m,
                 start.east_m, start.down_m)
        return start

    def end_homing(self) -> None:
        """End the session (and a stand-by): later mode changes are not pilot overrides."""
        with self._state_lock:
            self._session = None
            self._engaged = False
            self._standby = False
            self._stream_target = None

    def stand_by(self) -> PositionTarget | None:
        """PX4: let the pilot switch to OFFBOARD, also after an override. Returns the first
        hold target (None on a flavour whose guided mode needs no stream: ArduPilot's GUIDED
        can be selected at any time).

        The bridge never enters OFFBOARD by itself after a pilot override (set_mode is refused
        while the latch is closed), and PX4 refuses the pilot's own switch to OFFBOARD unless
        setpoints are streaming (armed: the mode's requirement, offboardCheck.cpp). So this
        streams, and commands no mode: outside OFFBOARD a hold at the current estimate, renewed
        at every tick (PX4 flies no setpoint outside OFFBOARD; it is only the proof of life);
        once the heartbeat shows the pilot's OFFBOARD, a hold where it was. Nothing else is
        sent until begin_homing() (which clears the latch, the mode being OFFBOARD); steps are
        refused until then. It ends with begin_homing(), end_homing(), our own set_mode, or the
        first tick whose link or position rules fail (stale link, no position)."""
        flavour = self._require_flavour()
        if not flavour.streams_setpoints:
            return None
        with self._state_lock:
            if self._closed:
                self._refuse("stand_by", SafetyRefusal("the link is closed", "closed"))
            if self._engaged:
                return self._stream_target
            t = self.telemetry()
            target = self._hold_or_refuse(
                "stand_by", t, link_refusal(t, t.mode, self.limits, require_armed=False))
            self._stream_target = target
            self._standby = True
        log.info("standing by for the pilot's OFFBOARD: holding at N %.2f E %.2f D %.2f",
                 target.north_m, target.east_m, target.down_m)
        return target

    def goto(self, target: PositionTarget) -> None:
        """SET_POSITION_TARGET_LOCAL_NED (absolute LOCAL_NED, type_mask 2552) after every safety
        rule; raises SafetyRefusal(reason) otherwise. Starts a session if none is active."""
        self._setpoint("goto", target)

    def step(self, step: PositionStep) -> PositionTarget:
        """goto() the target `step` away from the current estimate; returns that target."""
        try:
            target = target_from_step(self.telemetry(), step)
        except SafetyRefusal as refusal:
            self._refuse("step", refusal)
        self._setpoint("step", target)
        return target

    def set_yaw(self, yaw_rad: float) -> PositionTarget:
        """Turn to an absolute yaw where the vehicle is: at the session's last target when the
        vehicle is within the step limit of it (no creeping), else at the current estimate."""
        t = self.telemetry()
        here = hold_target(t) if t.position_known and t.yaw_rad is not None else None
        with self._state_lock:
            last = self._session.last_target if self._session is not None else None
        base = last
        if last is None or here is None or math.dist(
                (here.north_m, here.east_m, here.down_m),
                (last.north_m, last.east_m, last.down_m)) > self.limits.max_step_m:
            base = here
        if base is None:
            self._refuse("set_yaw", SafetyRefusal("no position estimate", "no_position"))
        assert base is not None
        target = PositionTarget(base.north_m, base.east_m, base.down_m, float(yaw_rad))
        self._setpoint("set_yaw", target)
        return target

    def hold(self) -> PositionTarget:
        """Hold at the current estimate and yaw (mode, armed and link rules apply; no
        geofence: holding is the safe action)."""
        try:
            target = hold_target(self.telemetry())
        except SafetyRefusal as refusal:
            self._refuse("hold", refusal)
        self._setpoint("hold", target, check_target=False)
        return target

    def wait_settled(self, target: PositionTarget, tol_m: float, timeout_s: float, *,
                     max_speed_m_s: float = 0.2, yaw_tol_rad: float | None = None) -> bool:
        """Wait until fresh LOCAL_POSITION_NED telemetry puts the vehicle within `tol_m` (3-D)
        of `target`, slower than `max_speed_m_s` and, if given, within `yaw_tol_rad` of its yaw.
        False on timeout, pilot override or a stale position. Acks prove nothing: ArduCopter
        drops setpoints silently outside GUIDED."""

        def settled(t: Telemetry) -> bool:
            if not t.position_known or t.position_age_s > self.limits.link_timeout_s:
                return False
            assert t.north_m is not None and t.east_m is not None and t.down_m is not None
            error = math.dist((t.north_m, t.east_m, t.down_m),
                              (target.north_m, target.east_m, target.down_m))
            speed = math.hypot(t.north_m_s or 0.0, t.east_m_s or 0.0, t.down_m_s or 0.0)
            if error > tol_m or speed > max_speed_m_s:
                return False
            if yaw_tol_rad is not None:
                if t.yaw_rad is None:
                    return False
                return abs(math.remainder(t.yaw_rad - target.yaw_rad, math.tau)) <= yaw_tol_rad
            return True

        return self._wait_for(settled, timeout_s, give_up=lambda: self.pilot_override)

    def status_text(self, text: str, severity: int | str = "INFO") -> None:
        """STATUSTEXT to the GCS (split into 50-character chunks, MAVLink 2 style)."""
        level = _SEVERITY.get(severity.upper()) if isinstance(severity, str) else severity
        if level is None or not 0 <= int(level) <= 7:
            raise ValueError(f"severity must be 0..7 or one of {sorted(_SEVERITY)}, "
                             f"got {severity!r}")
        raw = text.encode("ascii", errors="replace")
        chunks = [raw[i:i + 50] for i in range(0, max(len(raw), 1), 50)]
        text_id = next(_TEXT_IDS) if len(chunks) > 1 else 0
        for seq, chunk in enumerate(chunks):
            self._send(mavlink2.MAVLink_statustext_message(int(level), chunk, text_id, seq))

    def named_value_float(self, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT (name at most 10 ASCII characters), e.g. for a GCS graph."""
        raw = name.encode("ascii", errors="strict") if name.isascii() else b""
        if not 0 < len(raw) <= 10:
            raise ValueError(f"named_value_float name must be 1..10 ASCII characters, "
                             f"got {name!r}")
        self._send(mavlink2.MAVLink_named_value_float_message(self._boot_ms(), raw,
                                                              float(value)))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self._state_lock:
            self._link_ok = False
        self._stop.set()
        self._events.put(None)
        with self._changed:
            self._changed.notify_all()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=2.0)
        with self._send_lock:
            if self._transport is not None:
                self._transport.close()
        with self._tlog_lock:
            if self._tlog is not None:
                self._tlog.close()
                self._tlog = None

    def __enter__(self) -> MavlinkLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ setpoints

    def _setpoint(self, what: str, target: PositionTarget, check_target: bool = True) -> None:
        flavour = self._require_flavour()
        with self._state_lock:
            if self._closed:
                self._refuse(what, SafetyRefusal("the link is closed", "closed"))
            if self._override:
                self._refuse(what, latched_refusal(flavour.guided_mode))
            t = self.telemetry()
            refusal = link_refusal(t, flavour.guided_mode, self.limits)
            if refusal is None and self._session is None:
                start = hold_target(t)
                self._session = _Session(FenceCentre(start.north_m, start.east_m,
                                                     start.down_m), time.monotonic())
                self._engaged = True
                self._standby = False
                log.info("homing session started at N %.2f E %.2f D %.2f (first setpoint)",
                         start.north_m, start.east_m, start.down_m)
            if refusal is None and check_target:
                assert self._session is not None
                refusal = setpoint_refusal(t, target, flavour.guided_mode, self.limits,
                                           self._session.fence)
            if refusal is not None:
                self._refuse(what, refusal)
            assert self._session is not None
            self._session.last_target = target
            if flavour.streams_setpoints:
                self._stream_target = target
        self._send_setpoint(target)
        log.debug("%s N %.3f E %.3f D %.3f yaw %.3f", what, target.north_m, target.east_m,
                  target.down_m, target.yaw_rad)

    def _send_setpoint(self, target: PositionTarget) -> None:
        assert self._target is not None
        self._send(position_target_message(self._boot_ms(), self._target[0], self._target[1],
                                           target))

    def _refuse(self, what: str, refusal: SafetyRefusal) -> NoReturn:
        log.warning("refused %s: %s [%s]", what, refusal.reason, refusal.code)
        raise refusal

    def _offboard_takeoff(self, alt_m: float) -> CommandResult:
        """PX4, engaged in OFFBOARD and armed: take off with a position setpoint `alt_m` above
        the current estimate (same north, east and yaw).

        Why not NAV_TAKEOFF: PX4 flies it as a mode change to AUTO.TAKEOFF (Commander.cpp
        VEHICLE_CMD_NAV_TAKEOFF), and when the takeoff is done Commander changes the mode again,
        to Hold (AUTO.LOITER; COM_TAKEOFF_ACT 0, "Transition main state to loiter or
        auto-mission after takeoff is completed"). On the link that second change looks exactly
        like a pilot switching to Hold, so a bridge that counted it as its own could not honour
        a pilot's Hold during the climb, and it would have to switch back to OFFBOARD by itself.
        In OFFBOARD, armed on the ground, a position setpoint above the vehicle is a takeoff
        (mc_pos_control MulticopterPositionControl.cpp: want_takeoff when the offboard
        setpoint's z is above the estimate; PX4's MAVROS offboard example takes off this way),
        and the mode stays OFFBOARD, so every mode change during the climb is the pilot's.

        The mode, armed, link and position rules apply; step length and geofence do not (no
        session yet: the fence is centred where homing begins, after the climb). Refused while a
        session is active."""
        flavour = self._require_flavour()
        with self._state_lock:
            t = self.telemetry()
            refusal = link_refusal(t, flavour.guided_mode, self.limits)
            if refusal is None and self._session is not None:
                refusal = SafetyRefusal("a homing session is active; take off before it "
                                        "begins", "session_active")
            here = self._hold_or_refuse("takeoff", t, refusal)
            target = PositionTarget(here.north_m, here.east_m, here.down_m - alt_m,
                                    here.yaw_rad)
            self._stream_target = target
        self._send_setpoint(target)
        log.info("takeoff in OFFBOARD: setpoint D %.2f (%.2f m above the estimate)",
                 target.down_m, alt_m)
        return CommandResult(True, "ACCEPTED", f"OFFBOARD setpoint {alt_m:g} m above")

    def _hold_or_refuse(self, what: str, t: Telemetry, refusal: SafetyRefusal | None
                        ) -> PositionTarget:
        """A hold at `t`'s estimate, unless `refusal` (or the lack of a pose) refuses `what`."""
        if refusal is not None:
            self._refuse(what, refusal)
        try:
            return hold_target(t)
        except SafetyRefusal as no_pose:
            self._refuse(what, no_pose)

    def _prime_setpoint_stream(self) -> None:
        """PX4: stream a hold setpoint for a second before asking for OFFBOARD."""
        t = self.telemetry()
        refusal = link_refusal(t, t.mode, self.limits, require_armed=False)
        if refusal is not None:
            self._refuse("set_mode", refusal)
        with self._state_lock:
            self._stream_target = hold_target(t)
            self._priming = True
        time.sleep(OFFBOARD_PRIME_S)

    def _stream_tick(self) -> None:
        """PX4: resend the last setpoint while engaged in OFFBOARD (or priming for it, or
        standing by for the pilot's switch to it); holds as safety.stream_setpoint says."""
        flavour = self.flavour
        if flavour is None or not flavour.streams_setpoints:
            return
        with self._state_lock:
            target = self._stream_target
            phase: StreamPhase = ("priming" if self._priming else "engaged" if self._engaged
                                  else "standby")
            if target is None or (phase == "standby" and not self._standby) or (
                    self._override and not self._standby):
                return
            t = self.telemetry()
            sent = stream_setpoint(t, target, flavour.guided_mode, self.limits, phase)
            if isinstance(sent, SafetyRefusal):
                log.warning("setpoint stream stopped: %s [%s]", sent.reason, sent.code)
                self._stream_target = None
                self._standby = False
                return
            self._stream_target = sent
        self._send_setpoint(sent)

    # ------------------------------------------------------------------ commands

    def _confirm_timeout_s(self) -> float:
        # heartbeats come at 1 Hz: allow two of them, or the command timeout if longer
        return max(2.5, 2 * self.config.command_timeout_s)

    def _arm_disarm(self, arm: bool) -> CommandResult:
        result = self._command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)
        if result.accepted and not self._wait_for(lambda t: t.armed == arm,
                                                  self._confirm_timeout_s()):
            result = CommandResult(False, "NOT_CONFIRMED",
                                   (result.text + " " if result.text else "")
                                   + f"heartbeat still shows armed={not arm}")
        log.info("%s: %s %s", "arm" if arm else "disarm", result.result_name, result.text)
        return result

    def _command_long(self, command: int, *params: float, timeout_s: float | None = None,
                      retries: int | None = None) -> CommandResult:
        """COMMAND_LONG to the autopilot (commands.py), with the configured timeout and
        retries unless given."""
        if self._target is None:
            raise BridgeError("not connected to an autopilot")
        return self._commands.command_long(
            self._target, command, *params,
            timeout_s=self.config.command_timeout_s if timeout_s is None else timeout_s,
            attempts=self.config.command_retries if retries is None else retries)

    def _wait_for(self, condition: Callable[[Telemetry], bool], timeout_s: float,
                  give_up: Callable[[], bool] = lambda: False) -> bool:
        """Until `condition(telemetry)` holds (True), or timeout, close or `give_up()`. The
        timeout is on the link clock, and never longer than on the wall."""
        link_t0, wall_t0 = self.clock.read()
        while not self._stop.is_set() and not give_up():
            if condition(self.telemetry()):
                return True
            link_now, wall_now = self.clock.read()
            left = timeout_s - max(link_now - link_t0, wall_now - wall_t0)
            if left <= 0:
                return False
            with self._changed:
                self._changed.wait(min(left, 0.1))
        return False

    def _request_streams(self) -> None:
        """The telemetry requests (streams.py); an event when the fallback was needed."""
        assert self._target is not None
        self._streams_requested_with = request_streams(
            self._target, self.config.telemetry_rates_hz, self._command_long, self._send)
        if self._streams_requested_with == REQUEST_DATA_STREAM:
            self._emit("stream_fallback", "SET_MESSAGE_INTERVAL not answered; used "
                                          "REQUEST_DATA_STREAM")

    @property
    def streams_requested_with(self) -> str:
        """SET_MESSAGE_INTERVAL or REQUEST_DATA_STREAM (the fallback)."""
        return self._streams_requested_with

    def _restream_async(self) -> None:
        with self._state_lock:
            if self._restream_pending or self._stop.is_set():
                return
            self._restream_pending = True

        def work() -> None:
            try:
                self._request_streams()
            except Exception as e:  # a failed re-request must not kill anything; log it
                log.warning("telemetry re-request failed: %s", e)
            finally:
                with self._state_lock:
                    self._restream_pending = False

        threading.Thread(target=work, name="mavlink-restream", daemon=True).start()

    # ------------------------------------------------------------------ sending

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000)

    def _send(self, msg: Message) -> None:
        with self._send_lock:
            transport = self._transport
            # nothing leaves once close() has begun: its joins take a while, and a thread that
            # is still running (a late frame's telemetry re-request) must not speak for us
            if transport is None or transport.closed or self._stop.is_set():
                return
            if self._tx.signing.sign_outgoing:
                self._tx.signing.timestamp = max(self._tx.signing.timestamp,
                                                 signing_timestamp(),
                                                 self._inbound.max_peer_timestamp)
            buf = msg.pack(self._tx)
            self._tx.seq = (self._tx.seq + 1) % 256
            try:
                transport.write(buf)
            except TransportError as e:
                self._reopen_requested = True
                log.warning("send failed: %s", e)
                return
        self._log_frame(buf)

    def _heartbeat(self) -> None:
        self._send(mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink2.MAV_STATE_ACTIVE, 3))

    def _log_frame(self, buf: bytes) -> None:
        if self._tlog is None:
            return
        with self._tlog_lock:
            if self._tlog is not None:
                self._tlog.write(tlog_record(buf, time.time()))
                self._tlog.flush()

    # ------------------------------------------------------------------ threads

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            transport = self._transport
            if transport is None or transport.closed or self._reopen_requested:
                self._reopen()
                continue
            try:
                chunk = transport.recv(0.05)
            except TransportError as e:
                self._transport_failed(str(e))
                continue
            if chunk.data:
                try:
                    self._ingest(chunk.data, time.monotonic(), transport.datagram,
                                 chunk.new_peer)
                except Exception:  # a bug in a handler must not stop the link; it is logged
                    log.exception("receive path failed on %d bytes", len(chunk.data))

    def _transport_failed(self, why: str) -> None:
        log.warning("link %s failed: %s", self.config.url, why)
        self._emit("transport_error", why)
        with self._send_lock:
            if self._transport is not None:
                self._transport.close()
        self._mark_lost(why)
        self._reopen_due_t_s = time.monotonic() + self.config.reconnect_interval_s

    def _reopen(self) -> None:
        now = time.monotonic()
        if now < self._reopen_due_t_s:
            self._stop.wait(min(0.05, self._reopen_due_t_s - now))
            return
        self._reopen_requested = False
        with self._send_lock:
            if self._transport is not None:
                self._transport.close()
            try:
                self._transport = open_port(self.config.url, self.config.baud,
                                            max(5.0, self.config.link_lost_after_s),
                                            self._peers)
            except TransportError as e:
                self._reopen_due_t_s = now + self.config.reconnect_interval_s
                log.debug("reopen %s failed: %s", self.config.url, e)
                return
        self._emit("reopened", self.config.url)

    def _ingest(self, data: bytes, now: float, datagram: bool = False,
                new_peer: Address | None = None) -> None:
        """The frames of `data`. `new_peer`: a udpin datagram from an address the endpoint is
        not locked to, while its lock is open. The autopilot's heartbeat in it locks the
        endpoint there; before that heartbeat nothing in it is taken from the autopilot (before
        the autopilot is known, other heartbeats are noted for the connect error), and a
        datagram without one is counted as from another peer."""
        for msg in self._inbound.feed(data, self._tx.signing.timestamp, datagram):
            if new_peer is not None:
                if self._locks_peer(msg):
                    self._lock_peer(new_peer)
                    new_peer = None
                elif self._target is not None:
                    continue
            self._handle(msg, now)
        if new_peer is not None and self._target is not None and self._peers is not None:
            self._peers.ignore(new_peer)

    def _locks_peer(self, msg: Message) -> bool:
        """Whether `msg` is the heartbeat that (re)locks a udpin endpoint to its sender: the
        first autopilot heartbeat, or, after a link loss, the known autopilot's."""
        if msg.get_type() != "HEARTBEAT":
            return False
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if self._target is None:
            return self._is_wanted_autopilot(msg, source)
        return source == self._target

    def _lock_peer(self, address: Address) -> None:
        assert self._peers is not None
        previous = self._peers.lock(address)
        if previous is None:
            log.info("%s answers %s only", self.config.url, format_address(address))
            return
        self._emit("peer_changed", f"the autopilot is now heard from {format_address(address)}"
                                   f", was {format_address(previous)}")

    def _handle(self, msg: Message, now: float) -> None:
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if self._target is None:
            self._maybe_lock_on(msg, source)
            if self._target is None:
                return
        if source != self._target:
            self._ignored += 1
            return
        assert self._cache is not None
        if msg.get_type() == "HEARTBEAT":
            flavour = flavour_for(int(msg.autopilot))
            if flavour is not self._cache.flavour:
                self._cache.flavour = self.flavour = flavour
        boot_ms = getattr(msg, "time_boot_ms", None)
        if isinstance(boot_ms, int):
            self.clock.observe(boot_ms, now)
        update = self._cache.update(msg, self.clock.at_wall(now), wall_s=now)
        self._react(update, now)
        with self._changed:
            self._changed.notify_all()

    def _is_wanted_autopilot(self, msg: Message, source: tuple[int, int]) -> bool:
        """A HEARTBEAT from a flight controller that the configured target (if any) allows."""
        cfg = self.config
        wanted = ((cfg.target_system is None or cfg.target_system == source[0])
                  and (cfg.target_component is None or cfg.target_component == source[1]))
        return wanted and is_autopilot_heartbeat(int(msg.type), int(msg.autopilot), source[1])

    def _maybe_lock_on(self, msg: Message, source: tuple[int, int]) -> None:
        if msg.get_type() != "HEARTBEAT":
            return
        cfg = self.config
        if not self._is_wanted_autopilot(msg, source):
            self._candidates[source] = f"type {msg.type} autopilot {msg.autopilot}"
            return
        self.flavour = flavour_for(int(msg.autopilot))
        self._cache = TelemetryCache(self.flavour, source[0], source[1])
        with self._send_lock:
            self._tx.srcSystem = cfg.system_id or source[0]
        with self._state_lock:
            self._link_ok = True
        self._target = source
        log.info("autopilot %s system %d component %d on %s", self.flavour.name, source[0],
                 source[1], cfg.url)
        self._heartbeat()   # let it know us at once, with the right system id

    def _react(self, update: CacheUpdate, now: float) -> None:
        restored = False
        with self._state_lock:
            # close() marks the link down: a frame read while it closes restores nothing
            if not self._link_ok and not self._stop.is_set():
                self._link_ok = True
                restored = True
                if self._peers is not None:
                    self._peers.hold()      # heard from the locked peer: closed again
            if update.text is not None:
                self._commands.offer_text(update.text.text)
            if update.mode_change is not None:
                self._mode_changed(*update.mode_change, now)
        if update.ack is not None and ack_is_ours(update.ack, self._tx.srcSystem,
                                                  self._tx.srcComponent):
            self._commands.offer_ack(update.ack)
        if update.text is not None:
            log.info("autopilot: %s", update.text.text)
        if restored:
            self._emit("link_restored", f"heard system {self._target} again")
            self._restream_async()
        if update.rebooted:
            with self._state_lock:
                # the fence centre referred to the old EKF origin
                self._session = None
                self._stream_target = None
            self._emit("autopilot_rebooted", "time_boot_ms went back")
            self._restream_async()

    def _mode_changed(self, old: str, new: str, now: float) -> None:
        """Called with the state lock held, on every heartbeat that shows a new mode."""
        flavour = self._require_flavour()
        verdict = mode_change_verdict(new, flavour.guided_mode, self._engaged, self._own_mode,
                                      now)
        own = is_own_mode_change(new, self._own_mode, now)
        log.info("mode %s -> %s%s", old, new, " (commanded by us)" if own else "")
        if verdict == "unaffected":
            return
        if verdict == "own_exit":
            self._engaged = False
            self._session = None
            self._stream_target = None
            return
        self._override = True
        self._engaged = False
        self._standby = False
        self._stream_target = None
        log.warning("pilot override: mode changed %s -> %s; no more setpoints until the pilot "
                    "returns to %s and a new homing session begins", old, new,
                    flavour.guided_mode)
        self._emit("pilot_override", f"{old} -> {new}")

    def _mark_lost(self, why: str) -> None:
        with self._state_lock:
            if not self._link_ok:
                return
            self._link_ok = False
            self._link_losses += 1
            if self._peers is not None:
                # the autopilot may come back from another address (a restarted UDP bridge)
                self._peers.release()
        self._emit("link_lost", why)

    def _timer_loop(self) -> None:
        next_heartbeat = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_heartbeat:
                self._heartbeat()
                next_heartbeat = max(next_heartbeat + HEARTBEAT_PERIOD_S, now)
            self._watchdog(now)
            self._stream_tick()
            streaming = self._stream_target is not None
            period = 1.0 / self.config.setpoint_stream_hz if streaming else 0.1
            self._stop.wait(max(0.0, min(period, next_heartbeat - time.monotonic())))

    def _watchdog(self, now: float) -> None:
        cache = self._cache
        if cache is None:
            return
        heard = cache.snapshot(self.clock.at_wall(now), wall_now=now, link_ok=True,
                               link_losses=0, pilot_override=False,
                               homing_active=False).heard_age_s
        if heard > self.config.link_lost_after_s and self._link_ok:
            self._mark_lost(f"nothing heard from the autopilot for {heard:.1f} s")
            transport = self._transport
            if transport is not None and transport.reopenable:
                self._reopen_requested = True

    def _emit(self, kind: str, detail: str = "") -> None:
        event = LinkEvent(kind, time.monotonic(), detail)
        with self._state_lock:
            self._recent_events.append(event)
        log.log(logging.WARNING if kind in ("link_lost", "transport_error", "pilot_override")
                else logging.INFO, "link event %s: %s", kind, detail)
        self._events.put(event)

    def _event_loop(self) -> None:
        while True:
            event = self._events.get()
            if event is None:
                return
            if self._on_event is not None:
                try:
                    self._on_event(event)
                except Exception:  # the caller's callback must not take the link down
                    log.exception("on_event callback failed on %s", event.kind)

    # ------------------------------------------------------------------ helpers

    def _require_cache(self) -> TelemetryCache:
        if self._cache is None:
            raise BridgeError("not connected to an autopilot")
        return self._cache

    def _require_flavour(self) -> Flavour:
        if self.flavour is None:
            raise BridgeError("not connected to an autopilot")
        return self.flavour


_TEXT_IDS = itertools.cycle(range(1, 256))   # STATUSTEXT.id is a uint16; 0 = not chunked
