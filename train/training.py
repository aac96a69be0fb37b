"""Training BearingNet on a PanoramaDataset: the paper's recipe, computed fast.

The paper preset is the authors' loop (mfirlefyn/bearingNet): Adam (lr 9e-4, torch defaults
otherwise), batch 1, one epoch over every (location, gaze) sample in a seeded shuffled order,
MSE on the unit vector, inputs scaled by 1/255, and ReduceLROnPlateau(factor 0.98, patience 10)
stepped once per epoch on the epoch's summed loss (so with one epoch it never acts, as theirs).

Two engines compute the same thing:
- `autograd`: the plain eager loop (roll -> float -> BearingNet -> MSE -> backward -> Adam). It is
  the reference that tests and the benchmark compare against.
- `patches` (default): the same forward and backward written out as matrix products over
  precomputed patch layouts. For 1-channel 201 x 1800 inputs with 5 x 5 stride-4 kernels the
  generic convolution kernels spend most of their time on overheads, and a gaze roll (5k
  columns, not a multiple of the stride 4) would need a full copy. `PatchBank` keeps, per
  location, the panorama's columns split by phase (uint8, 8 x 201 x 899), so that the conv1
  patches of any roll are one strided view with contiguous rows; conv2's patches and their
  col2im are strided views of conv1's output. Gradients are the analytic ones of the same
  graph; Adam is torch's own (fused) implementation. A test checks weights after N steps
  against the autograd loop.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.calib_verify import verify as verify_calibration
from homing.deploy.dataset import DEFAULT_EXCLUDE_RADIUS_M, GAZES_PER_LOCATION, PanoramaDataset
from homing.deploy.formats.calib import calibration_hash, save_calibration
from homing.deploy.formats.learning_flight import read_flight
from homing.deploy.formats.progress import Progress
from homing.deploy.formats.text import write_atomically
from homing.deploy.learning import (
    PRESETS,
    Preset,
    angular_errors_deg,
    epoch_order,
    loss_csv,
    step_count,
    total_samples,
)
from homing.train.augment import Augment, augmented_dataset
from homing.train.model import FEATURE_SHAPE, BearingNet

ENGINES: Final = ("patches", "autograd")

# conv1: 5 x 5 stride 4 over 201 x 1800 -> 50 x 449; conv2: 5 x 5 stride 4 -> 12 x 112.
_K, _S = 5, 4
_H1, _W1 = 50, 449
_H2, _W2 = FEATURE_SHAPE[1], FEATURE_SHAPE[2]
_N1 = _H1 * _W1
_PHASES = 8  # column phases m = p + j, p = shift mod 4 in 0..3, tap j in 0..4
_PHASE_COLS = 899  # c' with 4 c' + 7 < 3600 (the panorama twice, so rolls need no wrap)
_INPUT_SCALE = 1.0 / 255.0  # uint8 pixels -> [0, 1], as the authors' inputs.float() / 255


class TrainError(ValueError):
    """A training option is out of range; the message names it."""


# --- the patch engine -----------------------------------------------------------------------


class PatchBank:
    """Per-location column-phase layout of the uint8 panoramas: bank[l, m, row, c'] =
    pano2[l, row, 4 c' + m] with pano2 the panorama repeated twice along its columns."""

    def __init__(self, panoramas: NDArray[np.uint8]) -> None:
        ext = np.concatenate([panoramas, panoramas], axis=2)
        bank = np.stack([ext[:, :, m:m + _S * (_PHASE_COLS - 1) + 1:_S] for m in range(_PHASES)],
                        axis=1)
        self.bank = torch.from_numpy(np.ascontiguousarray(bank))
        self._strides = self.bank.stride()

    def __len__(self) -> int:
        return self.bank.shape[0]

    def patches_u8(self, location: int, roll_deg: int) -> torch.Tensor:
        """conv1's patches of the rolled view, (5, 5, 50, 449) = [i, j, r, c], a view:
        element = view[4 r + i, 4 c + j] with view = roll_gaze(panorama, roll_deg)."""
        shift = (-cv.roll_shift_columns(roll_deg)) % cv.PANO_COLS  # view col x = pano col x+s
        q, p = divmod(shift, _S)
        sl, sm, srow, _ = self._strides
        return self.bank.as_strided((_K, _K, _H1, _W1), (srow, sm, _S * srow, 1),
                                    self.bank.storage_offset() + location * sl + p * sm + q)


def _col2im_conv2(grad_patches: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """Sum conv2's patch gradients (B, 2, 5, 5, 12, 112) back onto its input (B, 2, 50, 449).

    Taps i, j < 4 never overlap (stride 4), so they are one assignment; the fifth row and
    column of taps overlap the next patch's first and are added on in three disjoint pieces.
    """
    b = out.shape[0]
    sb, sc = 2 * _N1, _N1
    row, col = _W1, 1
    out.zero_()
    out.as_strided((b, 2, 4, 4, _H2, _W2), (sb, sc, row, col, _S * row, _S * col)).copy_(
        grad_patches[:, :, :4, :4])
    out.as_strided((b, 2, 4, _H2, _W2), (sb, sc, col, _S * row, _S * col), 4 * row).add_(
        grad_patches[:, :, 4, :4])
    out.as_strided((b, 2, 4, _H2, _W2), (sb, sc, row, _S * row, _S * col), 4 * col).add_(
        grad_patches[:, :, :4, 4])
    out.as_strided((b, 2, _H2, _W2), (sb, sc, _S * row, _S * col), 4 * row + 4 * col).add_(
        grad_patches[:, :, 4, 4])
    return out


class PatchEngine:
    """Forward, analytic backward and an optimizer step of BearingNet on B samples at a time."""

    def __init__(self, model: BearingNet, bank: PatchBank, batch_size: int) -> None:
        self.model, self.bank, self.batch_size = model, bank, batch_size
        b = batch_size
        self._p = torch.empty(b, _K * _K, _N1)  # conv1 patches, float pixel values 0..255
        self._q = torch.empty(b, 2 * _K * _K, _H2 * _W2)  # conv2 patches
        self._ga1 = torch.empty(b, 2, _H1, _W1)

    def _fill(self, locations: NDArray, rolls: NDArray) -> torch.Tensor:
        n = len(locations)
        p = self._p[:n]
        for b in range(n):
            p[b].view(_K, _K, _H1, _W1).copy_(self.bank.patches_u8(int(locations[b]),
                                                                   int(rolls[b])))
        return p

    def _forward(self, p: torch.Tensor) -> tuple[torch.Tensor, ...]:
        m = self.model
        n = p.shape[0]
        # The input scaling 1/255 is applied to conv1's 50 weights instead of 561k pixels.
        w1 = (m.conv1.weight * _INPUT_SCALE).view(1, 2, _K * _K).expand(n, 2, _K * _K)
        a1 = torch.baddbmm(m.conv1.bias.view(1, 2, 1), w1, p).tanh_()  # (n, 2, 22450)
        q = self._q[:n]
        q.view(n, 2, _K, _K, _H2, _W2).copy_(a1.as_strided(
            (n, 2, _K, _K, _H2, _W2), (2 * _N1, _N1, _W1, 1, _S * _W1, _S)))
        w2 = m.conv2.weight.view(1, 4, 2 * _K * _K).expand(n, 4, 2 * _K * _K)
        a2 = torch.baddbmm(m.conv2.bias.view(1, 4, 1), w2, q).tanh_()  # (n, 4, 1344)
        y = torch.addmm(m.fc1.bias, a2.view(n, -1), m.fc1.weight.t()).tanh_()  # (n, 2)
        return a1, q, a2, y

    @torch.no_grad()
    def predict(self, locations: NDArray, rolls: NDArray) -> torch.Tensor:
        """Network outputs (n, 2) for n <= batch_size samples."""
        return self._forward(self._fill(locations, rolls))[-1].clone()

    @torch.no_grad()
    def step(self, locations: NDArray, rolls: NDArray, targets: torch.Tensor,
             optimizer: torch.optim.Optimizer) -> torch.Tensor:
        """One optimizer step on MSE(output, targets); returns the loss (a 0-d tensor)."""
        m = self.model
        for param in m.parameters():  # the gradients are written in place below
            if param.grad is None:
                param.grad = torch.zeros_like(param)
        p = self._fill(locations, rolls)
        n = p.shape[0]
        a1, q, a2, y = self._forward(p)
        err = y - targets
        loss = err.square().mean()
        g3 = err.mul_(2.0 / err.numel()).mul_(1.0 - y * y)  # d loss / d fc1 pre-activation
        a2f = a2.view(n, -1)
        torch.mm(g3.t(), a2f, out=m.fc1.weight.grad)
        torch.sum(g3, 0, out=m.fc1.bias.grad)
        gz2 = torch.mm(g3, m.fc1.weight).view(n, 4, -1).mul_(1.0 - a2 * a2)  # (n, 4, 1344)
        torch.sum(torch.bmm(gz2, q.transpose(1, 2)), 0,
                  out=m.conv2.weight.grad.view(4, 2 * _K * _K))
        torch.sum(gz2, (0, 2), out=m.conv2.bias.grad)
        gq = torch.matmul(m.conv2.weight.view(4, -1).t(), gz2)  # (n, 50, 1344)
        ga1 = _col2im_conv2(gq.view(n, 2, _K, _K, _H2, _W2), self._ga1[:n])
        gz1 = ga1.view(n, 2, _N1).mul_(1.0 - a1 * a1)
        torch.sum(torch.bmm(gz1, p.transpose(1, 2)), 0, out=m.conv1.weight.grad.view(2, -1))
        m.conv1.weight.grad.mul_(_INPUT_SCALE)
        torch.sum(gz1, (0, 2), out=m.conv1.bias.grad)
        optimizer.step()
        return loss


# --- the plain reference loop ---------------------------------------------------------------


def views_tensor(dataset: PanoramaDataset, indices: NDArray) -> torch.Tensor:
    """(n, 1, 201, 1800) float views in [0, 1] of the given samples (n whole images)."""
    views = np.stack([dataset.view(int(i)) for i in indices])
    return torch.from_numpy(views).float().div(255.0).unsqueeze(1)


def autograd_step(model: BearingNet, optimizer: torch.optim.Optimizer, views: torch.Tensor,
                  targets: torch.Tensor) -> torch.Tensor:
    optimizer.zero_grad()
    loss = F.mse_loss(model(views), targets)
    loss.backward()
    optimizer.step()
    return loss.detach()


# --- training -------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainConfig:
    preset: Preset = PRESETS["paper"]
    seed: int = 0
    epochs: float | None = None  # None: the preset's
    engine: str = "patches"
    threads: int = 1  # tiny kernels: one thread is fastest and keeps runs bit-reproducible
    max_samples: int | None = None  # stop early (tests, benchmarks); None: whole epochs

    @property
    def num_epochs(self) -> float:
        return self.preset.epochs if self.epochs is None else self.epochs

    def total_samples(self, per_epoch: int) -> int:
        return total_samples(per_epoch, self.num_epochs, self.max_samples)


@dataclass
class TrainResult:
    model: BearingNet
    step_losses: NDArray[np.float32]  # one per optimizer step
    step_lrs: NDArray[np.float64]
    samples_seen: int
    epochs: int
    time_s: float
    epoch_losses: list[float] = field(default_factory=list)  # summed, as the scheduler sees


def _check(config: TrainConfig) -> None:
    if config.engine not in ENGINES:
        raise TrainError(f"engine {config.engine!r} is not one of {', '.join(ENGINES)}")
    if not (config.num_epochs > 0 and math.isfinite(config.num_epochs)):
        raise TrainError(f"epochs must be > 0, got {config.num_epochs}")
    if config.threads < 1:
        raise TrainError(f"threads must be >= 1, got {config.threads}")
    if config.preset.batch_size < 1 or not config.preset.lr > 0:
        raise TrainError(f"preset {config.preset.name}: batch_size and lr must be positive")


def make_model(seed: int) -> BearingNet:
    """BearingNet with torch's default initialisation drawn from `seed`."""
    torch.manual_seed(seed)
    return BearingNet()


def make_optimizer(model: BearingNet, preset: Preset, fused: bool
                   ) -> tuple[torch.optim.Adam, torch.optim.lr_scheduler.ReduceLROnPlateau]:
    optimizer = torch.optim.Adam(model.parameters(), lr=preset.lr, fused=fused or None)
    scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimizer, mode="min", factor=preset.plateau_factor, patience=preset.plateau_patience,
        min_lr=1e-12, eps=1e-14)  # the authors' min_lr and eps
    return optimizer, scheduler


@contextmanager
def torch_settings(threads: int) -> Iterator[None]:
    """Thread count and deterministic algorithms for a run, restored afterwards."""
    threads_before = torch.get_num_threads()
    deterministic_before = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.set_num_threads(threads_before)
        torch.use_deterministic_algorithms(deterministic_before)


def train(dataset: PanoramaDataset, config: TrainConfig = TrainConfig(),
          progress: Callable[[int], None] | None = None) -> TrainResult:
    """Train a fresh BearingNet; `progress(n)` is called with the samples done at each step."""
    _check(config)
    with torch_settings(config.threads):
        return _train(dataset, config, progress)


def _train(dataset: PanoramaDataset, config: TrainConfig,
           progress: Callable[[int], None] | None) -> TrainResult:
    model = make_model(config.seed)
    optimizer, scheduler = make_optimizer(model, config.preset, config.engine == "patches")
    labels = torch.from_numpy(dataset.labels)
    batch = config.preset.batch_size
    per_epoch = len(dataset)
    total = config.total_samples(per_epoch)
    steps = step_count(per_epoch, total, batch)
    losses = torch.empty(steps)
    lrs = np.empty(steps)
    engine = (PatchEngine(model, PatchBank(dataset.panoramas), batch)
              if config.engine == "patches" else None)
    t0 = time.perf_counter()
    step = seen = 0
    epoch_losses = []
    epoch = 0
    while seen < total:
        # A different shuffle per epoch, all fixed by the seed.
        order = epoch_order(dataset, config.seed, epoch)[: total - seen]
        first_step = step
        locations, rolls = dataset.location_and_roll(order)
        for start in range(0, len(order), batch):
            idx = order[start:start + batch]
            targets = labels[idx]
            if engine is not None:
                loss = engine.step(locations[start:start + batch], rolls[start:start + batch],
                                   targets, optimizer)
            else:
                loss = autograd_step(model, optimizer, views_tensor(dataset, idx), targets)
            losses[step] = loss
            lrs[step] = optimizer.param_groups[0]["lr"]
            step += 1
            seen += len(idx)
            if progress is not None:
                progress(len(idx))
        # The authors step the scheduler once per epoch on the epoch's summed loss.
        epoch_loss = float(losses[first_step:step].sum() * batch)
        epoch_losses.append(epoch_loss)
        scheduler.step(epoch_loss)
        epoch += 1
    return TrainResult(model=model, step_losses=losses.numpy(), step_lrs=lrs, samples_seen=seen,
                       epochs=epoch, time_s=time.perf_counter() - t0, epoch_losses=epoch_losses)


@torch.no_grad()
def predict_samples(model: BearingNet, dataset: PanoramaDataset,
                    indices: NDArray | None = None, batch_size: int = 32) -> NDArray[np.float32]:
    """Network outputs (n, 2) for the given samples (all by default), through the patch engine
    (the same function as `model(view)`, several times faster on a CPU)."""
    indices = np.arange(len(dataset)) if indices is None else np.asarray(indices)
    engine = PatchEngine(model, PatchBank(dataset.panoramas), batch_size)
    locations, rolls = dataset.location_and_roll(indices)
    out = np.empty((len(indices), 2), dtype=np.float32)
    for start in range(0, len(indices), batch_size):
        sl = slice(start, start + batch_size)
        out[sl] = engine.predict(locations[sl], rolls[sl]).numpy()
    return out


# --- a run folder ---------------------------------------------------------------------------


class RunError(ValueError):
    """The run folder cannot be written (exists, not a folder)."""


def write_loss_log(path: Path, result: TrainResult, batch_size: int) -> None:
    text = loss_csv(result.step_losses, result.step_lrs, result.samples_seen, batch_size)
    write_atomically(path, lambda p: p.write_text(text, encoding="utf-8"))


def north_rolls(dataset: PanoramaDataset) -> NDArray[np.int64]:
    """Per location, the whole-degree roll whose gaze is closest to north."""
    gaze0 = np.degrees(np.asarray(cv.gaze_yaw_rad(dataset.yaws_rad, dataset.mount_offset_rad)))
    return np.mod(np.rint(-gaze0), GAZES_PER_LOCATION).astype(np.int64)


def train_run(flight_dir: Path, out: Path, *, preset: str = "paper", seed: int = 0,
              label_noise_deg: float = 0.0, epochs: float | None = None,
              exclude_radius_m: float = DEFAULT_EXCLUDE_RADIUS_M, threads: int = 1,
              engine: str = "patches", force: bool = False, progress: bool = True,
              augment: Augment | None = None) -> dict[str, Any]:
    """`homing-train`: flight folder -> run folder (model.pt, calib.yaml, loss.csv,
    summary.json); returns the summary. `augment`: train on altered copies too (as many
    steps; the training error is the recorded views')."""
    t_start = time.perf_counter()
    if preset not in PRESETS:
        raise TrainError(f"preset {preset!r} is not one of {', '.join(sorted(PRESETS))}")
    if out.exists() and not out.is_dir():
        raise RunError(f"{out}: exists and is not a folder")
    if (out / "model.pt").exists() and not force:
        raise RunError(f"{out}: already holds a run (model.pt); pass --force to overwrite")
    config = TrainConfig(preset=PRESETS[preset], seed=seed, epochs=epochs, engine=engine,
                         threads=threads)
    _check(config)
    flight = read_flight(flight_dir)
    for w in flight.warnings:
        print(f"homing-train: warning: {w}", file=sys.stderr)
    check = verify_calibration(flight)  # a mirrored calibration trains as well as the true one
    if check.verdict in ("mirrored", "offset"):
        print(f"homing-train: warning: {flight_dir}: calibration: {check.reason} "
              f"(homing-calibrate --verify)", file=sys.stderr)
    dataset = PanoramaDataset.from_flight(flight, label_noise_deg=label_noise_deg,
                                          exclude_radius_m=exclude_radius_m, seed=seed)
    train_set, passes = dataset, config.num_epochs  # passes over the recorded samples
    if augment is not None:
        train_set = augmented_dataset(dataset, augment, flight.meta.lens, seed)
        config = replace(config, epochs=config.num_epochs / augment.copies)
    total = config.total_samples(len(train_set))
    with Progress(total, "homing-train", unit="samples", enabled=progress) as bar:
        result = train(train_set, config, progress=bar.update)
    with torch_settings(threads):
        outputs = predict_samples(result.model, dataset)
    errors = angular_errors_deg(outputs, dataset)
    north = np.arange(dataset.num_locations) * GAZES_PER_LOCATION + north_rolls(dataset)
    out.mkdir(parents=True, exist_ok=True)
    write_atomically(out / "model.pt", lambda p: torch.save(result.model.state_dict(), p))
    write_atomically(out / "calib.yaml", lambda p: save_calibration(flight.meta.lens, p))
    write_loss_log(out / "loss.csv", result, config.preset.batch_size)
    tail = result.step_losses[-max(1, len(result.step_losses) // 100):]
    summary: dict[str, Any] = {
        "flight": str(Path(flight_dir).resolve()),
        "pattern": flight.meta.vehicle.get("pattern"),
        "preset": preset,
        "seed": seed,
        "engine": engine,
        "batch_size": config.preset.batch_size,
        "lr": config.preset.lr,
        "epochs": passes,
        "label_noise_deg": label_noise_deg,
        "augment": None if augment is None else augment.to_dict(),
        "exclude_radius_m": exclude_radius_m,
        "locations": dataset.num_locations,
        "excluded_locations": dataset.excluded_ids.tolist(),
        "samples": result.samples_seen,
        # mean step loss over the last 1 % of steps (a single step's loss is noise)
        "final_loss": float(tail.mean()),
        "epoch_losses": result.epoch_losses,
        "final_lr": float(result.step_lrs[-1]),
        "train_error_deg_mean": float(errors.mean()),  # all (location, gaze) samples
        "train_error_deg_std": float(errors.std()),
        "train_error_north_deg_mean": float(errors[north].mean()),  # gaze nearest north
        "train_error_north_deg_std": float(errors[north].std()),
        "confidence_mean": float(np.hypot(outputs[:, 0], outputs[:, 1]).mean()),
        "time_s": round(result.time_s, 3),
        "total_time_s": round(time.perf_counter() - t_start, 3),
        "threads": threads,
        "calibration_hash": calibration_hash(flight.meta.lens),
        "calibration_verify": check.as_dict(),
        "torch": torch.__version__,
    }
    write_atomically(out / "summary.json", lambda p: p.write_text(
        json.dumps(summary, indent=1) + "\n", encoding="utf-8"))
    return summary
