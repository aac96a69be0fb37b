"""BearingNet training in numpy: the forward, analytic backward and Adam of train/training.py's
`patches` engine, with no torch, so that `homing-onboard learn` can train on the vehicle.

The maths is that engine's, step for step (tests/train/test_bearing_np.py checks the weights
after N steps against it): conv1's patches of a gaze roll are one strided view of a per-location
column-phase layout of the uint8 panoramas (`PatchBank`, training.PatchBank's layout), copied
to float32 once per sample; conv2's patches and their col2im are strided views of conv1's
output; the 1/255 input scaling is applied to conv1's 50 weights instead of 561k pixels; Adam is
torch's fused CPU Adam (what training.py uses), fused multiply-adds included.

Why it is shaped this way (one core, batch 1: a step is ~75 numpy calls on small arrays):
- a batch is run one sample at a time and its gradients summed (the MSE is a sum over samples),
  so the engine's buffers (3.8 MB) do not grow with the batch;
- each patch matrix has a constant row of ones, so one product gives a layer's pre-activations
  with the bias added, and one gives the weight and bias gradients together;
- conv1's products are two matrix-vector products (one per output channel): OpenBLAS's sgemm
  with two rows packs the whole 2.3 MB patch matrix first and takes 1.6-2x as long;
- tanh is 1 - 2 / (exp(2z) + 1) in float64 with cv2.exp, rounded once to float32: numpy's
  float32 tanh is scalar code (5 ns an element here, 0.2 ms a step for conv1 alone);
- Adam runs on one flat buffer when the State's arrays are views of one (as `init_state` and
  `check_state` make them), else tensor by tensor (same results, 2x the time).
`forward_panoramas` is a plainer, independent forward over whole views (sliding windows,
einsum), the reference the engine and an ONNX export are checked against.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import Final

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.bearing_graph import STATE_SHAPES, GraphError
from homing.deploy.bearing_graph import check_state as graph_check_state

PARAMETER_COUNT: Final = sum(math.prod(s) for s in STATE_SHAPES.values())  # 11,010
ADAM_PREFIX: Final = "adam."  # Adam.to_arrays() keys, so that one .npz can hold both

State = dict[str, NDArray[np.float32]]

_F32 = np.float32
# conv1: 5 x 5 stride 4 over 201 x 1800 -> 50 x 449; conv2: 5 x 5 stride 4 -> 12 x 112.
_K, _S = 5, 4
_H1, _W1 = 50, 449
_H2, _W2 = 12, 112
_N1, _N2 = _H1 * _W1, _H2 * _W2
_PHASES = 8  # column phases m = p + j, p = shift mod 4 in 0..3, tap j in 0..4
_PHASE_COLS = 899  # c' with 4 c' + 7 < 3600 (the panorama twice, so rolls need no wrap)
_INPUT_SCALE = _F32(1.0 / 255.0)  # as torch's `weight * (1 / 255)` in float32


def _offsets() -> dict[str, tuple[int, int]]:
    """name -> (start, stop) of its piece of a flat State buffer."""
    ends = list(itertools.accumulate(math.prod(s) for s in STATE_SHAPES.values()))
    return {name: (end - math.prod(shape), end)
            for (name, shape), end in zip(STATE_SHAPES.items(), ends, strict=True)}


_OFFSETS: Final = _offsets()


class StateError(ValueError):
    """Weights or optimizer arrays with a missing key, a wrong shape or dtype, or non-finite
    values; the message names the source and the key."""


# --- weights --------------------------------------------------------------------------------


def _flat_state(flat: NDArray[np.float32]) -> State:
    """Views of one flat buffer, one per STATE_SHAPES entry, in order."""
    return {name: flat[a:b].reshape(STATE_SHAPES[name]) for name, (a, b) in _OFFSETS.items()}


def _flat_base(state: Mapping[str, NDArray]) -> NDArray[np.float32] | None:
    """The one float32 buffer whose consecutive pieces `state`'s arrays are, or None."""
    base = state["conv1.weight"].base
    if not (isinstance(base, np.ndarray) and base.dtype == _F32 and base.ndim == 1
            and base.size == PARAMETER_COUNT and base.flags.c_contiguous):
        return None
    address = base.__array_interface__["data"][0]
    for name, (a, _) in _OFFSETS.items():
        arr = state[name]
        if (arr.base is not base or not arr.flags.c_contiguous
                or arr.__array_interface__["data"][0] != address + a * base.itemsize):
            return None
    return base


