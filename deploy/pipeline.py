"""One look: raw frame -> gray (only the window the unwarp reads) -> panorama -> (normalise +
infer, in the engine) -> relative home angle and confidence -> absolute home bearing, with the
time of every stage ("gray": frame check + window conversion, "unwarp": the remap, "infer").

With `attitude_unwarp` the look unwarps through maps compensated for the vehicle's roll and
pitch at the frame's capture time (unwarp.py, attitude.py; "maps" in the timings: building
them), the level view the network was trained on; without an attitude, or with it off, the
calibration's level maps as before.

The engine is called with the full-size calibration (its metadata names that calibration's
hash); the unwarper may use a reduced copy of it when frames are decoded at reduced size
(camera.reduced_lens), which samples the same rays.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from homing.deploy.attitude import Attitude
from homing.deploy.conventions import gaze_yaw_rad, homing_step
from homing.deploy.lens import LensModel
from homing.deploy.unwarp import Unwarper


class InferenceLike(Protocol):
    angle_rad: float
    confidence: float
    output_xy: tuple[float, float]


class EngineLike(Protocol):
    def infer(self, panorama: NDArray[np.uint8]) -> InferenceLike: ...

    def infer_gazes(self, panorama: NDArray[np.uint8], k: int) -> InferenceLike: ...


@dataclass(frozen=True)
class Look:
    """What one frame says about home. Angles in radians, NED (0 north, clockwise +)."""

    relative_rad: float          # home relative to the gaze (the network's atan2(y, x))
    confidence: float            # |(x, y)|
    output_xy: tuple[float, float]
    vehicle_yaw_rad: float       # telemetry yaw used for this look
    gaze_yaw_rad: float          # vehicle yaw + mounting offset
    bearing_rad: float           # absolute home bearing = gaze + relative
    timings_ms: dict[str, float] = field(default_factory=dict)
    panorama: NDArray[np.uint8] | None = field(default=None, repr=False, compare=False)
    attitude: Attitude | None = None   # the roll and pitch the unwarp compensated (None: level)


def home_bearing_from_look(vehicle_yaw_rad: float, mount_offset_rad: float,
                           relative_rad: float) -> tuple[float, float]:
    """(gaze yaw, absolute home bearing) for a predicted relative angle."""
    gaze = float(gaze_yaw_rad(vehicle_yaw_rad, mount_offset_rad))
    bearing, _ = homing_step((0.0, 0.0), gaze, relative_rad, 0.0)  # the step's new yaw
    return gaze, bearing


@dataclass
class Pipeline:
    """Build once per calibration and engine; `look` is called per homing step."""

    lens: LensModel                      # the calibration the model was trained with
    engine: EngineLike
    unwarp_lens: LensModel | None = None  # a reduced copy when frames are decoded smaller
    gazes: int = 1                        # K > 1: a multi-gaze look (engine.infer_gazes)
    attitude_unwarp: bool = False         # compensate the look's roll and pitch
    _unwarper: Unwarper = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._unwarper = Unwarper(self.unwarp_lens or self.lens)
        self.mount_offset_rad = math.radians(self.lens.yaw_offset_deg)

    def panorama(self, image: NDArray[np.uint8], timings_ms: dict[str, float] | None = None,
                 attitude: Attitude | None = None) -> NDArray[np.uint8]:
        """The level panorama; `attitude` (None: level) compensated whatever the option."""
        t0 = time.perf_counter()
        self._unwarper.check_frame(image)
        maps = None
        if attitude is not None:
            maps = self._unwarper.maps(attitude.roll_rad, attitude.pitch_rad)
            t_maps = time.perf_counter()
            if timings_ms is not None:
                timings_ms["maps"] = (t_maps - t0) * 1e3
            t0 = t_maps
        # only the window the unwarp reads is converted (a BGR frame's corners never are)
        window = self._unwarper.window_gray(image, maps)
        t1 = time.perf_counter()
        pano = self._unwarper.remap(window, maps)
        t2 = time.perf_counter()
        if timings_ms is not None:
            timings_ms["gray"] = (t1 - t0) * 1e3
            timings_ms["unwarp"] = (t2 - t1) * 1e3
        return pano

    def look(self, image: NDArray[np.uint8], vehicle_yaw_rad: float,
             attitude: Attitude | None = None) -> Look:
        """`attitude`: the vehicle's at the frame's capture time, compensated when
        `attitude_unwarp` is on. Raises the engine's InferenceRefused / ModelError and
        unwarp's FrameError."""
        timings: dict[str, float] = {}
        used = attitude if self.attitude_unwarp else None
        pano = self.panorama(image, timings, used)
        t0 = time.perf_counter()
        result = (self.engine.infer(pano) if self.gazes == 1 else
                  self.engine.infer_gazes(pano, self.gazes))
        timings["infer"] = (time.perf_counter() - t0) * 1e3
        gaze, bearing = home_bearing_from_look(vehicle_yaw_rad, self.mount_offset_rad,
                                               float(result.angle_rad))
        x, y = (float(v) for v in result.output_xy)
        return Look(float(result.angle_rad), float(result.confidence), (x, y),
                    float(vehicle_yaw_rad), gaze, bearing, timings, pano, used)
