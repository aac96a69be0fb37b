"""The learning flight's views, kept onboard as RIDF codes (memory.npz), and what a look
learns from them: which stored view it matches best, and how far its view is from the nest's.

    memory = memory_from_flight(read_flight("flight/"))        # all views, or radius_m
    match = best_match(view_code(panorama), memory)            # perfect memory (Zeil 2003)
    difference = nest_difference(code, memory)                 # RIDF minimum to the nest view

(refine.py scales the nest difference and localises a look against the views near the nest.)

Memory views are stored at their own gaze; the match turns the look's gaze onto the stored
one (ridf.best_turn), so no compass is needed to use them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.formats.calib import calibration_hash
from homing.deploy.formats.learning_flight import Flight
from homing.deploy.formats.view_memory import ViewMemory, ViewMemoryError
from homing.deploy.ridf import References, best_turn, ridf, view_code
from homing.deploy.unwarp import Unwarper


def memory_from_flight(flight: Flight, radius_m: float | None = None) -> ViewMemory:
    """Every view of the flight (or those within `radius_m` of the nest) as codes, unwarped
    with the flight's own calibration."""
    lens = flight.meta.lens
    offsets = flight.positions_ned_m() - np.asarray(flight.meta.nest_ned_m, dtype=np.float64)
    keep = np.arange(len(flight))
    if radius_m is not None:
        keep = keep[np.hypot(offsets[:, 0], offsets[:, 1]) <= radius_m]
    if len(keep) == 0:
        raise ViewMemoryError(f"{flight.folder}: no view within {radius_m} m of the nest")
    unwarp = Unwarper(lens)
    codes = np.stack([view_code(unwarp(flight.frame(int(i)))) for i in keep])
    gaze = np.asarray(cv.gaze_yaw_rad(flight.yaws_rad()[keep], math.radians(lens.yaw_offset_deg)),
                      dtype=np.float64)
    return ViewMemory(codes, offsets[keep], gaze, calibration_hash(lens),
                      {"source": str(flight.folder), "views": int(len(keep)),
                       "radius_m": radius_m})


@dataclass(frozen=True)
class Match:
    """The best stored view for a look: its index, how far the look's gaze must turn
    clockwise to see it (degrees), the RMS difference there, and what that view says of home
    in the look's own gaze frame (the stored view's relative home angle, turned back)."""

    index: int
    turn_deg: float
    difference: float
    relative_rad: float
    distance_m: float        # the stored view's distance from the nest


def best_match(code: NDArray, memory: ViewMemory, refs: References | None = None) -> Match:
    """Perfect memory: the rotation-invariant best match over all stored views (`refs`: the
    memory's codes prepared once, ridf.references(memory.codes))."""
    turns, diffs = best_turn(ridf(code, memory.codes if refs is None else refs))
    i = int(np.argmin(diffs))
    return match_of(memory, i, float(turns[i]), float(diffs[i]))


def match_of(memory: ViewMemory, i: int, turn_deg: float, difference: float) -> Match:
    off = memory.offsets_ne_m[i]
    home = float(cv.bearing_rad(off, np.zeros(2)))
    # the look's gaze is turn_deg counter-clockwise of the stored view's gaze
    look_gaze = float(memory.gaze_yaw_rad[i]) - math.radians(turn_deg)
    rel = float(cv.wrap_angle(home - look_gaze))
    return Match(i, turn_deg, difference, rel, float(np.hypot(off[0], off[1])))


def nest_difference(code: NDArray, memory: ViewMemory, nest_ref: References | None = None
                    ) -> float:
    """The RIDF minimum against the view taken at the nest (`nest_ref`: prepared once)."""
    _, diff = best_turn(ridf(code, memory.codes[memory.nest_index()] if nest_ref is None
                             else nest_ref))
    return float(diff[0])