def init_state(seed: int) -> State:
    """Fresh weights with torch's default initialisation distribution: weights and biases
    U(-1/sqrt(fan_in), 1/sqrt(fan_in)) (kaiming_uniform with a = sqrt(5)), drawn in
    STATE_SHAPES order from np.random.default_rng(seed) (not torch's numbers)."""
    rng = np.random.default_rng(seed)
    flat = np.empty(PARAMETER_COUNT, _F32)
    state = _flat_state(flat)
    for name, arr in state.items():
        layer = name.split(".")[0]
        bound = 1.0 / math.sqrt(math.prod(STATE_SHAPES[f"{layer}.weight"][1:]))
        arr[...] = rng.uniform(-bound, bound, arr.shape)
    return state


def check_state(state: Mapping[str, NDArray], source: str) -> State:
    """A checked float32 copy of BearingNet weights (bearing_graph.check_state: torch
    state_dict names and shapes, all finite) in one flat buffer, as init_state's. Other keys
    are ignored (a checkpoint may hold the optimizer's arrays too)."""
    try:
        checked = graph_check_state(state)
    except GraphError as e:
        raise StateError(f"{source}: {e}") from None
    out = _flat_state(np.empty(PARAMETER_COUNT, _F32))
    for name, value in checked.items():
        out[name][...] = value
    return out


def _copy_checked(arrays: Mapping[str, NDArray], key: str, shape: tuple[int, ...],
                  out: NDArray, source: str) -> None:
    if key not in arrays:
        raise StateError(f"{source}: {key} is missing")
    value = np.asarray(arrays[key])
    if value.dtype.kind not in "fiu":
        raise StateError(f"{source}: {key} has dtype {value.dtype}, expected real numbers")
    if value.shape != shape:
        raise StateError(f"{source}: {key} has shape {value.shape}, expected {shape}")
    with np.errstate(over="ignore"):
        out[...] = value
    bad = ~np.isfinite(out)
    if bad.any():
        raise StateError(f"{source}: {key} has {int(bad.sum())} non-finite value(s) (first at "
                         f"index {tuple(int(i) for i in np.argwhere(bad)[0])})")


def _require_state(state: Mapping[str, NDArray], who: str) -> None:
    """The arrays an engine or optimizer works on in place: names, shapes, float32, C order."""
    for name, shape in STATE_SHAPES.items():
        arr = state.get(name)
        if not (isinstance(arr, np.ndarray) and arr.shape == shape and arr.dtype == _F32
                and arr.flags.c_contiguous and arr.flags.writeable):
            got = ("missing" if arr is None
                   else f"{getattr(arr, 'dtype', type(arr).__name__)} {getattr(arr, 'shape', '')}")
            raise StateError(f"{who}: {name} must be a writeable C-contiguous float32 array "
                             f"{shape} (use init_state or check_state), got {got}")


# --- the patch layout -----------------------------------------------------------------------


