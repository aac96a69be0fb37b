"""deploy/bearing_np.py without torch: patches are the rolled view's, the engine's forward is the
reference forward, its gradients are the loss's (finite differences in float64), and the
weights, checkpoints and optimizer state are checked and restored exactly."""

from __future__ import annotations

import numpy as np
import pytest

from homing.deploy import bearing_np as bn
from homing.deploy import conventions as cv

SAMPLES = [(0, 0), (1, 1), (2, 359), (3, 180), (1, 77)]  # (location, clockwise roll)


@pytest.fixture(scope="module")
def panoramas() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (4, cv.PANO_ROWS, cv.PANO_COLS),
                                             dtype=np.uint8)


@pytest.fixture(scope="module")
def bank(panoramas) -> bn.PatchBank:
    return bn.PatchBank(panoramas)


class Recorder:
    """Stands in for Adam: keeps the gradients, leaves the weights alone."""

    def step(self, grads: bn.State) -> None:
        self.grads = {k: v.copy() for k, v in grads.items()}


def _views(panoramas: np.ndarray, samples) -> np.ndarray:
    return np.stack([cv.roll_gaze(panoramas[loc], k) for loc, k in samples])


def test_patches_are_the_rolled_views_windows(panoramas, bank) -> None:
    assert len(bank) == 4
    for loc, k in SAMPLES:
        view = cv.roll_gaze(panoramas[loc], k)
        windows = np.lib.stride_tricks.sliding_window_view(view, (5, 5))[::4, ::4]  # r c i j
        patches = bank.patches(loc, k)
        assert patches.shape == (5, 5, 50, 449) and not patches.flags.writeable
        np.testing.assert_array_equal(patches, windows.transpose(2, 3, 0, 1))
    np.testing.assert_array_equal(bank.patches(2, -1), bank.patches(2, 359))
    with pytest.raises(IndexError, match="location 4"):
        bank.patches(4, 0)


def test_predict_is_the_reference_forward(panoramas, bank) -> None:
    state = bn.init_state(3)
    engine = bn.Engine(state, bank, len(SAMPLES))
    locations, rolls = np.array(SAMPLES).T
    outputs = engine.predict(locations, rolls)
    expected = bn.forward_panoramas(state, _views(panoramas, SAMPLES))
    assert outputs.dtype == np.float32 and outputs.shape == (len(SAMPLES), 2)
    np.testing.assert_allclose(outputs, expected, rtol=0, atol=3e-7)  # measured 6e-8
    np.testing.assert_allclose(outputs, bn.forward_panoramas(
        state, _views(panoramas, SAMPLES), np.float64), rtol=0, atol=3e-7)


def _loss64(state64: dict, views: np.ndarray, targets: np.ndarray) -> float:
    out = bn.forward_panoramas(state64, views, np.float64)
    return float(np.mean((out - targets) ** 2))


@pytest.mark.parametrize("samples", [SAMPLES[1:2], SAMPLES[2:4]], ids=["bs1", "bs2"])
def test_gradients_are_the_losss_finite_differences(panoramas, bank, samples) -> None:
    state = bn.init_state(5)
    rng = np.random.default_rng(1)
    angles = rng.uniform(-np.pi, np.pi, len(samples))
    targets = np.stack([np.cos(angles), np.sin(angles)], 1).astype(np.float32)
    locations, rolls = np.array(samples).T
    recorder = Recorder()
    loss = bn.Engine(state, bank, 2).step(locations, rolls, targets, recorder)
    views = _views(panoramas, samples)
    state64 = {k: v.astype(np.float64) for k, v in state.items()}
    assert loss == pytest.approx(_loss64(state64, views, targets), rel=1e-6)
    h = 1e-4
    for name, grad in recorder.grads.items():
        flat = np.abs(grad).ravel()
        picks = {*np.argsort(flat)[-2:], int(rng.integers(flat.size))}  # 2 largest, 1 random
        for i in picks:
            idx = np.unravel_index(i, grad.shape)
            w = state64[name]
            w0 = w[idx]
            w[idx] = w0 + h
            up = _loss64(state64, views, targets)
            w[idx] = w0 - h
            down = _loss64(state64, views, targets)
            w[idx] = w0
            numeric = (up - down) / (2 * h)
            # measured: within 2e-6 relative, 1e-6 of the tensor's largest
            assert float(grad[idx]) == pytest.approx(numeric, rel=2e-5,
                                                     abs=1e-5 * float(flat.max())), f"{name}{idx}"


