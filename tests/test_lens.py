"""The lens model both ways, its refusals, the calibration file and the unwarp."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from homing.deploy.conventions import GAZE_COLUMN, PANO_COLS, PANO_ROWS
from homing.deploy.formats.calib import (
    CalibrationError,
    calibration_hash,
    dict_from_lens,
    lens_from_dict,
    load_calibration,
    save_calibration,
)
from homing.deploy.lens import LensError, LensModel
from homing.deploy.unwarp import FrameError, Unwarper, unwarp_naive

LENSES = [
    LensModel(1080, 1080, 540.0, 540.0, 250.0, 530.0),
    LensModel(2592, 1944, 1335.2, 1191.7, 280.0, 575.0, -25.0, 35.0,
              profile=(0.0, 1.3, -0.3), flip=False, yaw_offset_deg=12.0),
]


@pytest.mark.parametrize("lens", LENSES)
def test_pixel_ray_pixel_round_trip_within_5_hundredths_px(lens: LensModel) -> None:
    rng = np.random.default_rng(0)
    r = rng.uniform(lens.radius_inner_px, lens.radius_outer_px, 20000)
    phi = rng.uniform(-math.pi, math.pi, 20000)
    x = lens.center_x_px + r * np.cos(phi)
    y = lens.center_y_px + r * np.sin(phi)
    az, el = lens.ray_from_pixel(x, y)
    x2, y2 = lens.pixel_from_ray(az, el)
    assert np.max(np.hypot(x2 - x, y2 - y)) < 0.05


def test_rims_are_the_top_and_bottom_rows() -> None:
    lens = LENSES[0]
    map_x, map_y = lens.panorama_maps()
    r = np.hypot(map_x - lens.center_x_px, map_y - lens.center_y_px)
    np.testing.assert_allclose(r[0], lens.radius_inner_px, atol=1e-3)
    np.testing.assert_allclose(r[-1], lens.radius_outer_px, atol=1e-3)


@pytest.mark.parametrize("flip", [True, False])
def test_gaze_column_is_straight_up_and_flip_sets_the_sense(flip: bool) -> None:
    lens = LENSES[0].with_changes(flip=flip)
    map_x, map_y = lens.panorama_maps()
    assert map_x[50, GAZE_COLUMN] == pytest.approx(lens.center_x_px, abs=1e-3)
    assert map_y[50, GAZE_COLUMN] < lens.center_y_px
    # 90 degrees clockwise of the gaze: image right without the mirror, left with it.
    right_of_centre = bool(map_x[50, GAZE_COLUMN + 450] > lens.center_x_px)
    assert right_of_centre is (not flip)


@given(st.floats(-math.pi, math.pi), st.floats(-0.43, 0.6))
@settings(max_examples=200)
def test_ray_pixel_ray_round_trip(az: float, el: float) -> None:
    lens = LENSES[1]
    x, y = lens.pixel_from_ray(az, el)
    az2, el2 = lens.ray_from_pixel(x, y)
    assert math.cos(az2 - az) == pytest.approx(1.0, abs=1e-9)
    assert float(el2) == pytest.approx(el, abs=1e-7)


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"center_x_px": 2000.0}, "center"),
        ({"radius_outer_px": 700.0}, "radius_outer"),
        ({"radius_inner_px": 600.0}, "radius_inner"),
        ({"profile": (0.0, 2.0, -1.0 - 1e-3)}, "profile"),
        ({"profile": (0.0, -1.0, 2.0)}, "profile"),
        ({"elevation_min_deg": 40.0}, "elevation_deg"),
        ({"image_width_px": 0}, "image_size"),
    ],
)
def test_bad_parameters_are_refused_naming_the_field(changes: dict, field: str) -> None:
    with pytest.raises(LensError, match=field):
        LENSES[0].with_changes(**changes)


def test_calibration_round_trips_through_yaml(tmp_path: Path) -> None:
    path = tmp_path / "calib.yaml"
    save_calibration(LENSES[1], path)
    assert load_calibration(path) == LENSES[1]
    doc = yaml.safe_load(path.read_text())
    for key in ("schema_version", "center", "radius_inner", "radius_outer", "image_size",
                "profile", "elevation_deg", "flip", "yaw_offset_deg"):
        assert key in doc


def test_hash_follows_the_panorama_not_the_mount() -> None:
    lens = LENSES[0]
    assert calibration_hash(lens) == calibration_hash(lens.with_changes(yaw_offset_deg=30.0))
    assert calibration_hash(lens) != calibration_hash(lens.with_changes(center_x_px=541.0))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("center"), "missing required key 'center'"),
        (lambda d: d.update(center=[1, "x"]), "'center' must hold numbers"),
        (lambda d: d.update(radius_inner=float("nan")), "'radius_inner' must be a finite"),
        (lambda d: d.update(schema_version=9), "'schema_version' 9"),
        (lambda d: d.update(flip="yes"), "'flip' must be true or false"),
        (lambda d: d.update(colour=1), "unknown key"),
        (lambda d: d.update(center=[5000, 540]), "center"),
    ],
)
def test_bad_calibration_documents_name_file_and_field(tmp_path: Path, edit, message) -> None:
    doc = dict_from_lens(LENSES[0])
    edit(doc)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(CalibrationError, match=message) as info:
        load_calibration(path)
    assert str(path) in str(info.value)


def test_unreadable_calibration_files(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="no such calibration file"):
        load_calibration(tmp_path / "absent.yaml")
    (tmp_path / "junk.yaml").write_text("center: [1, 2\n")
    with pytest.raises(CalibrationError, match="not valid YAML"):
        load_calibration(tmp_path / "junk.yaml")
    with pytest.raises(CalibrationError, match="expected a mapping"):
        lens_from_dict([1, 2, 3])


def _textured_frame(lens: LensModel, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (lens.image_height_px // 8, lens.image_width_px // 8))
    import cv2

    return cv2.resize(small.astype(np.uint8), (lens.image_width_px, lens.image_height_px),
                      interpolation=cv2.INTER_CUBIC)


@pytest.mark.parametrize("lens", LENSES)
def test_fixed_point_unwarp_matches_the_naive_reference(lens: LensModel) -> None:
    frame = _textured_frame(lens)
    fast = Unwarper(lens)(frame)
    slow = unwarp_naive(lens, frame)
    assert fast.shape == (PANO_ROWS, PANO_COLS) and fast.dtype == np.uint8
    diff = np.abs(fast.astype(int) - slow.astype(int))
    assert diff.mean() < 0.6 and diff.max() <= 8


def test_unwarp_of_bgr_equals_unwarp_of_gray() -> None:
    import cv2

    lens = LENSES[0]
    bgr = np.dstack([_textured_frame(lens, s) for s in (1, 2, 3)])
    unwarp = Unwarper(lens)
    np.testing.assert_array_equal(unwarp(bgr), unwarp(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)))


@pytest.mark.parametrize("lens", [*LENSES, LensModel(640, 480, 300.0, 250.0, 110.0, 229.0)])
def test_pipeline_panorama_of_bgr_is_the_unwarp_of_the_whole_gray_frame(lens: LensModel) -> None:
    """The pipeline converts only the window the unwarp reads; bit-identical to converting the
    whole frame first (the last lens's annulus reaches the frame's edge: border taps agree)."""
    import cv2

    from homing.deploy.pipeline import Pipeline

    bgr = np.dstack([_textured_frame(lens, s) for s in (4, 5, 6)])
    whole_gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    pano = Pipeline(lens, engine=None).panorama(bgr, timings := {})  # type: ignore[arg-type]
    np.testing.assert_array_equal(pano, Unwarper(lens)(whole_gray))
    np.testing.assert_array_equal(pano, Unwarper(lens)(bgr))
    assert set(timings) == {"gray", "unwarp"}


def test_unwarp_puts_a_marked_azimuth_where_the_conventions_say() -> None:
    """A bright spoke painted at 30 degrees clockwise of forward lands at column 900 + 150."""
    lens = LENSES[0]
    frame = np.zeros((1080, 1080), np.uint8)
    r = np.linspace(lens.radius_inner_px, lens.radius_outer_px, 2000)
    for daz in np.linspace(-0.4, 0.4, 9):
        # Paint along the radius at that azimuth (every elevation).
        xs, ys = lens.pixel_from_ray(np.full_like(r, math.radians(30 + daz)),
                                     np.linspace(-0.5, 0.5, r.size))
        frame[np.rint(ys).astype(int), np.rint(xs).astype(int)] = 255
    pano = Unwarper(lens)(frame)
    assert abs(int(np.argmax(pano[100])) - (GAZE_COLUMN + 150)) <= 1


@pytest.mark.parametrize(
    ("frame", "message"),
    [
        (np.zeros((1080, 1080), np.float32), "dtype"),
        (np.zeros((720, 1280), np.uint8), "1280 x 720 px but the calibration is for 1080 x 1080"),
        (np.zeros((1080, 1080, 4), np.uint8), "shape"),
    ],
)
def test_wrong_frames_get_a_clear_error(frame: np.ndarray, message: str) -> None:
    with pytest.raises(FrameError, match=message):
        Unwarper(LENSES[0])(frame)