class PatchBank:
    """Per-location column-phase layout of the uint8 panoramas: bank[l, m, row, c'] =
    pano2[l, row, 4 c' + m] with pano2 the panorama repeated twice along its columns
    (training.PatchBank's layout; 1.45 MB a location)."""

    def __init__(self, panoramas: NDArray[np.uint8]) -> None:
        panoramas = np.asarray(panoramas)
        if panoramas.dtype != np.uint8 or panoramas.shape[1:] != (cv.PANO_ROWS, cv.PANO_COLS):
            raise ValueError(f"PatchBank: panoramas must be uint8 (L, {cv.PANO_ROWS}, "
                             f"{cv.PANO_COLS}), got {panoramas.dtype} {panoramas.shape}")
        bank = np.empty((len(panoramas), _PHASES, cv.PANO_ROWS, _PHASE_COLS), np.uint8)
        for m in range(_PHASES):  # one phase at a time: an 18 MB temporary for 99 locations
            bank[:, m] = panoramas[:, :, (_S * np.arange(_PHASE_COLS) + m) % cv.PANO_COLS]
        bank.flags.writeable = False
        self.bank = bank
        sl, sm, srow, _ = bank.strides
        self._loc_stride, self._phase_stride = sl, sm
        self._patch_strides = (srow, sm, _S * srow, 1)

    def __len__(self) -> int:
        return self.bank.shape[0]

    def patches(self, location: int, roll_deg: int) -> NDArray[np.uint8]:
        """conv1's patches of the rolled view, (5, 5, 50, 449) = [i, j, r, c], a read-only
        view: element = view[4 r + i, 4 c + j] with view = roll_gaze(panorama, roll_deg)."""
        if not 0 <= location < len(self):
            raise IndexError(f"location {location} out of range for {len(self)} locations")
        shift = (-cv.roll_shift_columns(roll_deg)) % cv.PANO_COLS  # view col x = pano col x+s
        q, p = divmod(shift, _S)
        return np.ndarray((_K, _K, _H1, _W1), np.uint8, self.bank,
                          location * self._loc_stride + p * self._phase_stride + q,
                          self._patch_strides)


# --- the engine -----------------------------------------------------------------------------


class _Tanh:
    """tanh(z) = 1 - 2 / (exp(2 z) + 1) in float64, rounded once to float32 (cv2.exp is
    vectorised; numpy's float32 tanh is scalar code). One preallocated scratch of z's shape."""

    def __init__(self, shape: tuple[int, ...]) -> None:
        self._t = np.empty(shape, np.float64)

    def __call__(self, z: NDArray[np.float32], out: NDArray[np.float32]) -> None:
        t = self._t
        np.multiply(z, 2.0, out=t)
        cv2.exp(t, dst=t)  # exp(+large) = inf gives 1, exp(-large) = 0 gives -1
        t += 1.0
        np.divide(2.0, t, out=t)
        np.subtract(1.0, t, out=out, casting="same_kind")


def _strided(a: NDArray, shape: tuple[int, ...], strides_el: tuple[int, ...],
             offset_el: int = 0) -> NDArray:
    """A view of the contiguous buffer `a` with strides and offset in elements."""
    size = a.itemsize
    return np.ndarray(shape, a.dtype, a, offset_el * size, tuple(s * size for s in strides_el))