def test_col2im_sums_each_taps_gradient_onto_its_pixel() -> None:
    rng = np.random.default_rng(2)
    gq = rng.standard_normal((2, 5, 5, 12, 112)).astype(np.float32)
    expected = np.zeros((2, 50, 449), np.float32)
    for i in range(5):
        for j in range(5):
            expected[:, i:i + 45:4, j:j + 445:4] += gq[:, i, j]
    got = np.full((2, 50 * 449), 7.0, np.float32)
    bn._col2im(gq, got, bn._col2im_views(got))
    np.testing.assert_allclose(got.reshape(2, 50, 449), expected, rtol=1e-6, atol=1e-6)


def test_init_state_is_seeded_and_within_torchs_bounds() -> None:
    a, b, c = bn.init_state(7), bn.init_state(7), bn.init_state(8)
    assert list(a) == list(bn.STATE_SHAPES)
    assert sum(v.size for v in a.values()) == bn.PARAMETER_COUNT == 11_010
    bounds = {"conv1": 1 / 5, "conv2": 1 / np.sqrt(50), "fc1": 1 / np.sqrt(5376)}
    for name, arr in a.items():
        assert arr.shape == bn.STATE_SHAPES[name] and arr.dtype == np.float32
        assert np.array_equal(arr, b[name]) and not np.array_equal(arr, c[name])
        bound = np.float32(bounds[name.split(".")[0]])
        assert np.abs(arr).max() <= bound
        if arr.size >= 50:  # spread over the whole interval
            assert np.abs(arr).max() > 0.9 * bound and abs(float(arr.mean())) < 0.2 * bound


def test_check_state_copies_and_names_the_source_and_key() -> None:
    raw = {k: v.astype(np.float64) for k, v in bn.init_state(1).items()}
    raw["adam.step"] = np.array(3)  # other keys are ignored
    checked = bn.check_state(raw, "run/model.npz")
    assert all(v.dtype == np.float32 for v in checked.values())
    np.testing.assert_array_equal(checked["fc1.weight"], raw["fc1.weight"].astype(np.float32))
    checked["fc1.bias"][0] = 5.0
    assert raw["fc1.bias"][0] != 5.0  # a copy
    assert bn._flat_base(checked) is not None  # one buffer: Adam's fast path
    assert bn._flat_base(raw) is None
    cases = [
        ({k: v for k, v in raw.items() if k != "conv2.bias"},
         "run/model.npz: missing tensor.s. conv2.bias"),
        ({**raw, "conv1.weight": np.zeros((2, 5, 5))}, r"conv1.weight has shape \(2, 5, 5\), "
                                                        r"BearingNet's is \(2, 1, 5, 5\)"),
        ({**raw, "fc1.bias": np.array([0.0, np.nan])}, "run/model.npz: fc1.bias holds NaN or inf"),
        ({**raw, "conv1.bias": np.array([1e39, 0.0])}, "conv1.bias holds NaN or inf"),
        ({**raw, "conv2.bias": np.array(["a"] * 4)}, "conv2.bias is not an array of numbers"),
    ]
    for state, message in cases:
        with pytest.raises(bn.StateError, match=message):
            bn.check_state(state, "run/model.npz")
    with pytest.raises(bn.StateError, match="forward_panoramas: fc1.weight is missing"):
        bn.forward_panoramas({k: v for k, v in raw.items() if k != "fc1.weight"},
                             np.zeros((1, 201, 1800), np.uint8))


def test_engine_and_adam_refuse_what_they_cannot_work_on(bank) -> None:
    loose = {k: v.astype(np.float64) for k, v in bn.init_state(0).items()}
    with pytest.raises(bn.StateError, match="Engine: conv1.weight must be .* float32"):
        bn.Engine(loose, bank, 1)
    with pytest.raises(bn.StateError, match="Adam: conv1.weight"):
        bn.Adam(loose, 1e-3)
    with pytest.raises(ValueError, match="lr must be"):
        bn.Adam(bn.init_state(0), 0.0)
    engine = bn.Engine(bn.init_state(0), bank, 2)
    with pytest.raises(ValueError, match="3 locations and 3 rolls for a batch of at most 2"):
        engine.predict(np.zeros(3, int), np.zeros(3, int))
    with pytest.raises(ValueError, match=r"targets must be \(1, 2\)"):
        engine.step(np.zeros(1, int), np.zeros(1, int), np.zeros(2), Recorder())


