"""Training BearingNet on the companion computer, torch-free: the loop of `homing-onboard learn`.

The same recipe as `homing-train` (train/training.py): the same samples in the same seeded
order (`PanoramaDataset.shuffled_order(seed + epoch)`), the same Adam, the same
ReduceLROnPlateau stepped once per epoch on the epoch's summed loss, computed by the numpy
engine (deploy/bearing_np.py) instead of torch.

A run can stop at any time (a power cut, a kill) and resume: every `checkpoint_every` samples
the weights, Adam's moments, the scheduler and the losses so far go to `checkpoint.npz` in the
work folder, written to a temporary file and renamed, so that a checkpoint is whole or absent.
The seeded order is recomputed on resume, so a resumed run takes the same steps as an
uninterrupted one and ends with the same weights. The flight folder is only read.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.bearing_np import Adam, Engine, PatchBank, State, check_state, init_state
from homing.deploy.dataset import PanoramaDataset

CHECKPOINT: Final = "checkpoint.npz"
CHECKPOINT_VERSION: Final = 1


@dataclass(frozen=True)
class Preset:
    name: str
    batch_size: int
    lr: float
    epochs: float  # passes over the samples; a fraction stops part-way through the last
    plateau_factor: float = 0.98
    plateau_patience: int = 10


PRESETS: Final = {
    # The authors' recipe.
    "paper": Preset("paper", batch_size=1, lr=9e-4, epochs=1),
    # Batched, with a larger step: the paper preset's training error from half the samples
    # (docs/train.md has the measurements).
    "fast": Preset("fast", batch_size=8, lr=3e-3, epochs=0.5),
}


class LearnError(ValueError):
    """A learning option or a checkpoint is unusable; the message names it."""


def total_samples(per_epoch: int, epochs: float, max_samples: int | None = None) -> int:
    """Samples a run sees: `epochs` passes (the last one part-way), capped by `max_samples`."""
    total = round(per_epoch * epochs)
    return total if max_samples is None else min(total, max_samples)


def epoch_order(dataset: PanoramaDataset, seed: int, epoch: int) -> NDArray[np.int64]:
    """The samples of one epoch, in the order both trainers take them."""
    return dataset.shuffled_order(seed + epoch)


@dataclass
class Plateau:
    """torch.optim.lr_scheduler.ReduceLROnPlateau (mode min, relative threshold 1e-4, no
    cooldown) with the authors' min_lr 1e-12 and eps 1e-14, as a plain record for checkpoints."""

    factor: float
    patience: int
    threshold: float = 1e-4
    min_lr: float = 1e-12
    eps: float = 1e-14
    best: float = math.inf
    bad_epochs: int = 0

    def step(self, loss: float, lr: float) -> float:
        """The learning rate after an epoch whose summed loss was `loss`."""
        if loss < self.best * (1.0 - self.threshold):
            self.best, self.bad_epochs = loss, 0
        else:
            self.bad_epochs += 1
        if self.bad_epochs > self.patience:
            self.bad_epochs = 0
            new_lr = max(lr * self.factor, self.min_lr)
            if lr - new_lr > self.eps:
                return new_lr
        return lr


@dataclass(frozen=True)
class LearnConfig:
    preset: Preset = PRESETS["paper"]
    seed: int = 0
    epochs: float | None = None  # None: the preset's
    max_samples: int | None = None  # stop early (tests, benchmarks)
    checkpoint_every: int = 2000  # samples; about 4 s of the paper preset here

    @property
    def num_epochs(self) -> float:
        return self.preset.epochs if self.epochs is None else self.epochs

    def check(self) -> None:
        if not (self.num_epochs > 0 and math.isfinite(self.num_epochs)):
            raise LearnError(f"--epochs must be > 0, got {self.num_epochs}")
        if self.max_samples is not None and self.max_samples < 1:
            raise LearnError(f"--max-samples must be >= 1, got {self.max_samples}")
        if self.checkpoint_every < 1:
            raise LearnError(f"--checkpoint-every must be >= 1, got {self.checkpoint_every}")


@dataclass
class Progress:
    """Where a run is; what a checkpoint holds besides the arrays."""

    seen: int = 0
    epoch: int = 0
    seen_in_epoch: int = 0
    lr: float = 0.0
    epoch_losses: list[float] = field(default_factory=list)
    time_s: float = 0.0  # training time over every session of the run


