"""Training: the patch engine computes what the plain autograd loop computes; runs are
deterministic for a seed; a small run learns the home direction far better than a constant."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from homing.deploy import conventions as cv
from homing.deploy.dataset import PanoramaDataset
from homing.sitl.patterns import grid_offsets
from homing.train.model import FEATURE_SHAPE, INPUT_SHAPE, BearingNet, parameter_count
from homing.train.training import (
    PRESETS,
    PatchBank,
    Preset,
    TrainConfig,
    TrainError,
    _col2im_conv2,
    angular_errors_deg,
    predict_samples,
    train,
)


def test_the_paper_network_has_11010_parameters_and_a_4x12x112_map() -> None:
    net = BearingNet()
    assert parameter_count(net) == 11_010
    x = torch.zeros(1, *INPUT_SHAPE)
    assert tuple(net.features(x).shape[1:]) == FEATURE_SHAPE == (4, 12, 112)
    assert tuple(net(x).shape) == (1, 2)


def test_patch_views_are_the_rolled_panorama(random_dataset) -> None:
    bank = PatchBank(random_dataset.panoramas)
    for loc, k in [(0, 0), (1, 1), (2, 359), (3, 180), (1, 77)]:
        view = torch.from_numpy(random_dataset.view(loc * 360 + k)).float()
        unfolded = torch.nn.functional.unfold(view[None, None], 5, stride=4)[0]  # (25, 22450)
        assert torch.equal(bank.patches_u8(loc, k).reshape(25, -1).float(), unfolded)


def test_col2im_matches_fold() -> None:
    g = torch.randn(3, 2 * 25, 12 * 112, dtype=torch.float64)
    expected = torch.nn.functional.fold(g, (50, 449), 5, stride=4)
    got = _col2im_conv2(g.view(3, 2, 5, 5, 12, 112), torch.full((3, 2, 50, 449), 7.0,
                                                                  dtype=torch.float64))
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("batch", [1, 3])
def test_fast_path_equals_the_plain_loop(random_dataset, batch: int) -> None:
    preset = Preset("t", batch_size=batch, lr=9e-4, epochs=1)
    runs = {engine: train(random_dataset, TrainConfig(preset=preset, seed=4, engine=engine,
                                                      max_samples=40 * batch))
            for engine in ("autograd", "patches")}
    ref, fast = runs["autograd"], runs["patches"]
    assert ref.samples_seen == fast.samples_seen == 40 * batch
    np.testing.assert_allclose(fast.step_losses, ref.step_losses, rtol=1e-4, atol=1e-6)
    moved = 0.0
    for (name, a), b in zip(ref.model.state_dict().items(), fast.model.state_dict().values(),
                            strict=True):
        torch.testing.assert_close(b, a, rtol=0, atol=2e-6, msg=name)
        moved = max(moved, float((a - BearingNet().state_dict()[name]).abs().max()))
    assert moved > 1e-3  # the weights did move: the comparison is not of two fresh nets


def test_same_seed_same_weights_other_seed_other_weights(random_dataset) -> None:
    cfg = TrainConfig(preset=PRESETS["paper"], seed=7, max_samples=60)
    a, b = train(random_dataset, cfg), train(random_dataset, cfg)
    c = train(random_dataset, TrainConfig(preset=PRESETS["paper"], seed=8, max_samples=60))
    for x, y in zip(a.model.state_dict().values(), b.model.state_dict().values(), strict=True):
        assert torch.equal(x, y)
    assert not torch.equal(a.model.fc1.weight, c.model.fc1.weight)
    assert np.array_equal(a.step_losses, b.step_losses)


def test_bad_options_are_refused(random_dataset) -> None:
    with pytest.raises(TrainError, match="engine 'gpu'"):
        train(random_dataset, TrainConfig(engine="gpu"))
    with pytest.raises(TrainError, match="epochs must be > 0"):
        train(random_dataset, TrainConfig(epochs=0))


@pytest.mark.slow
def test_a_small_run_beats_a_constant_predictor_on_held_out_views(
        landmarks, render_synthetic) -> None:
    offsets = grid_offsets(5.0, 1.0)  # 25 points, 24 away from the nest: 8,640 samples
    panos = np.stack([render_synthetic(n, e, 0.0, landmarks) for n, e in offsets])
    data = PanoramaDataset(panos, offsets, np.zeros(len(offsets)), (0.0, 0.0))
    result = train(data, TrainConfig(preset=Preset("test", batch_size=8, lr=3e-3, epochs=1),
                                     seed=0))
    # held out: other places inside the grid, other gazes
    rng = np.random.default_rng(1)
    places = rng.uniform(-2.4, 1.9, size=(40, 2))
    places = places[np.hypot(places[:, 0], places[:, 1]) > 0.5]
    gazes = rng.uniform(-np.pi, np.pi, size=len(places))
    views = np.stack([render_synthetic(n, e, g, landmarks)
                      for (n, e), g in zip(places, gazes, strict=True)])
    held = PanoramaDataset(views, places, gazes, (0.0, 0.0))
    idx = np.arange(len(places)) * 360  # roll 0: the gaze the view was rendered with
    errors = angular_errors_deg(predict_samples(result.model, held, idx), held, idx)
    # the best constant answer, chosen with hindsight on these very views
    candidates = np.radians(np.arange(0, 360, 1.0))
    constant = min(float(np.mean(np.asarray(cv.angular_error_deg(
        c, held.true_angles_rad()[idx])))) for c in candidates)
    assert constant > 60.0
    assert errors.mean() < 35.0 and errors.mean() < constant / 2.5


def test_epochs_may_be_fractional_and_each_pass_is_reshuffled(random_dataset) -> None:
    one = PanoramaDataset(random_dataset.panoramas[:1], random_dataset.positions_ned_m[:1],
                          random_dataset.yaws_rad[:1], (0.0, 0.0))
    result = train(one, TrainConfig(preset=Preset("t", batch_size=32, lr=1e-3, epochs=2.5)))
    assert result.samples_seen == 900 and len(result.epoch_losses) == 3
    assert len(result.step_losses) == 12 + 12 + 6  # ceil(360 / 32) per pass, then 180 / 32
    assert not np.array_equal(one.shuffled_order(0), one.shuffled_order(1))
