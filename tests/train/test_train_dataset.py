"""The training set: labels against hand-computed cases, gaze rolls that agree with them,
exclusion of the nest, label noise and seeded shuffling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from homing.deploy import conventions as cv
from homing.deploy.dataset import DatasetError, PanoramaDataset
from homing.deploy.formats.learning_flight import FlightMeta, FlightPose, FlightWriter, read_flight
from homing.sitl.patterns import grid_offsets, spiral_offsets


def _blank(n: int) -> np.ndarray:
    return np.zeros((n, cv.PANO_ROWS, cv.PANO_COLS), np.uint8)


def test_labels_match_the_shared_hand_computed_cases(conventions_vectors) -> None:
    east0, north0 = conventions_vectors["nest_enu_m"]
    for case in conventions_vectors["relative_home_vector"]:
        east, north = case["position_enu_m"]
        roll = 37  # a recorded yaw 37 degrees short of the gaze, made up by the roll
        yaw = math.radians(case["gaze_yaw_deg"] - roll)
        ds = PanoramaDataset(_blank(1), [[north, east]], [yaw], (north0, east0))
        np.testing.assert_allclose(ds.label(roll), case["network_target"], atol=1e-6)


def test_labels_by_hand_with_mount_offset() -> None:
    # 3 m north of the nest: home is due south. Yaw 0 + 0 deg roll: home is behind (-1, 0).
    # Roll 90 (gaze east): south is 90 deg clockwise, to the right (0, 1).
    # A camera mounted 30 deg right of the body, body yaw 60 -> gaze 90 as well at roll 0.
    ds = PanoramaDataset(_blank(2), [[3.0, 0.0], [3.0, 0.0]], [0.0, math.radians(60.0)],
                         (0.0, 0.0), mount_offset_rad=math.radians(30.0))
    # location 0 is seen with gaze 30 (yaw 0 + mount 30): south is 150 deg clockwise
    assert ds.label(0) == pytest.approx([math.cos(math.radians(150)),
                                         math.sin(math.radians(150))], abs=1e-6)
    assert ds.label(360) == pytest.approx([0.0, 1.0], abs=1e-6)  # location 1, gaze 90
    assert ds.label(360 + 90) == pytest.approx([1.0, 0.0], abs=1e-6)  # gaze 180: home ahead
    ds0 = PanoramaDataset(_blank(1), [[3.0, 0.0]], [0.0], (0.0, 0.0))
    assert ds0.label(0) == pytest.approx([-1.0, 0.0], abs=1e-6)  # gaze north, home south
    assert ds0.label(90) == pytest.approx([0.0, 1.0], abs=1e-6)  # gaze east, home right
    assert ds0.label(180) == pytest.approx([1.0, 0.0], abs=1e-6)  # gaze south, home ahead
    assert ds0.label(270) == pytest.approx([0.0, -1.0], abs=1e-6)  # gaze west, home left


def test_labels_equal_relative_home_vector_everywhere() -> None:
    offsets = grid_offsets(4.0, 1.0) + [0.3, -0.2]
    yaws = np.linspace(-3, 3, len(offsets))
    nest = np.array([10.0, 20.0])
    ds = PanoramaDataset(_blank(len(offsets)), offsets + nest, yaws, nest,
                         mount_offset_rad=0.4)
    loc, k = ds.location_and_roll(np.arange(len(ds)))
    gaze = cv.gaze_yaw_rad(ds.yaws_rad[loc] + np.radians(k), 0.4)
    expected = cv.relative_home_vector(cv.enu_from_ned(ds.positions_ned_m[loc]),
                                       cv.enu_from_ned(nest), gaze)
    np.testing.assert_allclose(ds.labels, expected, atol=1e-6)


def _world_panorama(home_bearing_rad: float, gaze_rad: float) -> np.ndarray:
    """A view whose only feature is a bright band in the direction of home."""
    world_az = gaze_rad + np.radians(cv.relative_azimuth_deg(np.arange(cv.PANO_COLS)))
    d = np.degrees(np.asarray(cv.wrap_angle(world_az - home_bearing_rad)))
    row = 255.0 * np.exp(-0.5 * (d / 2.0) ** 2)
    return np.repeat(np.rint(row).astype(np.uint8)[None, :], cv.PANO_ROWS, axis=0)


def test_rolled_views_show_home_where_the_label_says() -> None:
    rng = np.random.default_rng(4)
    positions = rng.uniform(-5, 5, size=(6, 2))
    yaws = rng.uniform(-math.pi, math.pi, size=6)
    mount = math.radians(-20.0)
    bearings = np.arctan2(-positions[:, 1], -positions[:, 0])  # (north, east) towards (0, 0)
    panos = np.stack([_world_panorama(b, cv.gaze_yaw_rad(y, mount))
                      for b, y in zip(bearings, yaws, strict=True)])
    ds = PanoramaDataset(panos, positions, yaws, (0.0, 0.0), mount_offset_rad=mount)
    for i in rng.integers(0, len(ds), size=40):
        view, label = ds[int(i)]
        seen_deg = cv.relative_azimuth_deg(int(np.argmax(view[0])))
        label_deg = math.degrees(math.atan2(label[1], label[0]))
        assert abs(cv.wrap_angle(math.radians(seen_deg - label_deg))) < math.radians(0.3)


def test_nest_and_close_locations_are_excluded() -> None:
    offsets = grid_offsets()
    ds = PanoramaDataset(_blank(100), offsets, np.zeros(100), (0.0, 0.0))
    assert ds.num_locations == 99 and len(ds) == 35_640
    assert ds.excluded_ids.tolist() == [55]  # index 5 north, 5 east: offset (0, 0)
    spiral = spiral_offsets()
    ds = PanoramaDataset(_blank(len(spiral)), spiral, np.zeros(len(spiral)), (0.0, 0.0))
    assert len(ds) == 35_640 and ds.excluded_ids.tolist() == [0]
    ds = PanoramaDataset(_blank(100), offsets, np.zeros(100), (0.0, 0.0), exclude_radius_m=1.0)
    assert ds.num_locations == 95  # the nest and its four neighbours at 1 m
    with pytest.raises(DatasetError, match="no location is farther than 10 m"):
        PanoramaDataset(_blank(100), offsets, np.zeros(100), (0.0, 0.0), exclude_radius_m=10)


def test_label_noise_is_seeded_and_has_the_asked_sigma() -> None:
    offsets = grid_offsets(4.0, 1.0)
    args = (_blank(len(offsets)), offsets, np.zeros(len(offsets)), (0.3, 0.3))
    clean = PanoramaDataset(*args)
    a = PanoramaDataset(*args, label_noise_deg=10.0, seed=3)
    b = PanoramaDataset(*args, label_noise_deg=10.0, seed=3)
    c = PanoramaDataset(*args, label_noise_deg=10.0, seed=4)
    assert np.array_equal(a.labels, b.labels) and not np.array_equal(a.labels, c.labels)
    dev = np.degrees(np.asarray(cv.wrap_angle(
        np.arctan2(a.labels[:, 1], a.labels[:, 0]) - clean.true_angles_rad())))
    assert abs(dev.mean()) < 0.5 and dev.std() == pytest.approx(10.0, rel=0.05)
    np.testing.assert_allclose(np.hypot(a.labels[:, 0], a.labels[:, 1]), 1.0, atol=1e-6)


def test_shuffling_is_a_seeded_permutation() -> None:
    ds = PanoramaDataset(_blank(3), [[1, 0], [0, 1], [1, 1]], np.zeros(3), (0, 0), seed=5)
    o1, o2, o3 = ds.shuffled_order(), ds.shuffled_order(5), ds.shuffled_order(6)
    assert np.array_equal(o1, o2) and not np.array_equal(o1, o3)
    assert sorted(o1.tolist()) == list(range(len(ds)))
    assert not np.array_equal(o1, np.arange(len(ds)))


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(DatasetError, match="uint8"):
        PanoramaDataset(np.zeros((1, 201, 1800)), [[1, 0]], [0], (0, 0))
    with pytest.raises(DatasetError, match=r"\(N, 2\) positions"):
        PanoramaDataset(_blank(2), [[1, 0]], [0, 0], (0, 0))
    with pytest.raises(DatasetError, match="label_noise_deg"):
        PanoramaDataset(_blank(1), [[1, 0]], [0], (0, 0), label_noise_deg=-1)


def test_from_flight_unwarps_each_frame_with_the_flights_calibration(
        tmp_path, small_lens, random_frame) -> None:
    from homing.deploy.unwarp import Unwarper

    lens = small_lens.with_changes(yaw_offset_deg=15.0)
    rng = np.random.default_rng(6)
    frames = [random_frame(rng) for _ in range(3)]
    poses = [(0.0, 0.0), (1.0, 0.0), (0.0, -2.0)]
    with FlightWriter(tmp_path / "f", FlightMeta(lens=lens, nest_ned_m=(0.0, 0.0))) as w:
        for t, (f, (n, e)) in enumerate(zip(frames, poses, strict=True)):
            w.append(f, FlightPose(float(t), n, e, -1.9, 0.25 * t, "test"))
    ds = PanoramaDataset.from_flight(read_flight(tmp_path / "f"))
    assert ds.location_ids.tolist() == [1, 2] and ds.excluded_ids.tolist() == [0]
    assert np.array_equal(ds.panoramas[1], Unwarper(lens)(frames[2]))
    assert ds.mount_offset_rad == pytest.approx(math.radians(15.0))
    # location (0, -2) is west of the nest: home is east; gaze = yaw 0.5 rad + 15 deg
    a = math.pi / 2 - (0.5 + math.radians(15.0))
    assert ds.label(360) == pytest.approx([math.cos(a), math.sin(a)], abs=1e-6)
