"""The attitude-compensated unwarp (deploy/unwarp.py, Unwarper.maps(roll, pitch)) against the
SITL renderer's tilted raw frames and against hand-derived geometry."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from homing.deploy.conventions import level_from_camera
from homing.deploy.unwarp import Unwarper, to_gray
from homing.sitl.render import CameraPose, Renderer, default_lens
from homing.sitl.world import World, build_world

MOUNT_DEG = 30.0


@pytest.fixture(scope="module")
def forest() -> World:
    return build_world("forest", seed=1)


@pytest.fixture(scope="module")
def renderer(forest: World) -> Renderer:
    return Renderer(forest, default_lens(540).with_changes(yaw_offset_deg=MOUNT_DEG))


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.astype(float).ravel(), b.astype(float).ravel()
    return float(np.corrcoef(a, b)[0, 1])


def _pose(forest: World, roll_deg: float, pitch_deg: float) -> CameraPose:
    east, north = forest.nest_enu_m
    return CameraPose(east + 1.3, north - 0.7, 0.4, roll_rad=math.radians(roll_deg),
                      pitch_rad=math.radians(pitch_deg))


@pytest.mark.parametrize("roll_deg, pitch_deg", [(5.0, 0.0), (0.0, 5.0), (-3.0, 4.0)])
def test_a_compensated_tilted_frame_matches_the_level_panorama(
        forest: World, renderer: Renderer, roll_deg: float, pitch_deg: float) -> None:
    """Roll and pitch each on their own, mount offset 30 deg: the compensated unwarp of the
    tilted frame is the level frame's panorama (but for resampling), the level unwarp of it is
    not, and compensating with the wrong sign is worse still than not compensating."""
    unwarp = Unwarper(renderer.lens)
    level = unwarp(renderer.raw(_pose(forest, 0.0, 0.0)))
    tilted_raw = renderer.raw(_pose(forest, roll_deg, pitch_deg))
    roll, pitch = math.radians(roll_deg), math.radians(pitch_deg)
    compensated = unwarp(tilted_raw, roll, pitch)
    inner = slice(20, 181)  # rows the mirror sees at any 5 deg tilt (the rims repeat beyond)
    c_comp = _corr(compensated[inner], level[inner])
    c_none = _corr(unwarp(tilted_raw)[inner], level[inner])
    c_wrong = _corr(unwarp(tilted_raw, -roll, -pitch)[inner], level[inner])
    assert c_comp > 0.98, (c_comp, c_none)   # measured 0.994 against 0.59-0.64
    assert c_comp - c_none > 0.3 and c_none > c_wrong
    # and swapping roll for pitch (a mount or axis mix-up) is no compensation either
    if roll_deg == 0 or pitch_deg == 0:
        c_swap = _corr(unwarp(tilted_raw, pitch, roll)[inner], level[inner])
        assert c_comp - c_swap > 0.3


def test_the_horizon_of_a_tilted_frame_comes_back_level(forest: World, renderer: Renderer
                                                        ) -> None:
    """Per column, the rows around the horizon of the compensated panorama sit where the level
    one has them: the best vertical shift is 0 (within 1 row) in at least 95% of the columns
    that have structure, where the uncompensated one moves by up to 5 deg / 0.3 = 17 rows."""
    unwarp = Unwarper(renderer.lens)
    level = unwarp(renderer.raw(_pose(forest, 0.0, 0.0))).astype(float)
    raw = renderer.raw(_pose(forest, 4.0, -3.0))
    shifts = {}
    for name, pano in (("comp", unwarp(raw, math.radians(4.0), math.radians(-3.0))),
                       ("none", unwarp(raw))):
        p = pano.astype(float)
        out = []
        for col in range(0, 1800, 30):
            ref = level[60:141, col]
            if ref.std() < 3:
                continue
            costs = [np.abs(p[60 + k:141 + k, col] - ref).mean() for k in range(-20, 21)]
            out.append(int(np.argmin(costs)) - 20)
        shifts[name] = np.array(out)
    assert len(shifts["comp"]) > 30
    assert np.mean(np.abs(shifts["comp"]) <= 1) >= 0.95, shifts["comp"]
    assert np.abs(shifts["none"]).max() >= 12


@pytest.mark.parametrize("mount_deg", [0.0, 30.0, -75.0])
def test_signs_by_hand_pitch_and_roll(mount_deg: float) -> None:
    """Without the shared rotation: nose up by t, the level horizon straight ahead of the body
    is seen t below the camera's horizon; right wing down by t, the level horizon on the
    body's right is seen t above it; each at the camera azimuth of that body direction (body
    azimuth - mount)."""
    lens = default_lens(540, output_rows=201, output_cols=1800).with_changes(
        yaw_offset_deg=mount_deg)
    unwarp = Unwarper(lens)
    t = math.radians(5.0)
    horizon_row = 100  # elevation 0
    for roll, pitch, body_az_deg, seen_el in ((0.0, t, 0.0, -t), (t, 0.0, 90.0, t),
                                              (0.0, t, 180.0, t), (t, 0.0, -90.0, -t)):
        rel_deg = body_az_deg - mount_deg    # gaze-relative azimuth of that body direction
        col = int(round((rel_deg % 360.0) * 5 + 900)) % 1800
        maps = unwarp.maps(roll, pitch)
        win = maps.window
        x = float(maps.map1[horizon_row, col, 0] + win[1].start) + \
            (maps.map2[horizon_row, col] % 32) / 32.0
        y = float(maps.map1[horizon_row, col, 1] + win[0].start) + \
            (maps.map2[horizon_row, col] // 32) / 32.0
        az, el = lens.ray_from_pixel(x, y)
        assert float(el) == pytest.approx(seen_el, abs=math.radians(0.08))
        assert math.degrees(float(az)) == pytest.approx(rel_deg if rel_deg <= 180
                                                        else rel_deg - 360, abs=0.1)


def test_zero_attitude_is_the_level_unwarp_bit_for_bit(renderer: Renderer,
                                                       forest: World) -> None:
    unwarp = Unwarper(renderer.lens)
    raw = renderer.raw(_pose(forest, 0.0, 0.0))
    assert unwarp.maps(0.0, 0.0) is unwarp.maps()
    assert np.array_equal(unwarp(raw, 0.0, 0.0), unwarp(raw))
    assert np.array_equal(unwarp(raw, -0.0, 0.0), unwarp(raw))
    # and the level path is the calibration's maps as they were: the whole frame remapped
    map1, map2 = cv2.convertMaps(*renderer.lens.panorama_maps(), cv2.CV_16SC2)
    before = cv2.remap(to_gray(raw), map1, map2, cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
    assert np.array_equal(unwarp(raw), before)


@pytest.mark.parametrize("roll_deg, pitch_deg", [(5.0, 0.0), (-2.0, 7.0), (12.0, -9.0)])
def test_the_grid_maps_follow_every_pixels_turned_ray(roll_deg: float, pitch_deg: float
                                                      ) -> None:
    """The fast maps (rays turned on a 4-pixel grid, upsampled) against every panorama
    pixel's ray turned exactly (LensModel.tilted_panorama_maps): within 0.03 px."""
    from homing.deploy.unwarp import _TiltGrid

    lens = default_lens(1080).with_changes(yaw_offset_deg=20.0)
    roll, pitch = math.radians(roll_deg), math.radians(pitch_deg)
    fx, fy = _TiltGrid.of(lens).maps(lens, roll, pitch)
    ex, ey = lens.tilted_panorama_maps(level_from_camera(roll, pitch, math.radians(20.0)).T)
    assert np.hypot(fx - ex, fy - ey).max() < 0.03