class Engine:
    """Forward, analytic backward and an Adam step of BearingNet, one sample at a time.

    Works on `state`'s arrays in place (from init_state or check_state; update them with
    np.copyto, never rebind them). `grads` holds the last step's gradients.
    """

    def __init__(self, state: State, bank: PatchBank, batch_size: int) -> None:
        _require_state(state, "Engine")
        if batch_size < 1:
            raise ValueError(f"Engine: batch_size must be >= 1, got {batch_size}")
        self.state, self.bank, self.batch_size = state, bank, batch_size
        f32 = _F32
        # forward: patch matrices with a row of ones (the bias), activations
        self._p = np.empty((_K * _K + 1, _N1), f32)
        self._p[-1] = 1.0
        self._p_taps = self._p[:-1].reshape(_K, _K, _H1, _W1)
        self._w1 = np.empty((2, _K * _K + 1), f32)  # [conv1.weight / 255 | conv1.bias]
        self._a1 = np.empty((2, _N1), f32)  # conv1 pre-activations, then tanh in place
        self._a1_taps = _strided(self._a1, (2, _K, _K, _H2, _W2),
                                 (_N1, _W1, 1, _S * _W1, _S))  # conv2's patches of a1
        self._q = np.empty((2 * _K * _K + 1, _N2), f32)
        self._q[-1] = 1.0
        self._q_taps = self._q[:-1].reshape(2, _K, _K, _H2, _W2)
        self._w2 = np.empty((4, 2 * _K * _K + 1), f32)  # [conv2.weight | conv2.bias]
        self._a2 = np.empty((4, _N2), f32)
        self._y = np.empty(2, f32)
        self._tanh1, self._tanh2, self._tanh3 = _Tanh((2, _N1)), _Tanh((4, _N2)), _Tanh((2,))
        # backward
        self._err = np.empty(2, f32)
        self._g3 = np.empty(2, f32)
        self._gz2 = np.empty((4, _N2), f32)
        self._tmp2 = np.empty((4, _N2), f32)
        self._gw2 = np.empty((4, 2 * _K * _K + 1), f32)
        self._gq = np.empty((2 * _K * _K, _N2), f32)
        self._gq_taps = self._gq.reshape(2, _K, _K, _H2, _W2)
        self._ga1 = np.empty((2, _N1), f32)
        self._col2im = _col2im_views(self._ga1)
        self._tmp1 = np.empty((2, _N1), f32)
        self._gw1 = np.empty((2, _K * _K + 1), f32)
        self._grad_flat = np.zeros(PARAMETER_COUNT, f32)
        self.grads: State = _flat_state(self._grad_flat)
        self._sample_flat = np.zeros(PARAMETER_COUNT, f32)  # one sample's, when batching
        self._sample_grads = _flat_state(self._sample_flat)

    def _check_batch(self, locations: NDArray, rolls: NDArray) -> int:
        n = len(locations)
        if not 1 <= n <= self.batch_size or len(rolls) != n:
            raise ValueError(f"Engine: {n} locations and {len(rolls)} rolls for a batch of at "
                             f"most {self.batch_size}")
        return n

    def _load_weights(self) -> None:
        s = self.state
        np.multiply(s["conv1.weight"].reshape(2, -1), _INPUT_SCALE, out=self._w1[:, :-1])
        self._w1[:, -1] = s["conv1.bias"]
        self._w2[:, :-1] = s["conv2.weight"].reshape(4, -1)
        self._w2[:, -1] = s["conv2.bias"]

    def _forward(self, location: int, roll: int) -> NDArray[np.float32]:
        p, a1, a2, y = self._p, self._a1, self._a2, self._y
        np.copyto(self._p_taps, self.bank.patches(location, roll))  # uint8 -> float32
        np.dot(self._w1[0], p, out=a1[0])
        np.dot(self._w1[1], p, out=a1[1])
        self._tanh1(a1, a1)
        np.copyto(self._q_taps, self._a1_taps)
        np.dot(self._w2, self._q, out=a2)
        self._tanh2(a2, a2)
        np.dot(self.state["fc1.weight"], a2.reshape(-1), out=y)
        y += self.state["fc1.bias"]
        self._tanh3(y, y)
        return y

    def _backward(self, target: NDArray[np.float32], scale: np.float32, g: State) -> float:
        """Gradients of scale * sum((y - target)^2) for the sample just run forward, into g;
        returns the sum of squares."""
        s, y, a1, a2 = self.state, self._y, self._a1, self._a2
        err, g3 = self._err, self._g3
        np.subtract(y, target, out=err)
        sq = float(np.dot(err, err))
        # d loss / d fc1 pre-activation, as torch: (err * 2 / numel) * (1 - y^2)
        np.multiply(err, scale, out=g3)
        g3 *= 1.0 - y * y
        a2f = a2.reshape(-1)
        np.multiply(g3[:, None], a2f[None, :], out=g["fc1.weight"])
        g["fc1.bias"][...] = g3
        gz2, tmp2 = self._gz2, self._tmp2
        np.dot(g3, s["fc1.weight"], out=gz2.reshape(-1))
        np.multiply(a2, a2, out=tmp2)
        np.subtract(1.0, tmp2, out=tmp2)
        gz2 *= tmp2
        np.dot(gz2, self._q.T, out=self._gw2)
        g["conv2.weight"].reshape(4, -1)[...] = self._gw2[:, :-1]
        g["conv2.bias"][...] = self._gw2[:, -1]
        np.dot(s["conv2.weight"].reshape(4, -1).T, gz2, out=self._gq)
        _col2im(self._gq_taps, self._ga1, self._col2im)
        gz1 = self._tmp1
        np.multiply(a1, a1, out=gz1)
        np.subtract(1.0, gz1, out=gz1)
        gz1 *= self._ga1
        np.dot(self._p, gz1[0], out=self._gw1[0])
        np.dot(self._p, gz1[1], out=self._gw1[1])
        np.multiply(self._gw1[:, :-1], _INPUT_SCALE, out=g["conv1.weight"].reshape(2, -1))
        g["conv1.bias"][...] = self._gw1[:, -1]
        return sq

    def predict(self, locations: NDArray, rolls: NDArray) -> NDArray[np.float32]:
        """Network outputs (n, 2) for n <= batch_size samples (location, clockwise roll)."""
        n = self._check_batch(locations, rolls)
        self._load_weights()
        out = np.empty((n, 2), _F32)
        for b in range(n):
            out[b] = self._forward(int(locations[b]), int(rolls[b]))
        return out

    def step(self, locations: NDArray, rolls: NDArray, targets: NDArray[np.float32],
             adam: Adam) -> float:
        """One Adam step on MSE(outputs, targets) (the mean over n x 2); returns the loss."""
        n = self._check_batch(locations, rolls)
        targets = np.asarray(targets, dtype=_F32)
        if targets.shape != (n, 2):
            raise ValueError(f"Engine: targets must be ({n}, 2), got {targets.shape}")
        self._load_weights()
        scale = _F32(2.0 / (2 * n))
        total = 0.0
        for b in range(n):
            self._forward(int(locations[b]), int(rolls[b]))
            total += self._backward(targets[b], scale, self.grads if b == 0
                                    else self._sample_grads)
            if b:
                self._grad_flat += self._sample_flat
        adam.step(self.grads)
        return total / (2 * n)


