"""Training throughput: one epoch of the paper preset (35,640 samples, batch 1, Adam 9e-4).

Figures (seconds per epoch, extrapolated: each repeat times CHUNK samples of the same shuffled
order and scales to 35,640; the patch engine's one-off setup, the PatchBank of 99 locations, is
added to each of its repeats):
- train_paper_epoch_s: the patch engine (homing-train's default, one thread); baseline = the
  plain eager loop (roll -> float tensor -> BearingNet -> MSE -> backward -> Adam.step) with
  torch's default thread count, on the same samples, in the same run.
- train_paper_epoch_plain1_s: the same plain loop with one thread (for an honest comparison:
  one thread is also the plain loop's best setting on this tiny network).
- train_paper_epoch_cpu_s: process CPU seconds of the patch engine against the one-thread plain
  loop's (on a machine shared with other jobs, wall time measures the neighbours too).
- train_fast_run_s: a whole `fast` preset run (batch 8, half an epoch) with the patch engine
  (baseline: the paper preset's epoch with the same engine).

The panoramas are random uint8 images on the paper's grid: the cost does not depend on what the
pixels show. Nothing is asserted here; tests/train checks that both engines compute the same.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from _timing import figure

from homing.deploy import conventions as cv
from homing.deploy.dataset import PanoramaDataset
from homing.sitl.patterns import grid_offsets
from homing.train.training import (
    PRESETS,
    PatchBank,
    PatchEngine,
    autograd_step,
    make_model,
    make_optimizer,
    torch_settings,
    views_tensor,
)

EPOCH = 35_640
CHUNK = 400
REPEATS = 5  # 2,000 samples per engine


def _dataset() -> PanoramaDataset:
    offsets = grid_offsets()
    rng = np.random.default_rng(0)
    panos = rng.integers(0, 256, (len(offsets), cv.PANO_ROWS, cv.PANO_COLS), dtype=np.uint8)
    return PanoramaDataset(panos, offsets, np.zeros(len(offsets)), (0.0, 0.0), seed=0)


def _plain_epochs_s(data: PanoramaDataset, order: np.ndarray, threads: int
                    ) -> tuple[list[float], list[float]]:
    labels = torch.from_numpy(data.labels)
    with torch_settings(threads):
        model = make_model(0)
        optimizer, _ = make_optimizer(model, PRESETS["paper"], fused=False)
        wall, cpu = [], []
        for r in range(REPEATS + 1):  # the first chunk warms up
            chunk = order[r * CHUNK:(r + 1) * CHUNK]
            t0, c0 = time.perf_counter(), time.process_time()
            for i in chunk:
                autograd_step(model, optimizer, views_tensor(data, [i]), labels[[i]])
            if r:
                wall.append((time.perf_counter() - t0) / len(chunk) * EPOCH)
                cpu.append((time.process_time() - c0) / len(chunk) * EPOCH)
    return wall, cpu


def _patch_epochs_s(data: PanoramaDataset, order: np.ndarray, batch: int
                    ) -> tuple[list[float], list[float]]:
    labels = torch.from_numpy(data.labels)
    preset = PRESETS["paper"] if batch == 1 else PRESETS["fast"]
    with torch_settings(1):
        t0, c0 = time.perf_counter(), time.process_time()
        model = make_model(0)
        optimizer, _ = make_optimizer(model, preset, fused=True)
        engine = PatchEngine(model, PatchBank(data.panoramas), batch)
        setup_s, setup_cpu_s = time.perf_counter() - t0, time.process_time() - c0
        locations, rolls = data.location_and_roll(order)
        wall, cpu = [], []
        for r in range(REPEATS + 1):
            t0, c0 = time.perf_counter(), time.process_time()
            for start in range(r * CHUNK, (r + 1) * CHUNK, batch):
                sl = slice(start, start + batch)
                engine.step(locations[sl], rolls[sl], labels[order[sl]], optimizer)
            if r:
                wall.append(setup_s + (time.perf_counter() - t0) / CHUNK * EPOCH)
                cpu.append(setup_cpu_s + (time.process_time() - c0) / CHUNK * EPOCH)
    return wall, cpu


def run() -> dict[str, dict]:
    data = _dataset()
    order = data.shuffled_order(0)
    default_threads = torch.get_num_threads()
    plain, _ = _plain_epochs_s(data, order, default_threads)
    plain1, plain1_cpu = _plain_epochs_s(data, order, 1)
    fast, fast_cpu = _patch_epochs_s(data, order, 1)
    batched, _ = _patch_epochs_s(data, order, PRESETS["fast"].batch_size)
    return {
        "train_paper_epoch_s": figure(fast, "s", baseline=float(np.median(plain))),
        "train_paper_epoch_plain1_s": figure(plain1, "s"),
        # CPU seconds of the process, both on one thread: robust to a busy machine
        "train_paper_epoch_cpu_s": figure(fast_cpu, "s", baseline=float(np.median(plain1_cpu))),
        "train_fast_run_s": figure([t * PRESETS["fast"].epochs for t in batched], "s",
                                   baseline=float(np.median(fast))),
    }


if __name__ == "__main__":
    for key, value in run().items():
        print(key, value)
