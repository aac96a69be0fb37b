"""`homing-calibrate --verify FLIGHT/`: is the calibration's handedness (`flip`) and forward
offset (`yaw_offset_deg`) what the flight's motion shows?

Neither can be seen in training: a mirrored panorama is as learnable as the true one. The
motion between neighbouring frames shows both. Per pair of frames of the flight:

- **translation**: the vehicle moved by d (the poses). In the panorama the scene flows away
  from the direction of travel: the horizontal flow (cv2 Farneback, the median over rows) is
  u(az) = a + K sin(az - az_m), with az_m the direction of travel relative to the gaze. The
  poses say where that is: az_exp = bearing(d) - gaze yaw. With the right calibration
  az_m - az_exp is the same small angle for every pair (the forward offset's error); with a
  mirrored one az_m + az_exp is. The mean resultant length of each (1: all pairs agree, ~0:
  no agreement) says which, when the flight's directions of travel vary (a spiral; a grid
  flown at one yaw moves in two directions only, and cannot tell);
- **rotation**: where the yaw changed by 2-150 deg between the frames, the panorama turned
  by the yaw step that cross-correlation along the azimuth finds (panorama_motion): it has the
  sign of the poses' turn with the right handedness, the other sign with a mirrored one.

The verdict: "ok", "mirrored" (the evidence prefers the other handedness) or "offset" (the
forward offset is off by more than `max_offset_deg`), or "inconclusive" (too few pairs or no
spread of directions and no turns).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from homing.deploy import conventions as cv
from homing.deploy.formats.learning_flight import Flight
from homing.deploy.lens import LensModel
from homing.deploy.panorama_motion import azimuth_rows, pair_flow, yaw_step_deg
from homing.deploy.unwarp import Unwarper

MIN_MOVE_M: Final = 0.05      # pairs that moved less say nothing of the direction
MAX_TURN_DEG: Final = 2.0     # translation pairs must not also turn more than this
MAX_SIGNED_TURN_DEG: Final = 150.0  # a turn near 180 deg has no sign to compare
MIN_PAIRS: Final = 8
DECISIVE: Final = 0.3         # resultant lengths must differ by this to decide
MAX_OFFSET_DEG: Final = 10.0


@dataclass(frozen=True)
class Verification:
    verdict: str                 # ok | mirrored | offset | inconclusive
    translation_pairs: int
    resultant_as_calibrated: float
    resultant_mirrored: float
    offset_error_deg: float | None   # the calibration's forward offset minus the motion's
    turn_pairs: int
    turn_agreement: float | None     # fraction of turns seen with the poses' sign
    reason: str

    def as_dict(self) -> dict[str, object]:
        return {k: (round(v, 4) if isinstance(v, float) else v)
                for k, v in self.__dict__.items()}


def verify(flight: Flight, lens: LensModel | None = None,
           max_offset_deg: float = MAX_OFFSET_DEG) -> Verification:
    """Check `lens` (default: the flight's own calibration) against the flight's motion."""
    lens = flight.meta.lens if lens is None else lens
    pos = flight.positions_ned_m()
    yaw = flight.yaws_rad()
    mount = math.radians(lens.yaw_offset_deg)
    unwarp = Unwarper(lens)
    panos = [unwarp(flight.frame(i)) for i in range(len(flight))]
    residual_cal, residual_mir, turns = [], [], []
    for i in range(len(flight) - 1):
        d = pos[i + 1] - pos[i]
        turn = math.degrees(float(cv.wrap_angle(yaw[i + 1] - yaw[i])))
        if abs(turn) > MAX_TURN_DEG:
            if abs(turn) <= MAX_SIGNED_TURN_DEG:
                seen = yaw_step_deg(azimuth_rows(panos[i + 1]), azimuth_rows(panos[i]))
                turns.append(math.copysign(1.0, seen) == math.copysign(1.0, turn))
            continue
        if math.hypot(d[0], d[1]) < MIN_MOVE_M:
            continue
        f = pair_flow(panos[i], panos[i + 1])
        expected = math.atan2(d[1], d[0]) - float(cv.gaze_yaw_rad(yaw[i], mount))
        residual_cal.append(f.direction_rad - expected)
        residual_mir.append(f.direction_rad + expected)
    turn_agreement = float(np.mean(turns)) if turns else None
    n = len(residual_cal)
    r_cal = float(abs(np.exp(1j * np.asarray(residual_cal)).mean())) if n else 0.0
    r_mir = float(abs(np.exp(1j * np.asarray(residual_mir)).mean())) if n else 0.0
    offset = (math.degrees(float(np.angle(np.exp(1j * np.asarray(residual_cal)).mean())))
              if n else None)
    by_translation = n >= MIN_PAIRS and abs(r_cal - r_mir) >= DECISIVE
    by_turns = len(turns) >= MIN_PAIRS and abs(turn_agreement - 0.5) >= 0.3  # type: ignore[operator]
    mirrored = ((by_translation and r_mir > r_cal)
                or (not by_translation and by_turns and turn_agreement < 0.5))  # type: ignore[operator]
    if not (by_translation or by_turns):
        verdict, reason = "inconclusive", (
            f"{n} moving pairs with resultants {r_cal:.2f} (as calibrated) and {r_mir:.2f} "
            f"(mirrored), {len(turns)} turning pairs: fly a spiral, or turn")
    elif mirrored:
        verdict, reason = "mirrored", (
            "the motion fits the other handedness: flip the calibration (--flip/--no-flip)")
    elif by_translation and offset is not None and abs(offset) > max_offset_deg:
        verdict, reason = "offset", (
            f"the direction of travel appears {offset:+.1f} deg from where the calibration's "
            f"forward offset puts it: yaw_offset_deg should be about "
            f"{lens.yaw_offset_deg - offset:.1f}, not {lens.yaw_offset_deg:g}")
    elif by_translation:
        verdict, reason = "ok", "the motion fits the calibration"
    else:
        verdict, reason = "ok", (
            f"the turns fit the calibration's handedness; its forward offset is not checked "
            f"({n} pairs that moved without turning)")
    return Verification(verdict, n, r_cal, r_mir, offset, len(turns), turn_agreement, reason)
