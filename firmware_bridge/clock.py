"""`LinkClock`: the autopilot's clock on this host, read from the link.

Durations that the vehicle determines (how long it takes to settle, how old a position is,
when a frame was captured relative to the telemetry) are measured on the autopilot's time, not
on this host's wall: a simulator run with `--speedup N` (ArduPilot's SITL, `homing-sitl run`)
lives N times faster than the wall, and its time_boot_ms says so. A real autopilot's clock runs
at the wall's rate, so the link clock is then the wall to within the link's latency.

    clock = LinkClock()
    clock.observe(msg.time_boot_ms, time.monotonic())   # every message carrying time_boot_ms
    link_s, wall_s = clock.read()                       # the autopilot's time now, in seconds
    t_frame = clock.at_boot(capture_boot_s)             # a stamp on the autopilot's clock

Link seconds are anchored at the host's `time.monotonic()` of the first observation (before
it, and without one, the link clock is the wall) and advance with time_boot_ms from there;
between messages they are extrapolated at the observed rate (autopilot seconds per wall
second, over the last few seconds). A time_boot_ms that goes back (a reboot) re-anchors, so
that link time never goes back.

The safety rules never get looser from this: the bridge takes a telemetry age as the larger of
its link age and its wall age, and ends a wait at the earlier of its link and wall deadlines
(receive.py, link.py). At speedup 1 both are the same, as before; a frozen link is stale on
the wall clock whatever its time_boot_ms said.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Final

from homing.firmware_bridge.receive import REBOOT_BACKSTEP_MS

REBOOT_BACKSTEP_S: Final = REBOOT_BACKSTEP_MS / 1000.0   # the cache's rule for a new boot
RATE_WINDOW_S: Final = 3.0         # wall seconds of observations the rate is taken over
MIN_RATE_SPAN_S: Final = 0.5       # a shorter span: the rate is not known yet (1.0)
MAX_RATE: Final = 1000.0           # a time_boot_ms jump is not a rate


class LinkClock:
    """The autopilot's time in seconds on this host (thread-safe)."""

    def __init__(self, wall: Callable[[], float] = time.monotonic) -> None:
        self.wall = wall
        self._lock = threading.Lock()
        self._anchor: tuple[float, float] | None = None   # (link s, boot s) of the anchor
        self._last: tuple[float, float] | None = None     # (wall s, boot s) last observed
        self._samples: deque[tuple[float, float]] = deque()
        self._rate = 1.0
        self._floor = -float("inf")     # link time never goes back

    @property
    def rate(self) -> float:
        """Autopilot seconds per wall second (1.0 until observed over MIN_RATE_SPAN_S)."""
        with self._lock:
            return self._rate

    @property
    def synced(self) -> bool:
        """True once a time_boot_ms has been observed."""
        with self._lock:
            return self._anchor is not None

    def observe(self, boot_ms: int | float, wall_s: float) -> None:
        """A message stamped `boot_ms` (the autopilot's time_boot_ms) arrived at `wall_s`."""
        boot_s = float(boot_ms) / 1000.0
        with self._lock:
            if self._anchor is None or self._last is None:
                self._anchor = (wall_s, boot_s)
            elif boot_s + REBOOT_BACKSTEP_S < self._last[1]:
                # a new boot: carry on from where the link time is, at the new boot's zero
                self._anchor = (self._link_at(wall_s), boot_s)
                self._samples.clear()
                self._rate = 1.0
            elif boot_s < self._last[1]:
                return   # reordered (UDP): older than what we know
            self._last = (wall_s, boot_s)
            self._samples.append((wall_s, boot_s))
            while self._samples and wall_s - self._samples[0][0] > RATE_WINDOW_S:
                self._samples.popleft()
            w0, b0 = self._samples[0]
            if wall_s - w0 >= MIN_RATE_SPAN_S:
                self._rate = min(max((boot_s - b0) / (wall_s - w0), 0.0), MAX_RATE)

    def read(self) -> tuple[float, float]:
        """(link time, wall time) now, from one reading of the wall."""
        wall_s = self.wall()
        with self._lock:
            link_s = max(self._link_at(wall_s), self._floor)
            self._floor = link_s
        return link_s, wall_s

    def now(self) -> float:
        """The link time now (seconds)."""
        return self.read()[0]

    def at_wall(self, wall_s: float) -> float:
        """The link time at the host's `time.monotonic()` `wall_s` (extrapolated)."""
        with self._lock:
            return self._link_at(wall_s)

    def to_wall(self, link_s: float) -> float:
        """The host's `time.monotonic()` at link time `link_s` (the inverse of `at_wall`)."""
        with self._lock:
            if self._anchor is None or self._last is None or self._rate <= 0:
                return link_s if self._last is None else self._last[0]
            return self._last[0] + (link_s - self._link_at(self._last[0])) / self._rate

    def at_boot(self, boot_s: float) -> float | None:
        """The link time of the autopilot's time since boot `boot_s` (None before a
        time_boot_ms has been observed)."""
        with self._lock:
            if self._anchor is None:
                return None
            return self._anchor[0] + (boot_s - self._anchor[1])

    def _link_at(self, wall_s: float) -> float:
        if self._anchor is None or self._last is None:
            return wall_s
        last_wall, last_boot = self._last
        return self._anchor[0] + (last_boot - self._anchor[1]) + self._rate * (wall_s - last_wall)
