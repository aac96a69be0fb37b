"""The conventions of design.md, pinned by hand-checkable vectors and by properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from homing.deploy import conventions as cv

angles = st.floats(-20.0, 20.0, allow_nan=False)
positions = st.tuples(st.floats(-50, 50), st.floats(-50, 50))


def test_relative_home_vectors_match_the_shared_cases(conventions_vectors: dict) -> None:
    nest = conventions_vectors["nest_enu_m"]
    for case in conventions_vectors["relative_home_vector"]:
        gaze = math.radians(case["gaze_yaw_deg"])
        bearing = cv.home_bearing_rad(case["position_enu_m"], nest)
        assert cv.deg_from_rad(cv.wrap_angle(bearing)) == pytest.approx(
            cv.deg_from_rad(cv.wrap_angle(math.radians(case["home_bearing_deg"]))), abs=1e-6)
        a = cv.relative_home_angle(bearing, gaze)
        assert cv.deg_from_rad(a) == pytest.approx(case["relative_angle_deg"], abs=1e-6)
        np.testing.assert_allclose(cv.relative_home_vector(case["position_enu_m"], nest, gaze),
                                   case["network_target"], atol=1e-8)
        np.testing.assert_allclose(
            cv.relative_home_vector_paper(case["position_enu_m"], nest, gaze),
            case["paper_x_rel"], atol=1e-8)


def test_homing_steps_match_the_shared_cases(conventions_vectors: dict) -> None:
    for case in conventions_vectors["homing_step"]:
        new_yaw, target = cv.homing_step(case["position_ned_m"],
                                         math.radians(case["gaze_yaw_deg"]),
                                         math.radians(case["predicted_angle_deg"]),
                                         case["step_m"])
        expected_yaw = cv.wrap_angle(math.radians(case["new_yaw_deg"]))
        assert cv.angular_error_deg(new_yaw, expected_yaw) == pytest.approx(0.0, abs=1e-9)
        np.testing.assert_allclose(target, case["target_ned_m"], atol=1e-8)


def test_frames_match_the_shared_cases(conventions_vectors: dict) -> None:
    for case in conventions_vectors["frames"]:
        np.testing.assert_allclose(cv.ned_from_enu(case["enu_m"]), case["ned_m"])
        np.testing.assert_allclose(cv.enu_from_ned(case["ned_m"]), case["enu_m"])


def test_panorama_columns_match_the_shared_cases(conventions_vectors: dict) -> None:
    pano = conventions_vectors["panorama"]
    assert (cv.PANO_ROWS, cv.PANO_COLS, cv.GAZE_COLUMN) == (
        pano["rows"], pano["columns"], pano["gaze_column"])
    assert cv.DEG_PER_COLUMN == pano["deg_per_column"]
    for case in pano["azimuth_of_column"]:
        assert cv.relative_azimuth_deg(case["column"]) == case["relative_azimuth_deg"]
    for case in pano["turn_gaze_clockwise"]:
        assert cv.roll_shift_columns(case["degrees"]) == case["np_roll_shift"]


def test_wrap_interval_is_half_open() -> None:
    assert cv.wrap_angle(math.pi) == pytest.approx(math.pi)
    assert cv.wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert cv.wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert cv.wrap_angle(0.0) == 0.0


@given(angles)
def test_wrap_is_in_range_and_preserves_direction(a: float) -> None:
    w = cv.wrap_angle(a)
    assert -math.pi < w <= math.pi + 1e-12
    assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-9)
    assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-9)


@given(positions, positions, angles)
def test_paper_form_is_the_ned_form_swapped(p: tuple, nest: tuple, gaze: float) -> None:
    assume(math.dist(p, nest) >= 1e-3)   # at the nest the label is undefined
    ned_form = cv.relative_home_vector(p, nest, gaze)
    paper_form = cv.relative_home_vector_paper(p, nest, gaze)
    np.testing.assert_allclose(paper_form, ned_form[::-1], atol=1e-9)


@given(st.integers(-720, 720), positions, angles)
def test_rolling_the_view_and_rotating_its_label_commute(k: int, p: tuple, gaze: float) -> None:
    """Turning the gaze k degrees clockwise moves home k degrees anticlockwise in the view:
    the rolled panorama's column for home is the original's, shifted by -5k."""
    nest = (0.0, 0.0)
    assume(math.dist(p, nest) >= 1e-3)
    pano = np.arange(cv.PANO_COLS)[None, :].repeat(3, axis=0)
    a = cv.relative_home_angle(cv.home_bearing_rad(p, nest), gaze)
    a_rolled = cv.relative_home_angle(cv.home_bearing_rad(p, nest), gaze + math.radians(k))
    col = round(cv.column_of_relative_azimuth(cv.deg_from_rad(a))) % cv.PANO_COLS
    col_rolled = round(cv.column_of_relative_azimuth(cv.deg_from_rad(a_rolled))) % cv.PANO_COLS
    rolled = cv.roll_gaze(pano, k)
    # The content that the rolled view shows at home's column is what the original showed there.
    assert rolled[0, col_rolled] == pano[0, col]
    assert cv.angular_error_deg(a_rolled, a - math.radians(k)) == pytest.approx(0, abs=1e-9)


@given(st.floats(-math.pi, math.pi), st.floats(0.01, 2.0))
def test_predicted_angle_and_confidence_invert_the_target(a: float, scale: float) -> None:
    angle, conf = cv.predicted_angle(scale * cv.network_target(a))
    assert cv.angular_error_deg(angle, a) == pytest.approx(0, abs=1e-7)
    assert conf == pytest.approx(scale)


@given(positions, angles, st.floats(-math.pi, math.pi), st.floats(0.05, 2.0))
def test_a_homing_step_moves_step_m_along_the_new_yaw(
    p: tuple, gaze: float, a_hat: float, step: float
) -> None:
    new_yaw, target = cv.homing_step(p, gaze, a_hat, step)
    assert math.dist(target, p) == pytest.approx(step)
    assert cv.angular_error_deg(cv.bearing_rad(p, target), new_yaw) < 1e-6
    assert cv.angular_error_deg(new_yaw, gaze + a_hat) < 1e-9


@given(st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3))
def test_enu_ned_round_trip(v: list) -> None:
    np.testing.assert_allclose(cv.enu_from_ned(cv.ned_from_enu(v)), v)


def test_stepping_towards_home_reaches_it() -> None:
    """Following the true relative angle from any gaze walks straight home."""
    nest_enu = np.array([538.0, 573.0])
    pos_enu = np.array([541.0, 569.0])  # 5 m away
    gaze = 2.0
    for _ in range(20):
        a = cv.relative_home_angle(cv.home_bearing_rad(pos_enu, nest_enu), gaze)
        gaze, target_ne = cv.homing_step(cv.ned_from_enu(pos_enu), gaze, a)
        pos_enu = cv.enu_from_ned(target_ne)
    assert np.linalg.norm(pos_enu - nest_enu) < 1e-9


def test_gaze_adds_the_mounting_offset() -> None:
    assert cv.gaze_yaw_rad(math.radians(170), math.radians(20)) == pytest.approx(
        math.radians(-170))


def test_fractional_rolls_are_refused() -> None:
    with pytest.raises(ValueError, match="whole degrees"):
        cv.roll_gaze(np.zeros((2, 1800)), 1.5)  # type: ignore[arg-type]


def test_level_from_camera_by_hand() -> None:
    """Camera frame (forward, right, down) -> level frame at the gaze. Nose up by t: the
    body's forward axis points t above the horizon; right wing down by t: its right axis
    points t below it. With the camera mounted m to the right, its forward axis is the body's
    direction m: its pitch share is cos(m) t, its roll share sin(m) t."""
    from homing.deploy.conventions import level_from_camera

    t = math.radians(5.0)
    up = level_from_camera(0.0, t, 0.0) @ np.array([1.0, 0.0, 0.0])
    assert up == pytest.approx([math.cos(t), 0.0, -math.sin(t)])          # down < 0: up
    right = level_from_camera(t, 0.0, 0.0) @ np.array([0.0, 1.0, 0.0])
    assert right == pytest.approx([0.0, math.cos(t), math.sin(t)])        # down > 0
    m = math.radians(90.0)   # camera looks along the right wing: roll tips its gaze down
    gaze = level_from_camera(t, 0.0, m) @ np.array([1.0, 0.0, 0.0])
    assert gaze == pytest.approx([math.cos(t), 0.0, math.sin(t)])
    gaze = level_from_camera(0.0, t, m) @ np.array([1.0, 0.0, 0.0])       # pitch: sideways
    assert gaze == pytest.approx([1.0, 0.0, 0.0])
    assert level_from_camera(0.0, 0.0, 0.7) == pytest.approx(np.eye(3))
    r = level_from_camera(0.03, -0.05, 0.4)
    assert r @ r.T == pytest.approx(np.eye(3)) and np.linalg.det(r) == pytest.approx(1.0)