def _train(state: bn.State, adam: bn.Adam, bank: bn.PatchBank, start: int, stop: int) -> None:
    rng = np.random.default_rng(4)
    locations, rolls = rng.integers(0, 4, 12), rng.integers(0, 360, 12)
    targets = rng.standard_normal((12, 2)).astype(np.float32)
    engine = bn.Engine(state, bank, 1)
    for i in range(start, stop):
        engine.step(locations[i:i + 1], rolls[i:i + 1], targets[i:i + 1], adam)


def test_a_resumed_run_is_bit_identical_to_an_uninterrupted_one(bank, tmp_path) -> None:
    straight = bn.init_state(9)
    _train(straight, bn.Adam(straight, 9e-4), bank, 0, 12)
    first = bn.init_state(9)
    adam = bn.Adam(first, 9e-4)
    _train(first, adam, bank, 0, 5)
    np.savez(tmp_path / "ckpt.npz", **first, **adam.to_arrays())
    arrays = np.load(tmp_path / "ckpt.npz")
    resumed = bn.check_state(arrays, "ckpt.npz")
    adam2 = bn.Adam(resumed, 9e-4)
    adam2.load_arrays(arrays)
    assert adam2.steps == 5
    _train(resumed, adam2, bank, 5, 12)
    for name in bn.STATE_SHAPES:
        np.testing.assert_array_equal(resumed[name], straight[name], err_msg=name)


def test_adam_load_arrays_names_the_bad_key_and_changes_nothing() -> None:
    adam = bn.Adam(bn.init_state(0), 1e-3)
    good = adam.to_arrays()
    assert set(good) == {"adam.step"} | {f"adam.{kind}.{name}" for kind in
                                         ("exp_avg", "exp_avg_sq") for name in bn.STATE_SHAPES}
    # a valid change (step 4, a moment) with one bad array: none of it may be applied
    changed = {**good, "adam.step": np.array(4), "adam.exp_avg.fc1.bias": np.ones(2)}
    cases = [
        ({k: v for k, v in changed.items() if k != "adam.exp_avg.fc1.weight"},
         "ckpt: adam.exp_avg.fc1.weight is missing"),
        ({**changed, "adam.exp_avg_sq.conv1.bias": np.zeros(3)},
         r"adam.exp_avg_sq.conv1.bias has shape \(3,\), expected \(2,\)"),
        ({**changed, "adam.step": np.array(1.5)}, "adam.step must be an integer >= 0"),
        ({**changed, "adam.exp_avg_sq.fc1.bias": -np.ones(2)}, "negative"),
    ]
    for arrays, message in cases:
        with pytest.raises(bn.StateError, match=message):
            adam.load_arrays(arrays, "ckpt")
        assert adam.steps == 0 and not adam.to_arrays()["adam.exp_avg.fc1.bias"].any()
    adam.load_arrays(changed)
    assert adam.steps == 4 and adam.to_arrays()["adam.exp_avg.fc1.bias"].all()


def test_adam_lr_can_be_changed_between_steps() -> None:
    grads = {k: np.full(s, 0.5, np.float32) for k, s in bn.STATE_SHAPES.items()}
    moves = []
    for lr in (1e-3, 5e-4):
        state = bn.init_state(0)
        before = state["fc1.weight"].copy()
        adam = bn.Adam(state, 1e-3)
        adam.lr = lr
        adam.step(grads)
        moves.append(float(np.abs(state["fc1.weight"] - before).max()))
    assert moves[0] == pytest.approx(1e-3, rel=1e-4)  # Adam's first step: lr * sign(g)
    assert moves[1] == pytest.approx(5e-4, rel=1e-4)


def test_adam_on_separate_arrays_updates_as_on_one_buffer() -> None:
    flat = bn.init_state(3)
    loose = {k: v.copy() for k, v in flat.items()}  # not views of one buffer: tensor by tensor
    adams = bn.Adam(flat, 1e-3), bn.Adam(loose, 1e-3)
    rng = np.random.default_rng(5)
    for _ in range(5):
        grads = {k: rng.standard_normal(s).astype(np.float32)
                 for k, s in bn.STATE_SHAPES.items()}
        for adam in adams:
            adam.step(grads)
    for name in bn.STATE_SHAPES:
        np.testing.assert_array_equal(flat[name], loose[name], err_msg=name)
        assert not np.array_equal(flat[name], bn.init_state(3)[name])
