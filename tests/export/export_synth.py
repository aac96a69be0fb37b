"""Synthetic learning-flight data for the export tests (no renderer needed): landmark
panoramas, the raw donut frames that unwarp to them, and the calibration they use; random
BearingNet states and a plain numpy forward of them (torch-free)."""

from __future__ import annotations

import math

import numpy as np

from homing.deploy import conventions as cv
from homing.deploy.bearing_graph import STATE_SHAPES
from homing.deploy.lens import LensModel

# The calibration the synthetic flight is "recorded" with (small raw frames, full panoramas).
LENS = LensModel(image_width_px=160, image_height_px=160, center_x_px=79.5, center_y_px=79.5,
                 radius_inner_px=30.0, radius_outer_px=78.0, yaw_offset_deg=0.0)
GRID_M = (-3.0, -1.0, 1.0, 3.0)   # 4 x 4 locations, none at the nest (0, 0)
TRAIN_SAMPLES = 4800               # 300 steps of the fast preset (batch 16)


def landmark_panorama(position_ne: tuple[float, float], gaze_yaw_rad: float,
                      seed: int = 5) -> np.ndarray:
    """A uint8 panorama of dark landmarks of random size around the nest on a textured
    sky/ground, seen from `position_ne` with the gaze at `gaze_yaw_rad` (NED)."""
    rng = np.random.default_rng(seed)
    n = 10
    bearing = rng.uniform(-math.pi, math.pi, n)
    dist = rng.uniform(7.0, 15.0, n)
    marks_ne = np.stack([dist * np.cos(bearing), dist * np.sin(bearing)], axis=1)
    sizes, shades = rng.uniform(0.6, 1.8, n), rng.uniform(10.0, 110.0, n)
    rows = np.arange(cv.PANO_ROWS)[:, None]
    az = gaze_yaw_rad + np.radians(np.asarray(cv.relative_azimuth_deg(np.arange(cv.PANO_COLS))))
    texture = 12.0 * np.sin(rows / 7.0 + 3.0 * np.sin(az * 5.0)[None, :])
    img = np.where(rows < 100, 200.0, 120.0) + texture
    for (mn, me), size, shade in zip(marks_ne, sizes, shades, strict=True):
        d = math.hypot(mn - position_ne[0], me - position_ne[1])
        b = math.atan2(me - position_ne[1], mn - position_ne[0])
        half, top = math.atan2(size, d), 100.0 - min(95.0, 300.0 * size / d)
        off = np.abs(np.asarray(cv.wrap_angle(az - b)))
        img = np.where((off < half)[None, :] & (rows > top) & (rows < 150), shade + texture, img)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def raw_frame(lens: LensModel, panorama: np.ndarray) -> np.ndarray:
    """The gray donut frame that unwarps (nearest neighbour) to about `panorama`."""
    ys, xs = np.mgrid[0:lens.image_height_px, 0:lens.image_width_px]
    az, el = lens.ray_from_pixel(xs, ys)
    ok = np.isfinite(el)
    el_max, el_min = math.radians(lens.elevation_max_deg), math.radians(lens.elevation_min_deg)
    row = np.where(ok, (el_max - np.nan_to_num(el)) / (el_max - el_min) * (cv.PANO_ROWS - 1), 0)
    col = np.asarray(cv.column_of_relative_azimuth(np.degrees(np.nan_to_num(az))))
    frame = panorama[np.clip(np.rint(row), 0, cv.PANO_ROWS - 1).astype(int),
                     np.rint(col).astype(int) % cv.PANO_COLS]
    return np.where(ok, frame, 0).astype(np.uint8)


def grid_positions() -> np.ndarray:
    return np.array([(n, e) for n in GRID_M for e in GRID_M], dtype=np.float64)


def random_state(seed: int) -> dict[str, np.ndarray]:
    """A BearingNet state of the scale of a trained one (as the authors' bearing_net.pth)."""
    rng = np.random.default_rng([20, seed])
    scales = {"conv1.weight": 0.2, "conv1.bias": 0.1, "conv2.weight": 0.14, "conv2.bias": 0.1,
              "fc1.weight": 0.014, "fc1.bias": 0.01}
    return {k: (rng.standard_normal(shape) * scales[k]).astype(np.float32)
            for k, shape in STATE_SHAPES.items()}


def _conv(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Valid 5 x 5 convolution, stride 4: x (n, cin, h, w), w (cout, cin, 5, 5)."""
    n, cin, h, wd = x.shape
    ho, wo = (h - 5) // 4 + 1, (wd - 5) // 4 + 1
    out = np.broadcast_to(b[None, :, None, None], (n, len(b), ho, wo)).copy()
    for ci in range(cin):
        for di in range(5):
            for dj in range(5):
                patch = x[:, ci, di:di + 4 * (ho - 1) + 1:4, dj:dj + 4 * (wo - 1) + 1:4]
                out += w[None, :, ci, di, dj, None, None] * patch[:, None]
    return out


def numpy_forward(state: dict[str, np.ndarray]):
    """A slow, plain numpy BearingNet in float64: the reference forward of the tests that run
    without torch (uint8 panoramas (n, 201, 1800) -> float32 (n, 2))."""
    s = {k: np.asarray(v, np.float64) for k, v in state.items()}

    def forward(panoramas: np.ndarray) -> np.ndarray:
        x = panoramas.astype(np.float64)[:, None] / 255.0
        a1 = np.tanh(_conv(x, s["conv1.weight"], s["conv1.bias"]))
        a2 = np.tanh(_conv(a1, s["conv2.weight"], s["conv2.bias"]))
        out = np.tanh(a2.reshape(len(x), -1) @ s["fc1.weight"].T + s["fc1.bias"])
        return out.astype(np.float32)

    return forward
