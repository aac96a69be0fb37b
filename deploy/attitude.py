"""The vehicle's attitude at a frame's capture time, for the attitude-compensated unwarp.

The camera is fixed to the body: a hovering quadrotor leans a few degrees into the wind, and a
5 degree tilt took the network's error from 9 to 72 degrees (issue 17) through the level
unwarp. The bridge keeps the last ATTITUDE messages (roll right wing down +, pitch nose up +,
radians) with their arrival times, on the same clock as a frame's `t_capture_s`
(time.monotonic()); `attitude_at` interpolates them at the capture time. A capture after the
newest message holds the newest (ATTITUDE comes at 20 Hz: at most ~50 ms old), one before the
oldest kept (2 s) holds the oldest; without any ATTITUDE the look is level and says so (None).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from homing.deploy.conventions import wrap_angle

if TYPE_CHECKING:
    from homing.deploy.vehicle_link import TelemetryLike


@dataclass(frozen=True)
class Attitude:
    """Roll (right wing down +) and pitch (nose up +) in radians, as ATTITUDE gives them."""

    roll_rad: float
    pitch_rad: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.roll_rad) and math.isfinite(self.pitch_rad)):
            raise ValueError(f"attitude must be finite, got roll {self.roll_rad}, "
                             f"pitch {self.pitch_rad}")

    def log_fields(self) -> dict[str, float]:
        return {"roll_rad": self.roll_rad, "pitch_rad": self.pitch_rad}


def attitude_at(samples: Sequence[tuple[float, float, float]], t_s: float
                ) -> Attitude | None:
    """The attitude at t_s from (t_s, roll, pitch) samples, oldest first: linear between the
    two around it, the nearest end outside them; None without samples."""
    if not samples:
        return None
    times = [s[0] for s in samples]
    i = bisect_right(times, t_s)
    if i == 0:
        return Attitude(samples[0][1], samples[0][2])
    if i == len(samples):
        return Attitude(samples[-1][1], samples[-1][2])
    (t0, r0, p0), (t1, r1, p1) = samples[i - 1], samples[i]
    f = 0.0 if t1 <= t0 else (t_s - t0) / (t1 - t0)
    if f == 0.0:
        return Attitude(r0, p0)   # a sample's own time: that sample, bit for bit
    return Attitude(float(wrap_angle(r0 + f * float(wrap_angle(r1 - r0)))),
                    float(wrap_angle(p0 + f * float(wrap_angle(p1 - p0)))))


def attitude_at_capture(tel: TelemetryLike, t_capture_s: float) -> Attitude | None:
    """The attitude of a telemetry snapshot at a frame's capture time: from its ATTITUDE
    history, else its latest roll and pitch, else None (no ATTITUDE heard yet)."""
    found = attitude_at(tel.attitudes, t_capture_s)
    if found is not None:
        return found
    roll, pitch = tel.roll_rad, tel.pitch_rad
    if roll is None or pitch is None:
        return None
    return Attitude(float(roll), float(pitch))


def recorded_attitude(rec: dict[str, Any], where: str) -> Attitude | None:
    """The attitude a homing.jsonl step line recorded (None: a line without one)."""
    roll, pitch = rec.get("roll_rad"), rec.get("pitch_rad")
    if roll is None and pitch is None:
        return None
    try:
        return Attitude(float(roll), float(pitch))  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{where}: roll_rad/pitch_rad must both be numbers, got "
                         f"{roll!r} and {pitch!r}") from None
