"""Online learning during the learning flight (deploy/online_learning.py): the views kept by
the spacing rule (never the nest; thinned to the memory bound), a uniform replay over all the
views so far, the top-up to the paper's budget, the model written and opened by the engine, and
`homing-onboard record --learn` on a synthetic source: the flight folder whole and the model
there. Seeded throughout; nothing depends on timing."""

from __future__ import annotations

import argparse
import json
import math
import threading
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from homing.deploy import conventions as cv
from homing.deploy import recorder
from homing.deploy.bearing_np import forward_panoramas
from homing.deploy.camera import EndOfSource, Frame
from homing.deploy.dataset import PanoramaDataset
from homing.deploy.engine import InferenceEngine
from homing.deploy.formats.cli import UsageError
from homing.deploy.formats.learning_flight import FlightPose, read_flight
from homing.deploy.lens import LensModel
from homing.deploy.online_learning import (
    LearnerThread,
    OnlineConfig,
    OnlineLearner,
    OnlineLearnError,
    summary_path,
    write_online_model,
)
from homing.deploy.unwarp import Unwarper

LENS = LensModel(image_width_px=240, image_height_px=240, center_x_px=119.5, center_y_px=119.5,
                 radius_inner_px=56.0, radius_outer_px=118.0, yaw_offset_deg=10.0)


def _panos(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, cv.PANO_ROWS, cv.PANO_COLS),
                                                dtype=np.uint8)


def _learner(**kw: object) -> OnlineLearner:
    return OnlineLearner((0.0, 0.0), 0.0, OnlineConfig(**kw))  # type: ignore[arg-type]


class _Calls:
    """Records the (slot, roll) of every engine step (the steps still run)."""

    def __init__(self, learner: OnlineLearner) -> None:
        self.calls: list[tuple[int, int]] = []
        step = learner.engine.step

        def spy(locations, rolls, targets, adam):  # noqa: ANN001, ANN202
            self.calls.append((int(locations[0]), int(rolls[0])))
            return step(locations, rolls, targets, adam)

        learner.engine.step = spy  # type: ignore[method-assign]


def test_views_are_kept_by_the_spacing_rule_and_never_at_the_nest() -> None:
    learner = _learner(max_views=10, spacing_m=0.1, spacing_rel=0.25)
    panos = _panos(7)
    # spacing = max(0.1, 0.25 d): 0.1 m up to 0.4 m from the nest, 0.5 m at 2 m
    offsets = [(0.03, 0.0), (0.3, 0.0), (0.35, 0.0), (0.45, 0.0), (2.0, 0.0), (2.4, 0.0),
               (2.0, 0.6)]
    kept = [learner.add(p, n, e, 0.0, i) for i, (p, (n, e)) in enumerate(zip(panos, offsets,
                                                                              strict=True))]
    assert kept == [False, True, False, True, True, False, True]
    assert [v.frame for v in learner.views] == [1, 3, 4, 6]
    assert learner.excluded(0.05, 0.0) and not learner.excluded(0.051, 0.0)
    # a view's labels are the dataset's for its position and yaw
    ds = PanoramaDataset(panos[1:2], [[0.3, 0.0]], [0.0], (0.0, 0.0))
    np.testing.assert_array_equal(learner.labels[learner.views[0].slot], ds.labels)
    np.testing.assert_array_equal(learner.panoramas[learner.views[0].slot], panos[1])


def test_a_full_buffer_thins_the_views_to_cover_the_flight() -> None:
    learner = _learner(max_views=4, spacing_m=0.5, spacing_rel=0.0, thin_factor=2.0)
    kept = [learner.add(_panos(1, i)[0], 1.0 + 0.5 * i, 0.0, 0.0, i) for i in range(12)]
    # a line, 0.5 m apart: 0-3 fill the buffer; 4 doubles the spacing (1 and 3 go), 6 fills it
    # again, 8 doubles it again (2 and 6 go); the first view stays, the last is near the end
    assert kept == [True] * 5 + [False, True, False, True] + [False] * 3
    assert [v.frame for v in learner.views] == [0, 4, 8]
    assert learner.scale == 4.0 and learner.dropped_views == 4
    assert len({v.slot for v in learner.views} | set(learner.free)) == 4  # no slot lost