def _col2im_views(ga1: NDArray[np.float32]) -> tuple[NDArray, ...]:
    """Views of conv1's gradient (2, 50 x 449) for _col2im: taps i, j < 4 (which never overlap
    at stride 4), then the fifth row of taps, the fifth column, and the corner tap."""
    return (_strided(ga1, (2, 4, 4, _H2, _W2), (_N1, _W1, 1, _S * _W1, _S)),
            _strided(ga1, (2, 4, _H2, _W2), (_N1, 1, _S * _W1, _S), 4 * _W1),
            _strided(ga1, (2, 4, _H2, _W2), (_N1, _W1, _S * _W1, _S), 4),
            _strided(ga1, (2, _H2, _W2), (_N1, _S * _W1, _S), 4 * _W1 + 4))


def _col2im(gq: NDArray[np.float32], ga1: NDArray[np.float32], views: tuple[NDArray, ...]
            ) -> None:
    """Sum conv2's patch gradients (2, 5, 5, 12, 112) back onto its input ga1 (2, 50 x 449)."""
    inner, row4, col4, corner = views
    ga1.fill(0.0)
    for j in range(4):  # a copy iterates in its destination's memory order: one j at a time
        np.copyto(inner[:, :, j], gq[:, :4, j])  # makes the inner loop 112 long, not 4 (2x)
    np.add(row4, gq[:, 4, :4], out=row4)
    np.add(col4, gq[:, :4, 4], out=col4)
    np.add(corner, gq[:, 4, 4], out=corner)


# --- Adam -----------------------------------------------------------------------------------


