"""The onboard learner (deploy/learning.py, numpy) runs the recipe of homing-train (torch): the
same samples in the same order from the same start give the same weights, and its plateau
scheduler is torch's ReduceLROnPlateau."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from homing.deploy import conventions as cv
from homing.deploy.bearing_np import init_state
from homing.deploy.dataset import PanoramaDataset
from homing.deploy.learning import LearnConfig, Plateau, Preset, learn
from homing.train import training
from homing.train.export import torch_model


@pytest.fixture(scope="module")
def dataset() -> PanoramaDataset:
    rng = np.random.default_rng(8)
    panos = rng.integers(0, 256, (3, cv.PANO_ROWS, cv.PANO_COLS), dtype=np.uint8)
    positions = np.array([(1.0, 0.5), (-0.7, 1.2), (0.4, -1.5)])
    return PanoramaDataset(panos, positions, rng.uniform(-3, 3, 3), (0.0, 0.0),
                           mount_offset_rad=0.4)


@pytest.mark.parametrize("batch", [1, 4])
def test_numpy_and_torch_trainers_end_on_the_same_weights(dataset, monkeypatch, batch) -> None:
    preset = Preset("t", batch_size=batch, lr=9e-4, epochs=1)
    seed, samples = 3, 60
    mine = learn(dataset, LearnConfig(preset=preset, seed=seed, max_samples=samples))
    start = init_state(seed)
    monkeypatch.setattr(training, "make_model", lambda _seed: torch_model(start))
    theirs = training.train(dataset, training.TrainConfig(preset=preset, seed=seed,
                                                          max_samples=samples))
    ref = {k: v.detach().numpy() for k, v in theirs.model.state_dict().items()}
    for key, value in ref.items():
        # float32 sums in another order: a few ulps per step, over 60 Adam steps
        np.testing.assert_allclose(mine.state[key], value, rtol=0, atol=2e-6, err_msg=key)
    np.testing.assert_allclose(mine.step_losses, theirs.step_losses, rtol=1e-4, atol=1e-7)


def test_plateau_is_torchs_reduce_lr_on_plateau() -> None:
    rng = np.random.default_rng(0)
    losses = np.concatenate([np.linspace(10, 5, 8), 5 + rng.uniform(0, 0.01, 40),
                             np.linspace(5, 4, 5), 4 + rng.uniform(0, 1e-5, 30)])
    param = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.Adam([param], lr=0.1)
    ref = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.7, patience=3,
                                                     min_lr=1e-12, eps=1e-14)
    mine, lr = Plateau(factor=0.7, patience=3), 0.1
    for loss in losses:
        ref.step(float(loss))
        lr = mine.step(float(loss), lr)
        assert lr == pytest.approx(opt.param_groups[0]["lr"], rel=1e-12)