def test_replay_draws_uniformly_from_all_views_so_far_and_cycles_the_rolls() -> None:
    learner = _learner(max_views=3, seed=5)
    calls = _Calls(learner)
    panos = _panos(3)
    assert learner.step(10) == 0  # nothing to learn from yet
    learner.add(panos[0], 1.0, 0.0, 0.0, 0)
    learner.step(360)
    assert learner.steps_per_kept_view() == [360]
    assert sorted(r for _, r in calls.calls) == list(range(360))  # every roll once a cycle
    learner.add(panos[1], 0.0, 1.0, 0.0, 1)
    learner.add(panos[2], -1.0, 0.0, 0.0, 2)
    learner.step(3000)
    late = Counter(slot for slot, _ in calls.calls[360:])
    # the seeded draw: 1000 a view expected, binomial sd 26
    assert sorted(late) == [0, 1, 2] and all(abs(c - 1000) < 80 for c in late.values())
    assert learner.steps_per_kept_view() == [360 + late[0], late[1], late[2]]
    assert learner.steps == 3360 and len(learner.losses) == 3360


def test_the_top_up_fills_every_view_to_its_steps_then_passes_over_all() -> None:
    learner = _learner(max_views=4, steps_per_view=50, seed=1)
    calls = _Calls(learner)
    for i, pano in enumerate(_panos(4)):
        learner.add(pano, 1.0 + i, 0.0, 0.0, i)
        learner.step(10 + 30 * (i == 0))   # view 0 gets 40 + its share of 3 x 10
    before = learner.steps_per_kept_view()
    assert learner.budget == 200 and learner.steps == 70 and before[0] >= 40
    fill = sum(50 - s for s in before if s < 50)
    taken = learner.top_up()
    after = learner.steps_per_kept_view()
    assert min(after) >= 50 and learner.steps >= learner.budget
    assert taken == fill + max(200 - (70 + fill), 4) and taken == learner.steps - 70
    assert sorted(slot for slot, _ in calls.calls[-4:]) == [0, 1, 2, 3]  # a last whole pass
    assert learner.top_up() == 4  # nothing to fill, over the budget: still one whole pass
    assert sorted(slot for slot, _ in calls.calls[-4:]) == [0, 1, 2, 3]


def test_top_up_passes_reach_the_budget() -> None:
    learner = _learner(max_views=4, steps_per_view=50, seed=1)
    calls = _Calls(learner)
    for i, pano in enumerate(_panos(4)):
        learner.add(pano, 1.0 + i, 0.0, 0.0, i)
    learner.views[0].steps = learner.views[1].steps = 100  # as if trained (bookkeeping only)
    # views 2 and 3 are filled to 50 (100 steps), then 25 passes reach the budget of 200
    assert learner.top_up() == 200 and learner.steps == 200
    assert sorted(Counter(slot for slot, _ in calls.calls[:100]).items()) == [(2, 50), (3, 50)]
    top = [slot for slot, _ in calls.calls[100:]]
    assert all(sorted(top[k:k + 4]) == [0, 1, 2, 3] for k in range(0, 100, 4))


def test_the_model_is_written_and_the_engine_opens_it(tmp_path: Path) -> None:
    learner = OnlineLearner((0.0, 0.0), math.radians(LENS.yaw_offset_deg),
                            OnlineConfig(max_views=3, steps_per_view=4))
    with pytest.raises(OnlineLearnError, match="no view"):
        learner.dataset()
    for i, pano in enumerate(_panos(3)):
        learner.add(pano, 1.0, -1.0 + i, 0.3 * i, i)
    learner.top_up()
    out = tmp_path / "model.onnx"
    line = write_online_model(learner, LENS, out, int8=True, summary={"steps_in_flight": 0})
    assert line["int8"] and line["output_abs_max"] <= 1e-5
    engine = InferenceEngine(out, LENS)
    # the engine's output is the numpy network's (int8 fc1: within a few degrees)
    got = engine.infer(learner.panoramas[0])
    want = forward_panoramas(learner.state, learner.panoramas[:1])[0]
    assert abs(float(cv.wrap_angle(got.angle_rad - math.atan2(want[1], want[0])))) < 0.1


