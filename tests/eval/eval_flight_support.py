"""Small learning flights of noise frames and a run whose network's output is known, for the
--on-flight and baselines tests."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from homing.deploy.formats.calib import calibration_hash
from homing.deploy.formats.learning_flight import FlightMeta, FlightPose, FlightWriter
from homing.deploy.lens import LensModel
from homing.train.model import BearingNet

LENS = LensModel(image_width_px=240, image_height_px=240, center_x_px=119.5, center_y_px=119.5,
                 radius_inner_px=56.0, radius_outer_px=118.0, yaw_offset_deg=10.0)
OUTPUT_XY = (0.6, 0.8)  # the stub network's output everywhere: 53.13 deg right of the gaze
NEST = (1.0, -2.0)
GRID = [(NEST[0] + dn, NEST[1] + de) for dn in (-1.0, 0.0, 1.0) for de in (-1.0, 0.0, 1.0)]
SCATTER = [(1.7, -2.4), (-0.3, 0.9), (2.9, -3.3), (1.0, -2.02), (0.2, -1.1)]
YAWS_DEG = [0.3, 37.6, -101.5, 179.2, 64.49, -12.51, 90.0, 250.7, -44.4]


def write_flight(folder: Path, positions: list[tuple[float, float]], lens: LensModel = LENS
                 ) -> Path:
    rng = np.random.default_rng(7)
    with FlightWriter(folder, FlightMeta(lens=lens, nest_ned_m=NEST)) as writer:
        for i, (n, e) in enumerate(positions):
            frame = rng.integers(0, 256, (lens.image_height_px, lens.image_width_px),
                                 dtype=np.uint8)
            writer.append(frame, FlightPose(float(i), n, e, -1.89,
                                            math.radians(YAWS_DEG[i % len(YAWS_DEG)]), "test"))
    return folder


def stub_run(folder: Path, lens: LensModel = LENS) -> Path:
    """A run whose network outputs OUTPUT_XY for any view."""
    folder.mkdir()
    net = BearingNet()
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        net.fc1.bias.copy_(torch.atanh(torch.tensor(OUTPUT_XY)))
    torch.save(net.state_dict(), folder / "model.pt")
    (folder / "summary.json").write_text(json.dumps({
        "pattern": "spiral", "seed": 0, "exclude_radius_m": 0.05,
        "calibration_hash": calibration_hash(lens)}))
    return folder
