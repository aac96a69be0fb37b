"""Online learning during the learning flight: `homing-onboard record --learn MODEL.onnx`.

While the vehicle flies the pattern, a background thread trains BearingNet (the numpy engine of
deploy/bearing_np.py, the paper preset's Adam 9e-4, batch 1) on the views recorded so far, so
that the model is ready soon after landing instead of an epoch later.

- **Views kept** (`OnlineLearner.wants`): a recorded frame becomes a training view when it is
  farther than `exclude_radius_m` from the nest (its label is undefined there, as in
  `PanoramaDataset`) and at least `spacing(p) = scale * max(spacing_m, spacing_rel * |p -
  nest|)` from every kept view: denser near the nest, where the home direction turns fastest
  with position (the paper's spiral has the same shape: its points are 0.25 r apart). At most
  `max_views`: when a view is wanted and the buffer is full, `scale` grows by `thin_factor`
  and the kept views are thinned greedily in the order they came (the first one stays), so the
  views always cover the whole flight so far. The memory is preallocated: the uint8 panoramas
  (0.36 MB a view) and their PatchBank layout (1.45 MB a view).
- **Replay**: every step draws its view uniformly from all the views kept so far (its gaze
  roll from that view's own shuffled cycle of the 360 rolls), so an early view keeps being
  trained on while later ones come in; without it, a network trained on the views in flight
  order forgets the first ones (catastrophic forgetting). This is plain experience replay of
  the raw inputs: it is affordable because a view is 0.36 MB and the network 11k weights.
  Latent replay (Pellegrini et al. 2020) would instead freeze the lower layers after a while
  and keep each view's activations at that layer (conv2's 4 x 12 x 112 = 5376 floats, 21 kB
  instead of 1.45 MB of patches), training only the layers above on them: 70x less memory a
  view and a cheaper step (no conv1 forward or backward), at the cost of features that stop
  adapting, and of gaze rolls (a roll of the input is not a roll of conv2's output at stride
  16: 5 columns a degree), which would have to be stored per roll or restricted to multiples of
  16 columns.
- **After landing** (`OnlineLearner.top_up`): uniform replay gives the views that came last
  only a few steps (11-18 in the missions of docs/train.md, where the first got 4,700: the
  outer ring of a spiral is flown last), so first every view is brought up to `steps_per_view`
  (360, the paper's steps a view) in one shuffled sequence, then the steps are topped up to
  at least the paper's budget for the kept views (360 a view, one epoch's worth) in shuffled
  passes over every kept view (each view once a pass), ending with at least one pass.

`OnlineLearner` is the synchronous core (`add` a view, `step(n)`, `top_up()`): seeded and
deterministic. `LearnerThread` drives it beside the recorder: the recorder hands it frames
through a bounded queue and never waits on it (a full queue drops the frame, for the learner
only; the flight folder gets every frame), and the thread lowers its own priority.
"""

from __future__ import annotations

import json
import math
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.bearing_np import (
    Adam,
    Engine,
    PatchBank,
    State,
    init_state,
    limit_blas_threads,
)
from homing.deploy.dataset import DEFAULT_EXCLUDE_RADIUS_M, GAZES_PER_LOCATION, PanoramaDataset
from homing.deploy.formats.text import write_text_atomically
from homing.deploy.learning import PRESETS, angular_errors_deg, predict_all

PAPER: Final = PRESETS["paper"]
REFERENCE_NAME: Final = "numpy (homing-onboard record --learn)"
NICE: Final = 10


class OnlineLearnError(ValueError):
    """An online-learning option is unusable; the message names it."""


@dataclass(frozen=True)
class OnlineConfig:
    max_views: int = 150
    spacing_m: float = 0.1           # the least distance between kept views
    spacing_rel: float = 0.25        # ... or this fraction of the distance from the nest
    thin_factor: float = 1.5         # the spacing's growth when the buffer is full
    steps_per_view: int = GAZES_PER_LOCATION   # the paper's budget: one epoch of the views
    lr: float = PAPER.lr
    seed: int = 0
    exclude_radius_m: float = DEFAULT_EXCLUDE_RADIUS_M

    def check(self) -> None:
        checks = [(self.max_views >= 1, f"--learn-max-views must be >= 1, got {self.max_views}"),
                  (self.spacing_m > 0, f"spacing_m must be > 0, got {self.spacing_m}"),
                  (self.spacing_rel >= 0, f"spacing_rel must be >= 0, got {self.spacing_rel}"),
                  (self.thin_factor > 1, f"thin_factor must be > 1, got {self.thin_factor}"),
                  (self.steps_per_view >= 1,
                   f"steps_per_view must be >= 1, got {self.steps_per_view}"),
                  (self.lr > 0, f"lr must be > 0, got {self.lr}"),
                  (self.exclude_radius_m >= 0,
                   f"exclude_radius_m must be >= 0, got {self.exclude_radius_m}")]
        for ok, message in checks:
            if not ok:
                raise OnlineLearnError(message)