@dataclass
class LearnResult:
    state: State
    step_losses: NDArray[np.float32]
    step_lrs: NDArray[np.float64]
    progress: Progress
    resumed_from: int  # samples already done when this session started (0: a fresh run)


def run_key(dataset: PanoramaDataset, config: LearnConfig) -> str:
    """What a checkpoint must match to be resumed: the samples (panoramas and labels) and the
    recipe. A checkpoint of another flight, seed or preset is refused, not silently mixed."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(dataset.panoramas).data)
    h.update(np.ascontiguousarray(dataset.labels).data)
    h.update(json.dumps([asdict(config.preset), config.seed, config.num_epochs,
                         config.max_samples]).encode())
    return h.hexdigest()[:16]


def save_checkpoint(path: Path, key: str, state: State, adam: Adam, plateau: Plateau,
                    progress: Progress, losses: NDArray[np.float32], lrs: NDArray[np.float64]
                    ) -> None:
    """Whole or absent: written beside and renamed over the old one."""
    doc = {"version": CHECKPOINT_VERSION, "key": key, "progress": asdict(progress),
           "plateau": asdict(plateau)}
    arrays = {f"state/{k}": v for k, v in state.items()}
    arrays.update({f"adam/{k}": v for k, v in adam.to_arrays().items()})
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, doc=np.array(json.dumps(doc)), losses=losses, lrs=lrs, **arrays)
        f.flush()
        os.fsync(f.fileno())  # on the disk before the rename: a power cut keeps one whole
    tmp.replace(path)


def load_checkpoint(path: Path, key: str, adam_for: Callable[[State], Adam]
                    ) -> tuple[State, Adam, Plateau, Progress, NDArray[np.float32],
                               NDArray[np.float64]]:
    """A checkpoint of this run (LearnError naming the file if it is of another one)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            doc = json.loads(str(z["doc"]))
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError) as e:
        raise LearnError(f"{path}: not a readable checkpoint ({e}); delete it to start "
                         "again") from None
    if doc.get("version") != CHECKPOINT_VERSION:
        raise LearnError(f"{path}: checkpoint version {doc.get('version')!r}, expected "
                         f"{CHECKPOINT_VERSION}; delete it to start again")
    if doc.get("key") != key:
        raise LearnError(f"{path}: a checkpoint of another flight or recipe (key "
                         f"{doc.get('key')!r}, this run {key!r}); delete it or choose "
                         "another --out")
    state = check_state({k.removeprefix("state/"): v for k, v in arrays.items()
                         if k.startswith("state/")}, str(path))
    adam = adam_for(state)
    adam.load_arrays({k.removeprefix("adam/"): v for k, v in arrays.items()
                      if k.startswith("adam/")})
    return (state, adam, Plateau(**doc["plateau"]), Progress(**doc["progress"]),
            arrays["losses"].astype(np.float32), arrays["lrs"].astype(np.float64))


def step_count(per_epoch: int, total: int, batch: int) -> int:
    return sum(math.ceil(min(per_epoch, total - e * per_epoch) / batch)
               for e in range(math.ceil(total / per_epoch)))


