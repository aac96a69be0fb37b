"""`homing-sitl run --conditions`: the camera process streams frames under the conditions."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from homing.deploy.formats.truth import read_truth
from homing.sitl.conditions import load_conditions
from homing.sitl.process import SitlProcess
from homing.sitl.render import CameraPose, Renderer, default_lens
from homing.sitl.world import build_world

pytestmark = pytest.mark.slow
SIZE = 160


@pytest.mark.timeout(120)
def test_the_camera_stream_is_rendered_under_the_given_conditions() -> None:
    with SitlProcess("--conditions", "overcast", world="landmarks", peers=1,
                     camera_size=SIZE, camera_fps=10.0) as sitl:
        cap = cv2.VideoCapture(sitl.camera_url)
        try:
            assert cap.isOpened()
            for _ in range(3):
                ok, frame = cap.read()
                assert ok
        finally:
            cap.release()
        assert sitl.stop() == 0
        truth = read_truth(sitl.truth_path)[-1]
    world = build_world("landmarks", seed=1)
    pose = CameraPose(truth.east_m, truth.north_m, math.radians(truth.yaw_deg),
                      truth.height_above_terrain_m)

    def error(conditions: str) -> float:
        r = Renderer(world, default_lens(SIZE), conditions=load_conditions(conditions))
        return float(np.abs(frame.astype(float) - r.raw(pose).astype(float)).mean())

    assert error("overcast") < 4.0 and error("clear") > 2.5 * error("overcast")  # (JPEG 90)