@dataclass
class View:
    """A kept view: its slot in the preallocated buffers, where it was, how it was trained."""

    slot: int
    frame: int               # the recorder's frame index (poses.csv row)
    north_m: float
    east_m: float
    yaw_rad: float
    added_at_step: int
    steps: int = 0
    rolls: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    cursor: int = 0


class OnlineLearner:
    """The synchronous core: views come in one at a time, steps run when asked."""

    def __init__(self, nest_ned_m: tuple[float, float], mount_offset_rad: float = 0.0,
                 config: OnlineConfig = OnlineConfig()) -> None:
        config.check()
        self.config = config
        self.nest = (float(nest_ned_m[0]), float(nest_ned_m[1]))
        self.mount_offset_rad = float(mount_offset_rad)
        n = config.max_views
        self.panoramas = np.zeros((n, cv.PANO_ROWS, cv.PANO_COLS), np.uint8)
        self.bank = PatchBank(self.panoramas)  # preallocated; a slot is filled when it is used
        self.bank.bank.flags.writeable = True  # it owns its buffer; the engine only reads it
        self.labels = np.zeros((n, GAZES_PER_LOCATION, 2), np.float32)
        self.state: State = init_state(config.seed)
        self.adam = Adam(self.state, lr=config.lr)
        self.engine = Engine(self.state, self.bank, 1)
        self.rng = np.random.default_rng([config.seed, 2])
        self.views: list[View] = []
        self.free = list(range(n - 1, -1, -1))  # pop() gives slot 0 first
        self.scale = 1.0
        self.steps = 0
        self.dropped_views = 0   # kept once, thinned out later
        self.losses: list[float] = []

    # --- views ----------------------------------------------------------------------------

    def _spacing(self, north_m: float, east_m: float, scale: float) -> float:
        d = math.hypot(north_m - self.nest[0], east_m - self.nest[1])
        return scale * max(self.config.spacing_m, self.config.spacing_rel * d)

    def _far_from(self, north_m: float, east_m: float, others: list[View], scale: float
                  ) -> bool:
        s = self._spacing(north_m, east_m, scale)
        return all(math.hypot(north_m - v.north_m, east_m - v.east_m) >= s for v in others)

    def excluded(self, north_m: float, east_m: float) -> bool:
        """At the nest: never a training view (PanoramaDataset's rule, distance <= radius)."""
        return not math.hypot(north_m - self.nest[0],
                              east_m - self.nest[1]) > self.config.exclude_radius_m

    def wants(self, north_m: float, east_m: float) -> bool:
        """Whether a frame at (north, east) would be kept now (cheap: no unwarp needed)."""
        return (not self.excluded(north_m, east_m)
                and self._far_from(north_m, east_m, self.views, self.scale))

    def _thin(self) -> None:
        """Grow the spacing until the kept views, thinned in their order, leave a slot free."""
        while len(self.views) >= self.config.max_views:
            self.scale *= self.config.thin_factor
            kept: list[View] = []
            for v in self.views:
                if self._far_from(v.north_m, v.east_m, kept, self.scale):
                    kept.append(v)
                else:
                    self.free.append(v.slot)
                    self.dropped_views += 1
            self.views = kept

    def add(self, panorama: NDArray[np.uint8], north_m: float, east_m: float, yaw_rad: float,
            frame: int = -1) -> bool:
        """Keep the view if the rule wants it (thinning the kept ones if the buffer is full)."""
        if not self.wants(north_m, east_m):
            return False
        if not self.free:
            self._thin()
            if not self.wants(north_m, east_m):  # the wider spacing may rule it out too
                return False
        slot = self.free.pop()
        self.panoramas[slot] = panorama
        self.bank.bank[slot] = PatchBank(self.panoramas[slot:slot + 1]).bank[0]
        # the labels of its 360 rolls, by the dataset's own conventions
        self.labels[slot] = PanoramaDataset(
            self.panoramas[slot:slot + 1], [[north_m, east_m]], [yaw_rad], self.nest,
            exclude_radius_m=self.config.exclude_radius_m,
            mount_offset_rad=self.mount_offset_rad).labels
        self.views.append(View(slot, frame, float(north_m), float(east_m), float(yaw_rad),
                               added_at_step=self.steps))
        return True

    # --- training -------------------------------------------------------------------------

    def _step_on(self, view: View) -> float:
        if view.cursor >= len(view.rolls):  # a new shuffled cycle of the 360 rolls
            view.rolls = self.rng.permutation(GAZES_PER_LOCATION)
            view.cursor = 0
        roll = int(view.rolls[view.cursor])
        view.cursor += 1
        loss = self.engine.step(np.array([view.slot]), np.array([roll]),
                                self.labels[view.slot, roll][None], self.adam)
        view.steps += 1
        self.steps += 1
        self.losses.append(loss)
        return loss

    def step(self, n: int) -> int:
        """n replay steps, each on a view drawn uniformly from all kept so far; returns the
        steps taken (0 before the first view)."""
        if not self.views:
            return 0
        for _ in range(n):
            self._step_on(self.views[int(self.rng.integers(len(self.views)))])
        return n

    @property
    def budget(self) -> int:
        """The paper's steps for the kept views: steps_per_view (360) a view."""
        return self.config.steps_per_view * len(self.views)

    def top_up(self, stop: Callable[[], bool] | None = None) -> int:
        """After landing: first every view that has had fewer than steps_per_view (360) steps
        gets the difference (one shuffled sequence: uniform replay gives the views that came
        last only a few steps), then shuffled passes over every kept view (each view once a
        pass) up to the budget, at least one pass; returns the steps taken."""
        start = self.steps
        floor = self.config.steps_per_view
        fill = np.repeat(np.arange(len(self.views)),
                         [max(0, floor - v.steps) for v in self.views])
        for i in self.rng.permutation(fill):
            self._step_on(self.views[int(i)])
        n = max(self.budget - self.steps, len(self.views))
        done = 0
        while done < n:
            for i in self.rng.permutation(len(self.views))[: n - done]:
                self._step_on(self.views[int(i)])
                done += 1
            if stop is not None and stop():
                break
        return self.steps - start

    # --- results --------------------------------------------------------------------------

    def dataset(self) -> PanoramaDataset:
        """The kept views as a dataset (in the order they came): the train error's samples and
        write_model's evaluation views."""
        if not self.views:
            raise OnlineLearnError("no view was kept (the flight never left the nest?)")
        slots = [v.slot for v in self.views]
        return PanoramaDataset(self.panoramas[slots],
                               [[v.north_m, v.east_m] for v in self.views],
                               [v.yaw_rad for v in self.views], self.nest,
                               exclude_radius_m=self.config.exclude_radius_m,
                               mount_offset_rad=self.mount_offset_rad)

    def steps_per_kept_view(self) -> list[int]:
        return [v.steps for v in self.views]