def learn(dataset: PanoramaDataset, config: LearnConfig, work: Path | None = None,
          progress: Callable[[int, float], None] | None = None,
          stop: Callable[[], bool] | None = None, bank: PatchBank | None = None) -> LearnResult:
    """Train a fresh BearingNet (or resume the run checkpointed in `work`).

    `progress(samples_done, loss)` is called after every step; `stop()` is polled after every
    step and ends the session early at a checkpoint (the run resumes later). `bank`: the
    dataset's PatchBank, when the caller keeps it for predict_all (143 MB, built once)."""
    config.check()
    preset = config.preset
    batch = preset.batch_size
    per_epoch = len(dataset)
    total = total_samples(per_epoch, config.num_epochs, config.max_samples)
    steps = step_count(per_epoch, total, batch)
    key = run_key(dataset, config)
    path = None if work is None else work / CHECKPOINT

    def new_adam(s: State) -> Adam:
        return Adam(s, lr=preset.lr)

    if path is not None and path.exists():
        state, adam, plateau, run, losses, lrs = load_checkpoint(path, key, new_adam)
    else:
        state = init_state(config.seed)
        adam = new_adam(state)
        plateau = Plateau(preset.plateau_factor, preset.plateau_patience)
        run = Progress(lr=preset.lr)
        losses, lrs = np.zeros(steps, np.float32), np.zeros(steps, np.float64)
    resumed_from = run.seen
    adam.lr = run.lr
    engine = Engine(state, bank if bank is not None else PatchBank(dataset.panoramas), batch)
    labels = dataset.labels
    step = step_count(per_epoch, run.seen, batch)
    last_saved = run.seen
    t0 = time.perf_counter() - run.time_s
    while run.seen < total:
        order = epoch_order(dataset, config.seed, run.epoch)[: total - (run.seen -
                                                                       run.seen_in_epoch)]
        locations, rolls = dataset.location_and_roll(order)
        for start in range(run.seen_in_epoch, len(order), batch):
            idx = order[start:start + batch]
            loss = engine.step(locations[start:start + batch], rolls[start:start + batch],
                               labels[idx], adam)
            losses[step], lrs[step] = loss, adam.lr
            step += 1
            run.seen += len(idx)
            run.seen_in_epoch += len(idx)
            if progress is not None:
                progress(run.seen, loss)
            stopping = stop is not None and run.seen < total and stop()
            if path is not None and (run.seen - last_saved >= config.checkpoint_every
                                     or stopping):
                run.time_s = time.perf_counter() - t0
                save_checkpoint(path, key, state, adam, plateau, run, losses, lrs)
                last_saved = run.seen
            if stopping:  # a stop at the last sample is too late: the run is done
                return LearnResult(state, losses[:step], lrs[:step], run, resumed_from)
        # The authors step the scheduler once per epoch on the epoch's summed loss.
        first = step_count(per_epoch, run.seen - run.seen_in_epoch, batch)
        epoch_loss = float(losses[first:step].sum() * batch)
        run.epoch_losses.append(epoch_loss)
        adam.lr = run.lr = plateau.step(epoch_loss, adam.lr)
        run.epoch += 1
        run.seen_in_epoch = 0
    run.time_s = time.perf_counter() - t0
    if path is not None:
        save_checkpoint(path, key, state, adam, plateau, run, losses, lrs)
    return LearnResult(state, losses, lrs, run, resumed_from)


def predict_all(state: State, dataset: PanoramaDataset, batch_size: int = 32,
                bank: PatchBank | None = None) -> NDArray[np.float32]:
    """Network outputs (n, 2) for every sample of the dataset."""
    engine = Engine(state, bank if bank is not None else PatchBank(dataset.panoramas),
                    batch_size)
    locations, rolls = dataset.location_and_roll(np.arange(len(dataset)))
    out = np.empty((len(dataset), 2), dtype=np.float32)
    for start in range(0, len(dataset), batch_size):
        sl = slice(start, start + batch_size)
        out[sl] = engine.predict(locations[sl], rolls[sl])
    return out


def angular_errors_deg(outputs: NDArray, dataset: PanoramaDataset,
                       indices: NDArray | None = None) -> NDArray[np.float64]:
    """|wrap(predicted - true)| in degrees against the noise-free labels, per sample (all of
    the dataset's, or `indices`): the training error of both trainers."""
    true = dataset.true_angles_rad()
    if indices is not None:
        true = true[np.asarray(indices)]
    predicted, _ = cv.predicted_angle(outputs)
    return np.asarray(cv.angular_error_deg(predicted, true))


def loss_csv(losses: NDArray[np.float32], lrs: NDArray[np.float64], samples: int, batch: int,
             every_samples: int = 100) -> str:
    """loss.csv of both trainers: one row per `every_samples` samples, the mean step loss over
    the window and the learning rate at its end."""
    per_row = max(1, every_samples // batch)
    lines = ["step,samples,loss,lr"]
    for start in range(0, len(losses), per_row):
        end = min(start + per_row, len(losses))
        lines.append(f"{end},{min(end * batch, samples)},"
                     f"{float(losses[start:end].mean()):.6g},{lrs[end - 1]:.6g}")
    return "\n".join(lines) + "\n"