class Adam:
    """torch.optim.Adam (betas 0.9, 0.999, eps 1e-8, bias-corrected, no amsgrad, no weight
    decay) with float32 moments, as torch's fused CPU kernel computes it: the moment updates
    with fused multiply-adds (emulated in float64: the product is exact there, so only the sum is
    rounded, then once more to float32), the division and square root correctly rounded.
    `lr` may be changed between steps (a scheduler). Updates `state`'s arrays in place."""

    BETA1: Final = 0.9
    BETA2: Final = 0.999
    EPS: Final = 1e-8

    def __init__(self, state: State, lr: float) -> None:
        _require_state(state, "Adam")
        if not (lr > 0 and math.isfinite(lr)):
            raise ValueError(f"Adam: lr must be a finite number > 0, got {lr}")
        self.lr = float(lr)
        self.state = state
        self.steps = 0
        self._m = np.zeros(PARAMETER_COUNT, _F32)
        self._v = np.zeros(PARAMETER_COUNT, _F32)
        self._g = np.zeros(PARAMETER_COUNT, _F32)
        self._grads = _flat_state(self._g)
        scratch = (np.empty(PARAMETER_COUNT, _F32), np.empty(PARAMETER_COUNT, _F32),
                   np.empty(PARAMETER_COUNT, np.float64))
        flat = _flat_base(state)
        # (param, grad, exp_avg, exp_avg_sq, 3 scratch): one flat group, or one a tensor
        if flat is not None:
            self._groups = [(flat, self._g, self._m, self._v, *scratch)]
        else:
            self._groups = [(state[name], *(x[a:b].reshape(state[name].shape) for x in (
                self._g, self._m, self._v, *scratch))) for name, (a, b) in _OFFSETS.items()]

    def step(self, grads: State) -> None:
        for name, g in self._grads.items():
            np.copyto(g, grads[name], casting="same_kind")
        self.steps += 1
        # as torch: python-float bias corrections, scalars cast to float32 in the kernel
        b1, b2 = self.BETA1, self.BETA2
        step_size = _F32(-(self.lr / (1.0 - b1 ** self.steps)))
        bc2_sqrt = _F32((1.0 - b2 ** self.steps) ** 0.5)
        w1, w2, mul2, eps = _F32(1.0 - b1), _F32(1.0 - b2), _F32(b2), _F32(self.EPS)
        f64 = np.float64
        for p, g, m, v, t, d, t64 in self._groups:
            # exp_avg.lerp_(grad, 1 - beta1) = fma(w1, g - m, m)
            np.subtract(g, m, out=t)
            np.multiply(t, w1, out=t64, dtype=f64)
            np.add(t64, m, out=t64)
            np.copyto(m, t64, casting="same_kind")
            # exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            # = fma((1 - beta2) g, g, v beta2)
            v *= mul2
            np.multiply(g, w2, out=t)
            np.multiply(t, g, out=t64, dtype=f64)
            np.add(t64, v, out=t64)
            np.copyto(v, t64, casting="same_kind")
            # denom = sqrt(v) / bc2_sqrt + eps; param += (-step_size m) / denom
            np.sqrt(v, out=d)
            d /= bc2_sqrt
            d += eps
            np.multiply(m, step_size, out=t)
            t /= d
            p += t

    def to_arrays(self) -> dict[str, NDArray]:
        """Moments and step count (copies), keyed `adam.step`, `adam.exp_avg.<name>`,
        `adam.exp_avg_sq.<name>`, for a checkpoint (np.savez)."""
        out: dict[str, NDArray] = {f"{ADAM_PREFIX}step": np.array(self.steps, np.int64)}
        for kind, flat in (("exp_avg", self._m), ("exp_avg_sq", self._v)):
            for name, arr in _flat_state(flat).items():
                out[f"{ADAM_PREFIX}{kind}.{name}"] = arr.copy()
        return out

    def load_arrays(self, arrays: Mapping[str, NDArray], source: str = "adam") -> None:
        """Resume from `to_arrays()`'s arrays (other keys are ignored); nothing changes if any
        is missing, mis-shaped or not finite, or the second moments are negative."""
        key = f"{ADAM_PREFIX}step"
        if key not in arrays:
            raise StateError(f"{source}: {key} is missing")
        steps = np.asarray(arrays[key])
        if steps.shape != () or steps.dtype.kind not in "iu" or int(steps) < 0:
            raise StateError(f"{source}: {key} must be an integer >= 0, got {steps!r}")
        m, v = np.empty_like(self._m), np.empty_like(self._v)
        for kind, flat in (("exp_avg", m), ("exp_avg_sq", v)):
            for name, arr in _flat_state(flat).items():
                _copy_checked(arrays, f"{ADAM_PREFIX}{kind}.{name}", STATE_SHAPES[name], arr,
                              source)
        if (v < 0).any():
            raise StateError(f"{source}: {ADAM_PREFIX}exp_avg_sq.* has negative values")
        self._m[...], self._v[...], self.steps = m, v, int(steps)