def train_error_deg(state: State, dataset: PanoramaDataset) -> NDArray[np.float64]:
    """Angular error (degrees) of every (location, roll) of the dataset."""
    return angular_errors_deg(predict_all(state, dataset), dataset)


def summary_path(model: Path) -> Path:
    return model.with_name(model.stem + ".summary.json")


def write_online_model(learner: OnlineLearner, lens: Any, out: Path, *, int8: bool,
                       summary: dict[str, Any]) -> dict[str, Any]:
    """MODEL.onnx (write_model, checked against the numpy forward), with `summary` and the
    learner's figures in its training metadata (the train error is left to the caller: over
    every (view, roll) it takes longer than the export)."""
    from homing.deploy.bearing_np import forward_panoramas
    from homing.deploy.formats.calib import calibration_hash
    from homing.deploy.model_writer import write_model

    dataset = learner.dataset()
    tail = learner.losses[-max(1, len(learner.losses) // 100):]
    per_view = learner.steps_per_kept_view()
    summary.update(
        trainer="homing-onboard record --learn (numpy, online)", preset="paper (online)",
        seed=learner.config.seed, batch_size=1, lr=learner.config.lr,
        config=asdict(learner.config), locations=dataset.num_locations,
        views_kept=len(learner.views), views_thinned_out=learner.dropped_views,
        spacing_scale=learner.scale, samples=learner.steps, budget=learner.budget,
        final_loss=float(np.mean(tail)) if tail else None,
        steps_per_view_min=min(per_view), steps_per_view_max=max(per_view),
        calibration_hash=calibration_hash(lens), numpy=np.__version__)
    return write_model(learner.state, lens, out, dataset=dataset, training=summary,
                       forward=lambda views: forward_panoramas(learner.state, views),
                       reference_name=REFERENCE_NAME, int8=int8, seed=learner.config.seed,
                       eval_batch=1)


def lower_priority(nice: int = NICE) -> bool:
    """Lower the calling thread's own priority (Linux: a thread is a task with its own nice
    value); elsewhere, or if refused, it runs at the process's."""
    if nice <= 0 or not hasattr(os, "setpriority") or not hasattr(threading, "get_native_id"):
        return False
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(),
                       os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) + nice)
    except OSError:
        return False
    return True


