"""`make bench`: run every bench/bench_*.py, merge their figures into bench/results.json, print a
table. Each module has `run() -> dict[str, figure]` (see _timing.figure). Benchmarks are never
part of `make test`; they measure, they do not assert.

    python bench/run.py [NAME ...]     # e.g. `python bench/run.py unwarp step` runs
                                       # bench_unwarp.py and bench_step.py only

The table shows the figures of this run only (median, p99, baseline, ratio = baseline /
median: how many times faster than the baseline), with the load average before and after, so
that every figure compared is from one run. A module's own output (libraries' warnings and
progress, a child's chatter) is kept out of the table: it is shown only when the module fails.
results.json keeps earlier figures of modules not run this time; each figure carries the
`run` (UTC start time) that measured it. OpenCV's and torch's thread counts are reset to their
defaults before each module (a module sets its own).

bench_counts.py is the one module that does not time: it counts the frame path's multiply-adds
and bytes (count_*) and derives the Raspberry Pi 4 estimate from them (pi4_*_ms).
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results.json"
SHOWN_LINES = 30  # of a failed module's own output


def _load(path: Path):
    sys.path.insert(0, str(HERE))
    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@contextlib.contextmanager
def _captured() -> Iterator[tempfile.SpooledTemporaryFile]:
    """File descriptors 1 and 2 (Python's and C libraries' output, and children's that
    inherit them) into a temporary file, and Python warnings off, for the block."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as log, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        try:
            yield log
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


def _tail(log, lines: int) -> str:
    log.seek(0)
    text = log.read().decode(errors="replace").rstrip().splitlines()
    return "\n".join("   | " + line for line in text[-lines:])


def _thread_settings() -> list[tuple[Callable[[int], None], int]]:
    """(setter, default) of the libraries whose thread count a module may set
    (cv2.setNumThreads, torch.set_num_threads): restored after each module, so that no
    figure depends on which modules ran before it."""
    out = []
    for name, get, put in (("cv2", "getNumThreads", "setNumThreads"),
                           ("torch", "get_num_threads", "set_num_threads")):
        try:
            lib = importlib.import_module(name)
        except ImportError:
            continue
        out.append((getattr(lib, put), getattr(lib, get)()))
    return out


def _load_average() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def table(figures: dict[str, dict]) -> str:
    rows = [f"{'figure':34} {'median':>10} {'p99':>10} {'unit':>7} {'baseline':>10} "
            f"{'ratio':>7}"]
    for key, f in sorted(figures.items()):
        base = f.get("baseline")
        ratio = f"{base / f['median']:.2f}x" if base and f["median"] else ""
        rows.append(f"{key:34} {f['median']:>10.4g} {f['p99']:>10.4g} {f['unit']:>7} "
                    f"{'' if base is None else f'{base:.4g}':>10} {ratio:>7}")
    return "\n".join(rows)


def main(argv: list[str]) -> int:
    wanted = {name.removeprefix("bench_").removesuffix(".py") for name in argv}
    paths = [p for p in sorted(HERE.glob("bench_*.py"))
             if not wanted or p.stem.removeprefix("bench_") in wanted]
    unknown = wanted - {p.stem.removeprefix("bench_") for p in paths}
    if unknown:
        names = ", ".join(sorted(p.stem.removeprefix("bench_") for p in HERE.glob("bench_*.py")))
        print(f"bench/run.py: no benchmark {', '.join(sorted(unknown))} (there are {names})",
              file=sys.stderr)
        return 2
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() and wanted else {}
    run_id = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    load_before = _load_average()
    this_run: dict[str, dict] = {}
    failed = []
    threads = _thread_settings()
    for path in paths:
        for put, default in threads:
            put(default)
        print(f"== {path.stem}", end=" ", flush=True)
        t0 = time.perf_counter()
        with _captured() as log:
            try:
                figures = _load(path).run()
                error = None
            except Exception:  # one broken benchmark must not hide the others' figures
                sys.stdout.flush()
                sys.stderr.flush()
                error = f"{_tail(log, SHOWN_LINES)}\n{traceback.format_exc(limit=-3).rstrip()}"
        if error is not None:
            print(f"FAILED\n{error}", flush=True)
            failed.append(path.stem)
            continue
        for f in figures.values():
            f["run"] = run_id
        this_run.update(figures)
        print(f"{len(figures)} figure(s) in {time.perf_counter() - t0:.1f} s", flush=True)
    results.update(this_run)
    RESULTS.write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
    print(f"\nrun {run_id} on {os.cpu_count()} CPU(s); load average (1, 5, 15 min) "
          f"{load_before} before, {_load_average()} after")
    print(table(this_run))
    print(f"\nwrote {RESULTS}" + (f"; FAILED: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
