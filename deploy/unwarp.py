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
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy.lens import LensModel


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


@dataclass
class Unwarper:
    """Unwarps raw frames of one calibrated lens; build once, call per frame."""

    lens: LensModel
    _map1: NDArray = field(init=False, repr=False)
    _map2: NDArray = field(init=False, repr=False)
    _window: tuple[slice, slice] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        map_x, map_y = self.lens.panorama_maps()
        map1, self._map2 = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
        self._window, origin = tap_window(map1, self.lens.image_width_px,
                                          self.lens.image_height_px)
        self._map1 = map1 - np.array(origin, np.int16)

    @property
    def output_shape(self) -> tuple[int, int]:
        return self.lens.output_rows, self.lens.output_cols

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

    def window_gray(self, frame: NDArray) -> NDArray[np.uint8]:
        """The gray window of a checked gray or BGR frame that `remap` reads (a view of a
        gray frame; the conversion of that window alone for a BGR one)."""
        return to_gray(frame[self._window])

    def remap(self, window: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """`window_gray`'s window -> uint8 (rows, cols) panorama."""
        return cv2.remap(window, self._map1, self._map2, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)

    def __call__(self, frame: NDArray) -> NDArray[np.uint8]:
        """uint8 gray or BGR raw frame -> uint8 (rows, cols) panorama."""
        self.check_frame(frame)
        return self.remap(self.window_gray(frame))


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
