"""Onboard learning throughput: deploy/bearing_np.py's torch-free engine (what `homing-onboard
learn` trains with) against training.py's torch `patches` engine, paper preset (batch 1, Adam
9e-4), on the same samples of a 99-location dataset (random pixels: the cost does not depend on
what they show).

Everything is measured on one thread, in child processes started with OPENBLAS_NUM_THREADS,
OMP_NUM_THREADS and MKL_NUM_THREADS = 1 (BLAS reads them when it loads; torch and cv2 are also
set to one thread):
- learn_np_step_ms: wall ms per bs-1 step (forward, backward, Adam) of the numpy engine;
  baseline = the torch engine's, in chunks of CHUNK steps interleaved with the numpy engine's
  over the same samples (ratio = torch / numpy).
- learn_torch_step_ms: the torch engine's, as measured there.
- learn_np_cpu_step_ms: process CPU ms per step, the same way (robust to a busy machine).
- learn_np_epoch_s: one paper epoch (35,640 steps) projected from learn_np_step_ms, plus the
  PatchBank's setup for 99 locations; baseline = the torch engine's projection.
- learn_np_peak_rss_mb: peak RSS of a torch-free process holding the dataset, its PatchBank, the
  engine and Adam after RSS_STEPS steps (buffers are preallocated: it does not grow with steps).

    python bench/bench_learn.py            # the figures
    python bench/bench_learn.py --epoch    # a whole epoch torch-free: wall time and peak RSS
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _timing import figure

EPOCH = 35_640
CHUNK = 300
REPEATS = 6  # after one warm-up chunk: 1,800 steps per engine
RSS_STEPS = 2_000
ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _dataset():
    from homing.deploy import conventions as cv
    from homing.deploy.dataset import PanoramaDataset
    from homing.sitl.patterns import grid_offsets

    offsets = grid_offsets()  # 10 x 10; the nest is left out: 99 locations
    rng = np.random.default_rng(0)
    panos = rng.integers(0, 256, (len(offsets), cv.PANO_ROWS, cv.PANO_COLS), dtype=np.uint8)
    return PanoramaDataset(panos, offsets, np.zeros(len(offsets)), (0.0, 0.0), seed=0)


def _numpy_trainer(data):
    """(setup seconds, step(start, stop)) of the numpy engine over data's shuffled order."""
    from homing.deploy import bearing_np as bn

    t0 = time.perf_counter()
    state = bn.init_state(0)
    engine = bn.Engine(state, bn.PatchBank(data.panoramas), 1)
    adam = bn.Adam(state, 9e-4)
    setup_s = time.perf_counter() - t0
    order = data.shuffled_order(0)
    locations, rolls = data.location_and_roll(order)
    targets = data.labels[order]

    def steps(start: int, stop: int) -> None:
        for i in range(start, stop):
            engine.step(locations[i:i + 1], rolls[i:i + 1], targets[i:i + 1], adam)

    return setup_s, steps


def _torch_trainer(data):
    import torch

    from homing.train.training import PRESETS, PatchBank, PatchEngine, make_model, make_optimizer

    t0 = time.perf_counter()
    model = make_model(0)
    optimizer, _ = make_optimizer(model, PRESETS["paper"], fused=True)  # as homing-train
    engine = PatchEngine(model, PatchBank(data.panoramas), 1)
    setup_s = time.perf_counter() - t0
    order = data.shuffled_order(0)
    locations, rolls = data.location_and_roll(order)
    targets = torch.from_numpy(data.labels[order])

    def steps(start: int, stop: int) -> None:
        for i in range(start, stop):
            engine.step(locations[i:i + 1], rolls[i:i + 1], targets[i:i + 1], optimizer)

    return setup_s, steps


def _child_compare() -> dict:
    import cv2
    import torch

    from homing.train.training import torch_settings

    cv2.setNumThreads(1)
    data = _dataset()
    with torch_settings(1):
        trainers = {"numpy": _numpy_trainer(data), "torch": _torch_trainer(data)}
        wall: dict[str, list[float]] = {k: [] for k in trainers}
        cpu: dict[str, list[float]] = {k: [] for k in trainers}
        for r in range(REPEATS + 1):  # round 0 warms up
            for name, (_, steps) in trainers.items():  # the same samples, one after the other
                t0, c0 = time.perf_counter(), time.process_time()
                steps(r * CHUNK, (r + 1) * CHUNK)
                if r:
                    wall[name].append((time.perf_counter() - t0) / CHUNK * 1e3)
                    cpu[name].append((time.process_time() - c0) / CHUNK * 1e3)
        return {"wall_ms": wall, "cpu_ms": cpu,
                "setup_s": {k: v[0] for k, v in trainers.items()},
                "torch_threads": torch.get_num_threads()}


def _child_numpy(steps_wanted: int) -> dict:
    data = _dataset()
    setup_s, steps = _numpy_trainer(data)
    t0 = time.perf_counter()
    steps(0, steps_wanted)
    return {"steps": steps_wanted, "setup_s": setup_s, "run_s": time.perf_counter() - t0,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "torch_loaded": "torch" in sys.modules}


def _in_child(*args: str) -> dict:
    env = {**os.environ, **ONE_THREAD}
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", *args],
                         env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run() -> dict[str, dict]:
    compare = _in_child("compare")
    rss = _in_child("numpy", str(RSS_STEPS))
    if rss["torch_loaded"]:
        raise RuntimeError("the numpy engine's process imported torch")
    wall, cpu, setup = compare["wall_ms"], compare["cpu_ms"], compare["setup_s"]
    med = {k: float(np.median(v)) for k, v in wall.items()}
    epoch = {k: [setup[k] + ms * EPOCH / 1e3 for ms in v] for k, v in wall.items()}
    return {
        "learn_np_step_ms": figure(wall["numpy"], "ms", baseline=med["torch"]),
        "learn_torch_step_ms": figure(wall["torch"], "ms"),
        "learn_np_cpu_step_ms": figure(cpu["numpy"], "ms",
                                       baseline=float(np.median(cpu["torch"]))),
        "learn_np_epoch_s": figure(epoch["numpy"], "s",
                                   baseline=float(np.median(epoch["torch"]))),
        "learn_np_peak_rss_mb": figure([rss["peak_rss_mb"]], "MB"),
    }


def main(argv: list[str]) -> int:
    if argv[:1] == ["--child"]:
        result = _child_compare() if argv[1] == "compare" else _child_numpy(int(argv[2]))
        print(json.dumps(result))
    elif argv == ["--epoch"]:
        r = _in_child("numpy", str(EPOCH))
        print(f"one paper epoch, numpy engine, one thread: {r['run_s']:.1f} s "
              f"({r['run_s'] / r['steps'] * 1e3:.3f} ms/step) + setup {r['setup_s']:.2f} s; "
              f"peak RSS {r['peak_rss_mb']:.0f} MB; torch loaded: {r['torch_loaded']}")
    else:
        for key, value in run().items():
            print(key, value)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