def test_vector_pixels_are_the_ray_pixels() -> None:
    lens = default_lens(540).with_changes(profile=(0.0, 0.8, 0.2), yaw_offset_deg=10.0)
    rng = np.random.default_rng(3)
    az = rng.uniform(-math.pi, math.pi, 500)
    el = rng.uniform(math.radians(-29.9), math.radians(29.9), 500)
    v = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])
    x, y = lens.pixel_from_camera_vector(v)
    rx, ry = lens.pixel_from_ray(az, el)
    np.testing.assert_allclose(x, rx, atol=1e-9)
    np.testing.assert_allclose(y, ry, atol=1e-9)
    # beyond the range: the rim's pixel (clamped), not NaN
    above = np.array([[1.0], [0.0], [-math.tan(math.radians(40.0))]])
    cx, cy = lens.pixel_from_camera_vector(above)
    rimx, rimy = lens.pixel_from_ray(0.0, math.radians(30.0))
    assert float(cx[0]) == pytest.approx(float(rimx)) and float(cy[0]) == pytest.approx(
        float(rimy))


def test_a_gray_and_a_bgr_frame_give_the_same_compensated_panorama(renderer: Renderer,
                                                                   forest: World) -> None:
    unwarp = Unwarper(renderer.lens)
    raw = renderer.raw(_pose(forest, 2.0, 3.0))
    r, p = math.radians(2.0), math.radians(3.0)
    assert np.array_equal(unwarp(raw, r, p), unwarp(to_gray(raw), r, p))


def test_a_non_finite_attitude_is_refused(renderer: Renderer) -> None:
    with pytest.raises(ValueError, match="finite"):
        Unwarper(renderer.lens).maps(float("nan"), 0.0)