class LearnerThread:
    """Drives an OnlineLearner beside the recorder.

    `offer(image, pose, frame)` never blocks: a frame the learner would not keep is not
    queued (`wants`, a few microseconds), and a full queue drops the frame for the learner
    only. The thread lowers its own priority, caps numpy's BLAS at one thread and trains one
    step at a time between frames. `finish()` (after the flight is closed and the camera
    released) stops the thread once it has taken every queued frame, then tops up, writes the
    model and the summary in the calling thread (at its normal priority: the recording is over)
    and returns the summary (None if the learner failed: the error is printed; the flight is
    not touched)."""

    def __init__(self, learner: OnlineLearner, unwarp: Callable[[NDArray], NDArray[np.uint8]],
                 lens: Any, out: Path, int8: bool, prog: str, queue_size: int = 8,
                 chunk: int = 2, nice: int = NICE) -> None:
        self.learner, self.unwarp, self.lens, self.out, self.int8 = learner, unwarp, lens, out, int8
        self.prog, self.chunk, self.nice = prog, chunk, nice
        self.queue: queue.Queue[tuple[NDArray, Any, int]] = queue.Queue(queue_size)
        self.offered = self.queued = self.queued_drops = self.not_wanted = 0
        self.steps_in_flight = 0
        self.landed = threading.Event()
        self.t_landed: float | None = None
        self.error: BaseException | None = None
        self.niced = False
        self.blas_capped = 0
        self._thread = threading.Thread(target=self._run, name="online-learner", daemon=True)

    def start(self) -> LearnerThread:
        self._thread.start()
        return self

    def offer(self, image: NDArray, pose: Any, frame: int) -> None:
        self.offered += 1
        if not self.learner.wants(pose.north_m, pose.east_m):
            self.not_wanted += 1
            return
        try:
            self.queue.put_nowait((image, pose, frame))
            self.queued += 1
        except queue.Full:
            self.queued_drops += 1

    def _take(self, item: tuple[NDArray, Any, int]) -> None:
        image, pose, frame = item
        if self.learner.wants(pose.north_m, pose.east_m):  # again: views came in meanwhile
            self.learner.add(self.unwarp(image), pose.north_m, pose.east_m, pose.yaw_rad, frame)

    def _drain(self) -> None:
        while True:
            try:
                self._take(self.queue.get_nowait())
            except queue.Empty:
                return

    def _run(self) -> None:
        try:
            self.blas_capped = limit_blas_threads(1)
            self.niced = lower_priority(self.nice)
            while not self.landed.is_set():
                self._drain()
                if self.learner.views:
                    self.steps_in_flight += self.learner.step(self.chunk)
                else:
                    try:
                        self._take(self.queue.get(timeout=0.1))
                    except queue.Empty:
                        pass
            self._drain()  # frames recorded before the landing are all the learner's
        except BaseException as e:  # reported by finish(); the recorder's flight is whole
            self.error = e

    def _finish(self) -> dict[str, Any]:
        learner = self.learner
        views_at_landing = len(learner.views)
        t0 = time.perf_counter()
        after = learner.top_up()
        t_trained = time.perf_counter()
        summary: dict[str, Any] = {
            "model": str(self.out), "int8": self.int8,
            "frames_offered": self.offered, "frames_queued": self.queued,
            "frames_dropped_queue_full": self.queued_drops,
            "frames_not_wanted": self.not_wanted, "views_at_landing": views_at_landing,
            "steps_in_flight": self.steps_in_flight, "steps_after_landing": after,
            "thread_niced": self.niced, "blas_threads_capped": self.blas_capped,
            "top_up_s": round(t_trained - t0, 3)}
        line = write_online_model(learner, self.lens, self.out, int8=self.int8,
                                  summary=summary)
        assert self.t_landed is not None
        summary["landing_to_model_s"] = round(time.monotonic() - self.t_landed, 3)
        summary["export_s"] = round(time.perf_counter() - t_trained, 3)
        summary["eval_error_deg_mean"] = line.get("eval_error_deg_mean")  # 10-degree gazes
        errors = train_error_deg(learner.state, learner.dataset())  # every (view, roll)
        summary["train_error_deg_mean"] = float(errors.mean())
        summary["train_error_deg_std"] = float(errors.std())
        write_text_atomically(summary_path(self.out), json.dumps(summary, indent=1) + "\n")
        return summary

    def finish(self) -> dict[str, Any] | None:
        self.t_landed = time.monotonic()
        self.landed.set()
        self._thread.join()
        try:
            if self.error is not None:
                raise self.error
            return self._finish()
        except Exception as e:
            print(f"{self.prog}: the online learner failed, no model written: "
                  f"{type(e).__name__}: {e}", file=sys.stderr)
            return None