# --- the reference forward ------------------------------------------------------------------


def _conv(x: NDArray, weight: NDArray, bias: NDArray) -> NDArray:
    """Conv2d(kernel 5, stride 4) of x (C, H, W) by weight (O, C, 5, 5), as torch."""
    windows = np.lib.stride_tricks.sliding_window_view(x, (_K, _K), axis=(1, 2))[:, ::_S, ::_S]
    return np.einsum("chwij,ocij->ohw", windows, weight, optimize=True) + bias[:, None, None]


def forward_panoramas(state: Mapping[str, NDArray], panoramas: NDArray[np.uint8],
                      dtype: type = np.float32) -> NDArray:
    """BearingNet's outputs (n, 2) for whole views (n, 201, 1800) (uint8; already rolled),
    inputs / 255 as in training; computed in `dtype` (float64 for gradient checks)."""
    views = np.asarray(panoramas)
    if views.ndim != 3 or views.shape[1:] != (cv.PANO_ROWS, cv.PANO_COLS):
        raise ValueError(f"forward_panoramas: views must be (n, {cv.PANO_ROWS}, "
                         f"{cv.PANO_COLS}), got {views.shape}")
    w = {k: np.empty(shape, dtype) for k, shape in STATE_SHAPES.items()}
    for k, shape in STATE_SHAPES.items():
        _copy_checked(state, k, shape, w[k], "forward_panoramas")
    out = np.empty((len(views), 2), dtype)
    scale = np.asarray(255.0, dtype)
    for i, view in enumerate(views):
        x = (view.astype(dtype) / scale)[None]
        a1 = np.tanh(_conv(x, w["conv1.weight"], w["conv1.bias"]))
        a2 = np.tanh(_conv(a1, w["conv2.weight"], w["conv2.bias"]))
        out[i] = np.tanh(w["fc1.weight"] @ a2.reshape(-1) + w["fc1.bias"])
    return out


_BLAS_SET_THREADS: Final = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                             "openblas_set_num_threads64_", "openblas_set_num_threads")


def limit_blas_threads(n: int = 1) -> int:
    """Cap the OpenBLAS that numpy loaded at n threads (what OPENBLAS_NUM_THREADS does at
    start-up, and threadpoolctl, absent from the onboard install, does later). Why: numpy's
    np.dot runs in OpenBLAS's own worker threads, made at import with the process's priority,
    which then spin for a while after each product: the learner's lowered priority would not
    reach them, and they would take both cores from the recorder. The engine's products are
    matrix-vector ones, as fast on one thread. Returns the libraries capped (0: none found,
    e.g. not Linux, or another BLAS)."""
    import ctypes

    try:
        with open("/proc/self/maps", encoding="utf-8") as f:
            paths = {line.split()[-1] for line in f if "openblas" in line.lower()}
    except OSError:
        return 0
    capped = 0
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _BLAS_SET_THREADS:
            if hasattr(lib, name):
                getattr(lib, name)(ctypes.c_int(n))
                capped += 1
                break
    return capped