def test_the_thread_takes_every_queued_frame_then_writes_the_model(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    frames = rng.integers(0, 256, (6, 240, 240), dtype=np.uint8)
    learner = OnlineLearner((0.0, 0.0), 0.0, OnlineConfig(max_views=6, steps_per_view=3))
    out = tmp_path / "m.onnx"
    thread = LearnerThread(learner, Unwarper(LENS), LENS, out, False, "test", queue_size=6)
    for i, (n, e) in enumerate([(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (0.0, 1.02), (-1.0, 0.0),
                                (0.0, -1.0)]):
        thread.offer(frames[i], FlightPose(float(i), n, e, -1.5, 0.0, "test"), i)
    thread.start()   # started after the offers: nothing is dropped whatever the timing
    summary = thread.finish()
    assert summary is not None and out.exists()
    # the nest's frame is never queued; (0, 1.02) is, as no view was kept when it was offered,
    # and the thread then finds it too near (0, 1)
    assert summary["views_kept"] == 4 and summary["frames_not_wanted"] == 1
    assert summary["frames_queued"] == 5
    assert summary["frames_dropped_queue_full"] == 0
    assert summary["samples"] >= 12 and summary["steps_after_landing"] >= 4
    assert summary["samples"] == summary["steps_in_flight"] + summary["steps_after_landing"]
    assert json.loads(summary_path(out).read_text())["views_kept"] == 4
    assert 0 <= summary["train_error_deg_mean"] <= 180


# --- homing-onboard record --learn ------------------------------------------------------------


@dataclass(frozen=True)
class _Tel:
    autopilot: str = "ardupilot"
    system_id: int = 1


class _History:
    """Poses on a circle of 1 m around the nest, one per frame time."""

    last_tel = _Tel()

    def pose_at(self, t_s: float) -> FlightPose:
        a = 0.5 * t_s
        return FlightPose(t_s, math.cos(a), math.sin(a), -1.5, a, "ekf")

    def wait_pose(self, t_s: float, timeout_s: float) -> FlightPose:
        return self.pose_at(t_s)

    def clock(self) -> float:
        return 100.0

    def to_host(self, t_s: float) -> float:
        return t_s


class _Camera:
    """`n` noise frames 1 s apart, then the end of the source (a stop, as a signal gives,
    during the read after `stop_at` frames: that frame is the last recorded)."""

    def __init__(self, n: int, stop: threading.Event, stop_at: int | None = None) -> None:
        self.images = np.random.default_rng(4).integers(0, 256, (n, 240, 240), dtype=np.uint8)
        self.i, self.stop, self.stop_at = 0, stop, stop_at

    def read_latest(self, max_age_s: float, newer_than_s: float | None = None,
                    timeout_s: float = 0.5) -> Frame:
        if self.i == self.stop_at:
            self.stop.set()   # as SIGINT/SIGTERM do
        if self.i >= len(self.images):
            raise EndOfSource("end")
        self.i += 1
        return Frame(self.images[self.i - 1], float(self.i), self.i)


def _args(tmp_path: Path, **kw: object) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    recorder.add_arguments(p)
    args = p.parse_args(["--mavlink", "udp:127.0.0.1:1", "--camera", "fake", "--calib", "c",
                         "--out", str(tmp_path / "flight"), "--min-spacing-m", "0.2",
                         "--learn", str(tmp_path / "model.onnx"), "--learn-max-views", "4"])
    for k, v in kw.items():
        setattr(args, k, v)
    return args


@pytest.mark.parametrize("stop_at", [None, 5])
def test_record_with_learn_keeps_the_whole_flight_and_writes_the_model(
        tmp_path: Path, stop_at: int | None) -> None:
    stop = threading.Event()
    args = _args(tmp_path)
    learner: list = []
    code = recorder._record(args, LENS, (0.0, 0.0), _Camera(8, stop, stop_at), _History(),
                            None, stop, learner)
    flight = read_flight(tmp_path / "flight")  # whole before the learner's top-up
    assert code == 0 and len(learner) == 1
    assert recorder.finish_learning(args, learner[0], code) == 0
    assert len(flight) == (8 if stop_at is None else 6) and not flight.warnings  # the 6th read
    summary = json.loads(summary_path(tmp_path / "model.onnx").read_text())
    assert (tmp_path / "model.onnx").exists()
    # which frames become views depends on how far the thread has got (the recorder skips a
    # frame the learner would not keep now); the rule itself is tested above
    assert 1 <= summary["views_kept"] <= 4
    assert summary["samples"] >= 360 * summary["views_kept"]
    InferenceEngine(tmp_path / "model.onnx", LENS)


def test_record_learn_options_are_checked(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="--learn-max-views must be >= 1"):
        recorder.check_learn_args(_args(tmp_path, learn_max_views=0))
    with pytest.raises(UsageError, match="inside the flight folder"):
        recorder.check_learn_args(_args(tmp_path, learn=tmp_path / "flight" / "m.onnx"))
    with pytest.raises(UsageError, match="--learn-int8 needs --learn"):
        recorder.check_learn_args(_args(tmp_path, learn=None, learn_int8=True))
    with pytest.raises(UsageError, match="no folder"):
        recorder.check_learn_args(_args(tmp_path, learn=tmp_path / "x" / "m.onnx"))
