"""Fixtures of the export tests: a synthetic learning flight (export_synth.py), a BearingNet
trained on it for a few hundred steps, and its fp32 and int8 exports."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from export_synth import (  # noqa: E402
    LENS,
    TRAIN_SAMPLES,
    grid_positions,
    landmark_panorama,
    raw_frame,
)

from homing.deploy.dataset import PanoramaDataset  # noqa: E402


@pytest.fixture(scope="session")
def dataset() -> PanoramaDataset:
    pos = grid_positions()
    yaws = np.radians(np.arange(len(pos)) * 23.0)
    panos = np.stack([landmark_panorama(tuple(p), float(y)) for p, y in zip(pos, yaws,
                                                                            strict=True)])
    return PanoramaDataset(panos, pos, yaws, (0.0, 0.0))


@pytest.fixture(scope="session")
def trained_state(dataset: PanoramaDataset) -> dict[str, np.ndarray]:
    from homing.train.training import PRESETS, TrainConfig, train

    net = train(dataset, TrainConfig(preset=PRESETS["fast"], seed=1,
                                     max_samples=TRAIN_SAMPLES)).model
    return {k: v.detach().numpy().copy() for k, v in net.state_dict().items()}


@pytest.fixture(scope="session")
def exported(tmp_path_factory: pytest.TempPathFactory, dataset: PanoramaDataset,
             trained_state: dict[str, np.ndarray]) -> dict[str, dict]:
    """{'fp32': summary, 'int8': summary}, each with its model 'path'."""
    from homing.train.export import export_onnx

    root = tmp_path_factory.mktemp("export")
    out = {}
    for name, int8 in (("fp32", False), ("int8", True)):
        out[name] = export_onnx(trained_state, LENS, root / f"{name}.onnx", dataset=dataset,
                                training={"source": "tests", "seed": 1}, int8=int8,
                                calib_samples=128, eval_gaze_step_deg=15)
    (root / "summaries.json").write_text(json.dumps(out))
    return out


@pytest.fixture(scope="session")
def flight_run(tmp_path_factory: pytest.TempPathFactory, trained_state: dict[str, np.ndarray]
               ) -> Path:
    """A homing-train-like run folder whose summary names a flight folder of raw frames."""
    import torch

    from homing.deploy.formats.calib import calibration_hash, save_calibration
    from homing.deploy.formats.learning_flight import FlightMeta, FlightPose, FlightWriter

    root = tmp_path_factory.mktemp("flightrun")
    pos = grid_positions()[::3]  # 6 locations keep the unwarp of the frames quick
    with FlightWriter(root / "flight", FlightMeta(lens=LENS, nest_ned_m=(0.0, 0.0))) as w:
        for i, (n, e) in enumerate(pos):
            yaw = math.radians(31.0 * i)
            w.append(raw_frame(LENS, landmark_panorama((n, e), yaw)),
                     FlightPose(float(i), float(n), float(e), -1.89, yaw, "test"))
    run = root / "run"
    run.mkdir()
    torch.save({k: torch.from_numpy(v) for k, v in trained_state.items()}, run / "model.pt")
    save_calibration(LENS, run / "calib.yaml")
    (run / "summary.json").write_text(json.dumps({
        "flight": str(root / "flight"), "preset": "fast", "seed": 1, "exclude_radius_m": 0.05,
        "train_error_deg_mean": 12.5, "epoch_losses": [0.3, 0.2],
        "final_loss": 0.029263842850923538, "torch": "2.13.0+cpu",
        "calibration_hash": calibration_hash(LENS)}))
    return run
