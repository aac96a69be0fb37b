"""Raw donut frame -> 201 x 1800 grayscale panorama, through maps computed once.

cv2.remap with fixed-point maps (CV_16SC2 + interpolation table, 1/32 px, far below what the
0.2-degree columns resolve). On this machine's OpenCV 5.1 build, float32 maps measured slightly
faster (0.79 against 0.88-1.0 ms for 1080 px, one thread; 0.95 against 1.07 ms in issue 14's
second look) but round differently: up to 5 grey levels on a noise frame (mean 0.55) and up to
3 on rendered SITL frames (mean 0.05, 0.06-0.09% of pixels off by more than 1), beyond a 1-level
tolerance; we keep the fixed-point maps so that recorded replays stay bit-exact across
versions. The remap is the floor of this stage on one thread (about 1.0-1.1 ms of the
1.4 ms from BGR on a quiet moment); OpenCV's own threads (its default, which homing-onboard
keeps) take it to about 0.9 ms on 2 free cores (bench: unwarp_1080_cv2_threads_ms).

Only the window of the frame that the maps' bilinear taps reach is read: a BGR frame is
converted to gray there alone (the annulus's bounding box, 847 x 847 of 1080 x 1080, about 0.6
of the conversion), and the maps are shifted into that window. The result is bit-identical to
converting the whole frame: every tap lies inside the window, and where a tap leaves the frame
the window reaches the frame's edge, so BORDER_REPLICATE sees the same edge pixels. Remapping
the colour frame first and converting the small panorama after measured slower here (the
3-channel remap costs about twice the gray one) and would round differently from to_gray.
Converting only the annulus (row runs of the taps, in bands) measured slower than the whole
window: cvtColor's cost on x86 is per row as much as per pixel. `window_gray` and `remap` are
the two stages (the pipeline times them apart); `__call__` is both.

Attitude compensation (`maps(roll_rad, pitch_rad)`): the camera is fixed to the body, so a
tilted vehicle's frame shows the world along a tilted axis, and the level unwarp turns the
horizon into a sine wave across the panorama (5 degrees of tilt: the network's error went from
9 to 72 degrees, issue 17). The compensated maps sample, for each panorama pixel's level ray
(gaze-relative azimuth, elevation), the raw pixel that sees it through the tilted camera
(conventions.level_from_camera; rows beyond the mirror's reach repeat its rim). The raw pixel
is a smooth function of the panorama pixel (no seam: x and y, not an angle), so the rays are
turned exactly on a grid every TILT_GRID_STEP rows and columns and bilinearly upsampled by an
exact 4-fold cv2.resize (nodes where its pixel centres fall), the rims' clamp after: within
0.02 px of turning every pixel's ray (tests/world/test_attitude_unwarp.py) at a sixteenth of
its time, about 4 ms of CPU at 1080 px, built per look with no cache (bench:
unwarp_1080_attitude_maps_ms). Zero roll and pitch return the level maps themselves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Final

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy.conventions import level_from_camera
from homing.deploy.lens import LensModel

TILT_GRID_STEP: Final = 4  # tilted maps: rays turned exactly every 4th row and column (even)


class FrameError(ValueError):
    """A frame does not fit the calibration (size, channels, dtype); never silently resized."""


def to_gray(frame: NDArray) -> NDArray[np.uint8]:
    """uint8 gray or BGR frame -> uint8 gray (OpenCV's BT.601 weights)."""
    if frame.ndim == 2:
        return frame
    if frame.ndim == 3 and frame.shape[2] == 3:
        return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    if frame.ndim == 3 and frame.shape[2] == 1:
        return frame[:, :, 0]
    raise FrameError(f"frame has shape {frame.shape}: expected H x W gray or H x W x 3 BGR")


@dataclass(frozen=True)
class RemapMaps:
    """What one unwarp reads: fixed-point maps (shifted into the window) and the window."""

    map1: NDArray
    map2: NDArray
    window: tuple[slice, slice]

    @classmethod
    def of(cls, map_x: NDArray, map_y: NDArray, width_px: int, height_px: int,
           window: tuple[slice, slice] | None = None) -> RemapMaps:
        """From float maps; `window` (one that holds every tap) saves finding it."""
        if window is not None:
            # shifting the float maps by whole pixels is exact, and 10x cheaper than
            # shifting the int16 ones (numpy's broadcast over their pairs)
            map1, map2 = cv2.convertMaps(map_x - np.float32(window[1].start),
                                         map_y - np.float32(window[0].start), cv2.CV_16SC2)
            return cls(map1, map2, window)
        map1, map2 = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
        window, origin = tap_window(map1, width_px, height_px)
        return cls(map1 - np.array(origin, np.int16), map2, window)


@dataclass
class Unwarper:
    """Unwarps raw frames of one calibrated lens; build once, call per frame."""

    lens: LensModel
    _level: RemapMaps = field(init=False, repr=False)
    _tilt: _TiltGrid | None = field(init=False, repr=False, default=None)

    def __post_init__(self) -> None:
        map_x, map_y = self.lens.panorama_maps()
        self._level = RemapMaps.of(map_x, map_y, self.lens.image_width_px,
                                   self.lens.image_height_px)

    @property
    def output_shape(self) -> tuple[int, int]:
        return self.lens.output_rows, self.lens.output_cols

    def maps(self, roll_rad: float = 0.0, pitch_rad: float = 0.0) -> RemapMaps:
        """The maps for a camera on a body at ATTITUDE's roll (right wing down +) and pitch
        (nose up +): the level ones, the very same object, at zero."""
        if roll_rad == 0 and pitch_rad == 0:
            return self._level
        if not (math.isfinite(roll_rad) and math.isfinite(pitch_rad)):
            raise ValueError(f"attitude must be finite, got roll {roll_rad}, pitch {pitch_rad}")
        if self._tilt is None:
            self._tilt = _TiltGrid.of(self.lens)
        map_x, map_y = self._tilt.maps(self.lens, roll_rad, pitch_rad)
        return RemapMaps.of(map_x, map_y, self.lens.image_width_px, self.lens.image_height_px,
                            self._tilt.window)

    def check_frame(self, frame: NDArray) -> None:
        if not isinstance(frame, np.ndarray):
            raise FrameError(f"frame must be a numpy array, got {type(frame).__name__}")
        if frame.dtype != np.uint8:
            raise FrameError(f"frame dtype is {frame.dtype}: expected uint8")
        expected = (self.lens.image_height_px, self.lens.image_width_px)
        if frame.shape[:2] != expected:
            raise FrameError(
                f"frame is {frame.shape[1]} x {frame.shape[0]} px but the calibration is for "
                f"{expected[1]} x {expected[0]}: recalibrate or fix the camera mode"
            )

    def window_gray(self, frame: NDArray, maps: RemapMaps | None = None) -> NDArray[np.uint8]:
        """The gray window of a checked gray or BGR frame that `remap` reads (a view of a
        gray frame; the conversion of that window alone for a BGR one)."""
        return to_gray(frame[(maps or self._level).window])

    def remap(self, window: NDArray[np.uint8], maps: RemapMaps | None = None
              ) -> NDArray[np.uint8]:
        """`window_gray`'s window (of the same maps) -> uint8 (rows, cols) panorama."""
        m = maps or self._level
        return cv2.remap(window, m.map1, m.map2, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)

    def __call__(self, frame: NDArray, roll_rad: float = 0.0, pitch_rad: float = 0.0
                 ) -> NDArray[np.uint8]:
        """uint8 gray or BGR raw frame -> uint8 (rows, cols) panorama, the level view of a
        camera at this roll and pitch (level: the calibration's unwarp)."""
        self.check_frame(frame)
        maps = self.maps(roll_rad, pitch_rad)
        return self.remap(self.window_gray(frame, maps), maps)


@dataclass(frozen=True)
class _TiltGrid:
    """The panorama's level rays on nodes every TILT_GRID_STEP rows and columns, placed where
    cv2.resize's pixel centres put them (node j at pixel k * j - 0.5 of a canvas cropped by
    k / 2: (i + 0.5) / k - 0.5 of canvas pixel i = y + k / 2 is (y + 0.5) / k; k even),
    reaching past the last row and past 360 degrees, so that an exact k-fold resize is
    bilinear upsampling."""

    vectors: NDArray      # (3, node rows, node cols)
    shape: tuple[int, int]  # the panorama's (rows, cols)
    window: tuple[slice, slice]  # holds every tap: they all lie on the mirror (clamped)

    @classmethod
    def of(cls, lens: LensModel) -> _TiltGrid:
        rows, cols, k = lens.output_rows, lens.output_cols, TILT_GRID_STEP
        node_rows = k * np.arange(-(-(rows + 0.5) // k) + 1) - 0.5
        node_cols = k * np.arange(-(-(cols + 0.5) // k) + 1) - 0.5
        els = lens.panorama_elevations_rad()
        el = els[0] + node_rows * float(els[1] - els[0])   # beyond the range: extrapolated
        az = float(lens.panorama_azimuths_rad()[0]) + node_cols * (2.0 * math.pi / cols)
        a, e = np.meshgrid(az, el)
        vectors = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), -np.sin(e)])
        return cls(vectors, (rows, cols), mirror_window(lens))

    def maps(self, lens: LensModel, roll_rad: float, pitch_rad: float
             ) -> tuple[NDArray, NDArray]:
        turn = level_from_camera(roll_rad, pitch_rad, math.radians(lens.yaw_offset_deg))
        # 3 x 3 by hand: a BLAS call would wake its thread pool for 9 multiply-adds a node
        v = self.vectors
        turned = np.stack([turn[0, i] * v[0] + turn[1, i] * v[1] + turn[2, i] * v[2]
                           for i in range(3)])
        k, (rows, cols) = TILT_GRID_STEP, self.shape
        size = (k * v.shape[2], k * v.shape[1])
        o = k // 2   # canvas pixel y + k/2 samples node coordinate (y + 0.5) / k
        crop = np.s_[o:o + rows, o:o + cols]
        # upsampled before the rims' clamp (a kink) is applied per pixel
        up = [cv2.resize(np.ascontiguousarray(c, np.float32), size,
                         interpolation=cv2.INTER_LINEAR)[crop]
              for c in lens.polar_from_camera_vector(turned)]
        x, y = lens.pixel_from_polar(*up)
        return x.astype(np.float32, copy=False), y.astype(np.float32, copy=False)


def mirror_window(lens: LensModel) -> tuple[slice, slice]:
    """A (rows, cols) window holding every bilinear tap of a pixel within the outer rim (a
    pixel's margin each side for the maps' rounding; to the frame's edge where it reaches)."""
    w, h = lens.image_width_px, lens.image_height_px
    x0 = max(math.floor(lens.center_x_px - lens.radius_outer_px) - 1, 0)
    y0 = max(math.floor(lens.center_y_px - lens.radius_outer_px) - 1, 0)
    x1 = min(math.floor(lens.center_x_px + lens.radius_outer_px) + 3, w)
    y1 = min(math.floor(lens.center_y_px + lens.radius_outer_px) + 3, h)
    return slice(y0, y1), slice(x0, x1)


def tap_window(map1: NDArray[np.int16], width_px: int, height_px: int
               ) -> tuple[tuple[slice, slice], tuple[int, int]]:
    """The (rows, cols) window of a width x height frame that bilinear taps through the
    fixed-point map `map1` (integer parts, x then y) can read, and its origin (x, y): taps
    fall on floor(x) and floor(x) + 1; a side where taps leave the frame extends to its edge."""
    x, y = map1[..., 0], map1[..., 1]
    x0 = min(max(int(x.min()), 0), width_px - 1)
    y0 = min(max(int(y.min()), 0), height_px - 1)
    x1 = max(min(int(x.max()) + 2, width_px), x0 + 1)
    y1 = max(min(int(y.max()) + 2, height_px), y0 + 1)
    return (slice(y0, y1), slice(x0, x1)), (x0, y0)


def unwarp_naive(lens: LensModel, frame: NDArray) -> NDArray[np.uint8]:
    """Reference unwarp, per pixel in numpy with bilinear sampling: the benchmark's baseline
    and the test oracle for `Unwarper` (recomputes the rays on every call)."""
    gray = to_gray(frame).astype(np.float64)
    map_x, map_y = lens.panorama_maps()
    h, w = gray.shape
    x = np.clip(map_x.astype(np.float64), 0, w - 1)
    y = np.clip(map_y.astype(np.float64), 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(int), w - 2)
    y0 = np.minimum(np.floor(y).astype(int), h - 2)
    fx, fy = x - x0, y - y0
    top = gray[y0, x0] * (1 - fx) + gray[y0, x0 + 1] * fx
    bottom = gray[y0 + 1, x0] * (1 - fx) + gray[y0 + 1, x0 + 1] * fx
    return np.clip(np.rint(top * (1 - fy) + bottom * fy), 0, 255).astype(np.uint8)
