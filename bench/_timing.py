"""Figures for bench/run.py: `figure(samples, unit, baseline)` -> {median, p99, unit, baseline, n}.

A benchmark's `run()` returns `{name: figure(...)}`; run.py prints median, p99 and the ratio
baseline / median (how many times faster than the baseline, when one is given).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np


def figure(samples: Sequence[float], unit: str = "ms",
           baseline: float | None = None) -> dict[str, float | str | None]:
    values = np.asarray(samples, dtype=float)
    if values.size == 0:
        raise ValueError("figure() needs at least one sample")
    return {"median": float(np.median(values)), "p99": float(np.percentile(values, 99)),
            "unit": unit, "baseline": None if baseline is None else float(baseline),
            "n": int(values.size)}


def time_ms(fn: Callable[[], object], repeat: int, warmup: int = 1,
            clock: Callable[[], float] = time.perf_counter) -> list[float]:
    """Time of `fn()` in milliseconds, `repeat` times after `warmup` calls: wall time, or
    e.g. `clock=time.process_time` for CPU time on a machine shared with other jobs."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeat):
        t0 = clock()
        fn()
        out.append((clock() - t0) * 1e3)
    return out


def interleaved_ms(fns: dict[str, Callable[[], object]], repeat: int, warmup: int = 1,
                   clock: Callable[[], float] = time.perf_counter) -> dict[str, list[float]]:
    """Times (ms; wall, or e.g. clock=time.thread_time) of each function, one call of each
    per round, so that a shared machine's load falls on all of them alike: figures to
    compare within one run."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeat):
        for key, fn in fns.items():
            t0 = clock()
            fn()
            out[key].append((clock() - t0) * 1e3)
    return out
