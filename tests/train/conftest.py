"""Fixtures of the train tests: a tiny lens and random raw frames for it, a small dataset of
random panoramas."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from homing.deploy import conventions as cv
from homing.deploy.dataset import PanoramaDataset
from homing.deploy.lens import LensModel
from homing.sitl.patterns import grid_offsets


def random_flight_dataset() -> PanoramaDataset:
    """4 locations of random pixels (none at the nest), random yaws, a mounting offset and label
    noise: what the training engines are compared on (the cost and the maths do not depend on
    what the pixels show)."""
    rng = np.random.default_rng(0)
    offsets = grid_offsets(2.0, 1.0) + [0.5, 0.25]
    panos = rng.integers(0, 256, (len(offsets), cv.PANO_ROWS, cv.PANO_COLS), dtype=np.uint8)
    return PanoramaDataset(panos, offsets, rng.uniform(-3, 3, len(offsets)), (0.0, 0.0),
                           mount_offset_rad=0.3, label_noise_deg=5.0, seed=2)


@pytest.fixture(scope="module")
def random_dataset() -> PanoramaDataset:
    return random_flight_dataset()


@pytest.fixture(scope="session")
def small_lens() -> LensModel:
    return LensModel(image_width_px=96, image_height_px=96, center_x_px=48.0, center_y_px=48.0,
                     radius_inner_px=16.0, radius_outer_px=44.0)


@pytest.fixture
def random_frame(small_lens: LensModel) -> Callable[..., np.ndarray]:
    def make(rng: np.random.Generator, color: bool = True) -> np.ndarray:
        shape = (small_lens.image_height_px, small_lens.image_width_px) + ((3,) if color else ())
        return rng.integers(0, 256, size=shape, dtype=np.uint8)

    return make


def synthetic_panorama(north_m: float, east_m: float, gaze_rad: float,
                       landmarks: list[tuple[float, float, float, float, float]],
                       camera_height_m: float = 1.9) -> np.ndarray:
    """A 201 x 1800 view from (north, east) with gaze `gaze_rad` of vertical cylinders
    (north, east, radius, height, shade) on flat ground under a sky brighter to one side."""
    from homing.deploy import conventions as cv

    az = gaze_rad + np.radians(cv.relative_azimuth_deg(np.arange(cv.PANO_COLS)))
    el = np.radians(np.linspace(30.0, -30.0, cv.PANO_ROWS))[:, None]
    dn, de = np.cos(az), np.sin(az)
    img = np.where(el > 0, 170.0 + 40.0 * np.cos(az - 0.7)[None, :], 70.0)
    nearest = np.full(cv.PANO_COLS, np.inf)
    for ln, le, radius, height, shade in landmarks:
        cn, ce = ln - north_m, le - east_m
        t = cn * dn + ce * de  # distance along the ray to the closest approach
        hit = (t > 0) & (cn * cn + ce * ce - t * t < radius * radius) & (t < nearest)
        top, bottom = np.arctan2(height - camera_height_m, t), np.arctan2(-camera_height_m, t)
        img = np.where(hit[None, :] & (el <= top[None, :]) & (el >= bottom[None, :]), shade, img)
        nearest = np.where(hit, t, nearest)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="session")
def landmarks() -> list[tuple[float, float, float, float, float]]:
    rng = np.random.default_rng(0)
    out = []
    for angle, distance in zip(rng.uniform(0, 2 * np.pi, 12), rng.uniform(4, 12, 12),
                               strict=True):
        out.append((distance * np.cos(angle), distance * np.sin(angle), rng.uniform(0.2, 0.6),
                    rng.uniform(2, 8), rng.uniform(0, 120)))
    return out


@pytest.fixture(scope="session")
def render_synthetic() -> Callable[..., np.ndarray]:
    return synthetic_panorama
