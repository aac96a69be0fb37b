"""The recorder's pose interpolation and spacing, and its history of telemetry samples."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from homing.deploy.formats.learning_flight import FlightPose
from homing.deploy.pose_series import Sample, far_enough, interpolate
from homing.deploy.recorder import PoseHistory


def test_interpolation_is_linear_between_bracketing_samples() -> None:
    s = [Sample(0.0, (0.0, 10.0)), Sample(0.1, (1.0, 12.0)), Sample(0.2, (3.0, 12.0))]
    assert interpolate(s, 0.05, 0.25) == pytest.approx((0.5, 11.0))
    assert interpolate(s, 0.15, 0.25) == pytest.approx((2.0, 12.0))
    assert interpolate(s, 0.1004, 0.25) == (1.0, 12.0)          # on a sample
    assert interpolate(s, -0.01, 0.25) is None                  # before the first
    assert interpolate(s, 0.21, 0.25) is None                   # no sample after it yet
    assert interpolate(s, 0.15, 0.05) is None                   # a gap in the telemetry


def test_yaw_is_interpolated_along_the_shorter_arc() -> None:
    s = [Sample(0.0, (math.pi - 0.1,)), Sample(1.0, (-math.pi + 0.1,))]
    (yaw,) = interpolate(s, 0.5, 2.0, angle_index=0)
    assert abs(abs(yaw) - math.pi) < 1e-9                      # through south, not north
    (yaw,) = interpolate(s, 0.25, 2.0, angle_index=0)
    assert yaw == pytest.approx(math.pi - 0.05)


def test_min_spacing() -> None:
    a = FlightPose(0.0, 0.0, 0.0, -2.0, 0.0, "ekf")
    b = FlightPose(1.0, 0.3, 0.0, -2.0, 0.0, "ekf")
    assert far_enough(a, None, 0.5)
    assert not far_enough(b, a, 0.5)
    assert far_enough(b, a, 0.25)
    assert far_enough(b, a, 0.0)


@dataclass(frozen=True)
class Tel:
    t_s: float
    north_m: float | None
    east_m: float | None
    down_m: float | None
    yaw_rad: float | None
    position_t_s: float | None
    attitude_t_s: float | None


def test_history_interpolates_position_and_yaw_on_their_own_clocks() -> None:
    history = PoseHistory(vehicle=None)
    history.add(Tel(0.0, None, None, None, None, None, None))           # nothing heard yet
    history.add(Tel(1.00, 0.0, 0.0, -2.0, 0.0, 1.00, 0.98))
    history.add(Tel(1.01, 0.0, 0.0, -2.0, 0.0, 1.00, 0.98))             # same samples again
    history.add(Tel(1.05, 1.0, 2.0, -2.0, 0.4, 1.05, 1.03))
    assert len(history.positions) == 2 and len(history.yaws) == 2
    pose = history.pose_at(1.02)
    assert (pose.north_m, pose.east_m, pose.down_m) == pytest.approx((0.4, 0.8, -2.0))
    assert pose.yaw_rad == pytest.approx(0.32)                          # (1.02-0.98)/0.05
    assert pose.source == "ekf" and pose.t_s == 1.02
    assert history.pose_at(1.04) is None                                # yaw not bracketed
