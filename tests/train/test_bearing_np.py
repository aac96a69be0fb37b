"""deploy/bearing_np.py (the torch-free trainer) computes what training.py's torch patch engine
computes: the same gradients, the same Adam, the same weights after N steps, to float32 rounding.

Tolerances, measured by `python tests/train/bearing_np_agreement.py` (these tests' runs over
seeds 0-9, fused and non-fused Adam, one thread): after 48 bs-1 steps the largest weight
difference was 1.95e-7 and the 99.9 % quantile 2.2e-8 (1.5 ulp at |w| ~ 0.2), after 6 bs-8
steps 1.25e-7 and 9e-9, while the weights moved by > 5e-3. Fused and non-fused torch Adam are
equally close. The few weights beyond a few ulps are Adam's doing: its first steps move a weight
by lr * g / (|g| + eps), so a gradient of the order of eps = 1e-8 (fc1's g3 * a2, where a2 is
the tanh of a pre-activation near 0 whose last bits depend on the summation order) turns its
relative rounding error of ~1e-4 into lr * ~1e-4 = ~1e-7.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from homing.deploy import bearing_np as bn
from homing.deploy.dataset import PanoramaDataset
from homing.train.export import torch_model
from homing.train.model import BearingNet
from homing.train.training import (
    PRESETS,
    PatchBank,
    PatchEngine,
    Preset,
    make_optimizer,
    torch_settings,
)

WEIGHT_ATOL = 5e-7  # 2.5 x the worst of 40 measured runs (module docstring)
FEW_ULPS = 5e-8  # 99.9 % of the weights agree to this (measured: <= 2.2e-8)


def banks_of(data: PanoramaDataset) -> tuple[bn.PatchBank, PatchBank]:
    return bn.PatchBank(data.panoramas), PatchBank(data.panoramas)


@pytest.fixture(scope="module")
def data(random_dataset) -> PanoramaDataset:  # conftest's: 4 locations of random pixels
    return random_dataset


@pytest.fixture(scope="module")
def banks(data) -> tuple[bn.PatchBank, PatchBank]:
    return banks_of(data)


class Recorder:
    """Stands in for Adam: keeps the gradients, leaves the weights alone."""

    def step(self, grads: bn.State) -> None:
        self.grads = {k: v.copy() for k, v in grads.items()}


def train_both(data, banks, seed: int, steps: int, batch: int, fused: bool):
    """The numpy and the torch patch engine from the same init_state weights over the same
    samples; returns (numpy state, torch state, numpy losses, torch losses)."""
    state = bn.init_state(seed)
    start = {k: v.copy() for k, v in state.items()}
    order = data.shuffled_order(seed)[:steps * batch]
    locations, rolls = data.location_and_roll(order)
    with torch_settings(1):
        model = torch_model({k: v.copy() for k, v in state.items()}).train()
        optimizer, _ = make_optimizer(model, Preset("t", batch, PRESETS["paper"].lr, 1), fused)
        torch_engine = PatchEngine(model, banks[1], batch)
        engine, adam = bn.Engine(state, banks[0], batch), bn.Adam(state, PRESETS["paper"].lr)
        losses = np.empty((steps, 2))
        for s in range(steps):
            sl = slice(s * batch, (s + 1) * batch)
            losses[s, 0] = engine.step(locations[sl], rolls[sl], data.labels[order[sl]], adam)
            losses[s, 1] = float(torch_engine.step(locations[sl], rolls[sl],
                                                   torch.from_numpy(data.labels[order[sl]]),
                                                   optimizer))
    theirs = {k: v.numpy() for k, v in model.state_dict().items()}
    moved = max(float(np.abs(state[k] - start[k]).max()) for k in state)
    return state, theirs, losses, moved


def _assert_weights_agree(ours: bn.State, theirs: dict[str, np.ndarray]) -> None:
    diffs = []
    for name in bn.STATE_SHAPES:
        np.testing.assert_allclose(ours[name], theirs[name], rtol=0, atol=WEIGHT_ATOL,
                                   err_msg=name)
        diffs.append(np.abs(ours[name] - theirs[name]).ravel())
    assert np.quantile(np.concatenate(diffs), 0.999) <= FEW_ULPS


@pytest.mark.parametrize("fused", [True, False], ids=["fused", "foreach-free"])
def test_48_bs1_steps_give_the_torch_patch_engines_weights(data, banks, fused: bool) -> None:
    ours, theirs, losses, moved = train_both(data, banks, seed=3, steps=48, batch=1,
                                              fused=fused)
    _assert_weights_agree(ours, theirs)
    np.testing.assert_allclose(losses[:, 0], losses[:, 1], rtol=1e-5, atol=1e-7)
    assert moved > 1e-2  # the weights did move: not a comparison of two fresh nets


def test_batch_8_steps_give_the_torch_patch_engines_weights(data, banks) -> None:
    ours, theirs, losses, moved = train_both(data, banks, seed=5, steps=6, batch=8,
                                              fused=True)
    _assert_weights_agree(ours, theirs)
    np.testing.assert_allclose(losses[:, 0], losses[:, 1], rtol=1e-5, atol=1e-7)
    assert moved > 5e-3


@pytest.mark.parametrize("batch", [1, 3])
def test_gradients_are_autograds(data, banks, batch: int) -> None:
    state = bn.init_state(11)
    idx = np.array([5, 400, 1000, 1439])[:batch]
    locations, rolls = data.location_and_roll(idx)
    recorder = Recorder()
    loss = bn.Engine(state, banks[0], batch).step(locations, rolls, data.labels[idx], recorder)
    model = torch_model(state).train()
    views = torch.from_numpy(np.stack([data.view(int(i)) for i in idx])).float().div(255.0)
    with torch_settings(1):
        expected = F.mse_loss(model(views[:, None]), torch.from_numpy(data.labels[idx]))
        expected.backward()
    assert loss == pytest.approx(expected.item(), rel=1e-5)
    # measured: <= 5e-6 of each tensor's largest (conv1; torch's float32 convolution backward:
    # ours is within 5e-7 of float64 finite differences, tests/onboard)
    for name, param in model.named_parameters():
        g = param.grad.numpy()
        np.testing.assert_allclose(recorder.grads[name], g, rtol=0,
                                   atol=2e-5 * float(np.abs(g).max()), err_msg=name)


@pytest.mark.parametrize("fused", [True, False], ids=["fused", "foreach-free"])
def test_adam_is_torchs_adam(fused: bool) -> None:
    """The update alone, on the same gradients (of magnitudes 1e-9..1e-1, with an lr change
    half-way, as a scheduler's), flat and tensor by tensor. Against the fused kernel the weights
    and first moments are bit-identical here, the second moments but for the last few elements
    of each tensor, the kernel's scalar tail, which does not fuse (its length depends on the
    CPU's vector width: ulps allowed); the non-fused path takes torch.sqrt, whose result is not
    always correctly rounded (MKL), so its weights differ by up to 2 ulps."""
    rng = np.random.default_rng(0)
    grads = [{k: (rng.standard_normal(s) * 10.0 ** rng.uniform(-9, -1, s)).astype(np.float32)
              for k, s in bn.STATE_SHAPES.items()} for _ in range(60)]
    ulps = 1 if fused else 4
    for flat in (True, False):
        state = bn.init_state(2)
        state = state if flat else {k: v.copy() for k, v in state.items()}
        adam = bn.Adam(state, 9e-4)
        params = [torch.nn.Parameter(torch.from_numpy(v.copy())) for v in state.values()]
        optimizer = torch.optim.Adam(params, lr=9e-4, fused=fused or None)
        for i, g in enumerate(grads):
            if i == 30:
                adam.lr = optimizer.param_groups[0]["lr"] = 4e-4
            for p, v in zip(params, g.values(), strict=True):
                p.grad = torch.from_numpy(v)
            optimizer.step()
            adam.step(g)
        moments = adam.to_arrays()
        assert int(moments["adam.step"]) == 60
        for (name, ours), p in zip(state.items(), params, strict=True):
            theirs = p.detach().numpy()
            spacing = float(np.spacing(np.abs(theirs).max()))
            np.testing.assert_allclose(ours, theirs, rtol=0, atol=ulps * spacing,
                                       err_msg=f"{name} flat={flat}")
            for kind in ("exp_avg", "exp_avg_sq"):
                expected = optimizer.state[p][kind].numpy()
                np.testing.assert_allclose(moments[f"adam.{kind}.{name}"], expected, rtol=0,
                                           atol=4 * float(np.spacing(np.abs(expected).max())),
                                           err_msg=f"{kind}.{name} flat={flat}")


def test_init_state_draws_from_torchs_default_distribution() -> None:
    torch.manual_seed(0)
    theirs = {k: v.numpy() for k, v in BearingNet().state_dict().items()}
    ours = bn.init_state(0)
    assert list(ours) == list(theirs) == list(bn.STATE_SHAPES)
    for name, fan_in in [("conv1", 25), ("conv2", 50), ("fc1", 5376)]:
        bound = 1.0 / np.sqrt(fan_in)
        for kind in ("weight", "bias"):
            key = f"{name}.{kind}"
            assert ours[key].shape == theirs[key].shape and ours[key].dtype == np.float32
            assert np.abs(ours[key]).max() <= np.float32(bound)
            assert np.abs(theirs[key]).max() <= np.float32(bound)  # torch's own bound
    # U(-b, b) has standard deviation b / sqrt(3): 10,752 values of fc1 pin it to ~1 %
    for w in (ours["fc1.weight"], theirs["fc1.weight"]):
        assert np.std(w) == pytest.approx(1.0 / np.sqrt(5376) / np.sqrt(3), rel=0.02)


def test_forward_panoramas_is_the_torch_network(data) -> None:
    state = bn.init_state(4)
    views = np.stack([data.view(i) for i in (0, 361, 722, 1439)])
    with torch.no_grad():
        expected = torch_model(state)(torch.from_numpy(views).float().div(255.0)[:, None])
    np.testing.assert_allclose(bn.forward_panoramas(state, views), expected.numpy(), rtol=0,
                               atol=5e-7)  # measured 1.3e-7
