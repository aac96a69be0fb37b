"""`SimClock`: the stub's simulated time, `--speedup N` times the wall (docs/sitl.md).

At speedup 1 it is `time.monotonic()`, exactly as before there was a speedup. At N it starts
at `time.monotonic()` and runs N times faster; the autopilot's loop `advance`s it once per
iteration, and one advance covers at most MAX_WALL_STEP_S of the wall: a loop that falls
behind (a loaded machine) slows simulated time down rather than skip it, as ArduPilot's SITL
does (its physics steps a fixed time and its speedup only shortens the sleep between steps).
Every duration the vehicle determines (dynamics, stream rates, heartbeats, the origin and
disarm delays, time_boot_ms, the camera's frame stamps) is on this clock.

The camera keeps step with it (`hold_at`): while it streams, simulated time does not run more
than a frame and a half past the pose of the frame being rendered, so that a camera that cannot
render N times its rate slows the simulation down instead of delivering older frames (as
ArduPilot's lockstep with its physics backend). A hold lapses after HOLD_WALL_S of the wall: a
stalled renderer, or nobody watching, never freezes the vehicle.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Final

MAX_WALL_STEP_S: Final = 0.025     # wall seconds one advance may cover (2.5 loop ticks)
HOLD_WALL_S: Final = 0.5           # a camera's hold lapses after this much wall


class SimClock:
    """Simulated seconds (thread-safe: the loop advances it, the camera reads it)."""

    def __init__(self, speedup: float = 1.0, wall: Callable[[], float] = time.monotonic,
                 max_wall_step_s: float = MAX_WALL_STEP_S) -> None:
        if not (math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"speedup must be a finite number > 0, got {speedup}")
        self.speedup = float(speedup)
        self.wall = wall
        self.max_wall_step_s = max_wall_step_s
        self._lock = threading.Lock()
        start = wall()
        self._wall_ref = self.wall_start_s = start
        self._sim_ref = start
        self.behind_s = 0.0      # wall seconds not simulated (the loop fell behind)
        self._hold = (math.inf, -math.inf)   # (simulated limit, wall until)

    @property
    def exact(self) -> bool:
        """Speedup 1: simulated time is the wall."""
        return self.speedup == 1.0

    def advance(self) -> float:
        """The autopilot loop's step: simulated time now (at most one capped step on)."""
        w = self.wall()
        if self.exact:
            return w
        with self._lock:
            dw = max(0.0, w - self._wall_ref)
            step = min(dw, self.max_wall_step_s, self._held_step(w))
            self.behind_s += dw - step
            self._sim_ref += self.speedup * step
            self._wall_ref = w
            return self._sim_ref

    def now(self) -> float:
        """Simulated time now for a reader between advances (never past the next advance)."""
        w = self.wall()
        if self.exact:
            return w
        with self._lock:
            return self._sim_ref + self.speedup * min(max(0.0, w - self._wall_ref),
                                                      self.max_wall_step_s, self._held_step(w))

    def hold_at(self, sim_s: float, for_wall_s: float = HOLD_WALL_S) -> None:
        """Simulated time stops at `sim_s` for (at most) the next `for_wall_s` of the wall,
        until a later hold replaces it. No effect at speedup 1 (the wall does not wait)."""
        if self.exact:
            return
        with self._lock:
            self._hold = (sim_s, self.wall() + for_wall_s)

    def _held_step(self, wall_s: float) -> float:
        """The wall an advance may cover under the hold (inf: none)."""
        limit, until = self._hold
        if wall_s >= until:
            return math.inf
        return max(0.0, (limit - self._sim_ref) / self.speedup)

    def wall_at(self, sim_s: float) -> float:
        """The host's `time.monotonic()` at which simulated time was (or will be) `sim_s`,
        on the current step's mapping."""
        if self.exact:
            return sim_s
        with self._lock:
            return self._wall_ref + (sim_s - self._sim_ref) / self.speedup
