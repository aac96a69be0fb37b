"""The mission's and the campaign's pure parts: outcome from the truth, learning-view
selection (the nest's view among them), starting points, mean trajectories, summaries, option
checks, the default method, CLI errors."""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from homing.deploy.formats.learning_flight import FlightMeta, FlightPose, FlightWriter, read_flight
from homing.deploy.formats.truth import read_truth
from homing.sitl.campaign import (
    CampaignConfig,
    mean_trajectories,
    parse_seeds,
    run_seeds,
    seed_done,
    starting_points_ne,
    summarize,
)
from homing.sitl.mission import (
    MissionConfig,
    Waypoint,
    add_arguments,
    config_from_args,
    homing_outcome,
    nest_frame_time,
    recorded_poses,
    select_views,
    truth_track,
    with_nest_view,
)
from homing.sitl.render import default_lens
from homing.sitl.world import build_world

NEST = (538.0, 573.0)


def _track(points: list[tuple[float, float]], dt: float = 0.5) -> np.ndarray:
    return np.array([(i * dt, NEST[0] + e, NEST[1] + n) for i, (e, n) in enumerate(points)])


def test_outcome_counts_steps_until_first_within_the_radius() -> None:
    # 3 m east, then steps of 0.5 m west: within 0.25 m at t = 3.0 (0.0 m), then overshoots.
    track = _track([(3.0 - 0.5 * k, 0.0) for k in range(9)])
    steps = [0.25 + 0.5 * k for k in range(8)]   # a step sent before each move
    o = homing_outcome(track, NEST, steps, t_start_s=0.0, t_end_s=4.5)
    assert o.success and o.steps == 6 and o.steps_total == 8
    assert o.start_distance_m == 3.0 and o.min_distance_m == 0.0
    assert o.final_distance_m == 1.0 and o.path_length_m == pytest.approx(4.0)
    assert o.time_to_home_s == 3.0 and o.time_s == 4.5


def test_outcome_fails_when_never_within_the_radius() -> None:
    track = _track([(1.0, 0.0), (0.5, 0.2), (0.3, 0.2), (0.28, 0.0)])
    o = homing_outcome(track, NEST, [0.1, 0.6, 1.1], 0.0, 2.0)
    assert not o.success and o.steps is None and o.time_to_home_s is None
    assert o.min_distance_m == pytest.approx(0.28)
    # the radius is a parameter: with 0.3 m the same track is home after three steps
    assert homing_outcome(track, NEST, [0.1, 0.6, 1.1], 0.0, 2.0, 0.3).steps == 3


def test_outcome_needs_a_track() -> None:
    with pytest.raises(ValueError, match="no truth records"):
        homing_outcome(np.zeros((0, 3)), NEST, [], 0.0, 1.0)


def test_truth_track_and_jsonl_skip_a_torn_last_line(tmp_path: Path) -> None:
    path = tmp_path / "truth.jsonl"
    path.write_text('{"t_s": 1.0, "east_m": 1.0, "north_m": 2.0}\n'
                    '{"t_s": 2.0, "east_m": 3.0, "north_m": 4.0}\n{"t_s": 3.0, "ea')
    records = read_truth(path)
    assert len(records) == 2
    assert truth_track(records, 1.5).tolist() == [[2.0, 3.0, 4.0]]
    path.write_text('{"t_s": 1.0}\nnot json\n{"t_s": 2.0}\n')
    with pytest.raises(ValueError, match="truth.jsonl:2"):
        read_truth(path)


def test_select_views_keeps_the_frame_nearest_each_point(tmp_path: Path) -> None:
    lens = default_lens(64)
    recorded = tmp_path / "recorded"
    frames = []
    with FlightWriter(recorded, FlightMeta(lens=lens, nest_ned_m=(0.0, 0.0))) as w:
        # passes through (0, 0) and (1, 0) at 0.02 m spacing, then far away
        for k, north in enumerate(np.arange(0.0, 1.2, 0.02)):
            frame = np.full((64, 64), k % 256, dtype=np.uint8)
            frames.append(frame)
            w.append(frame, FlightPose(float(k), float(north), 0.0, -1.89, 0.0, "ekf"))
    waypoints = [Waypoint(0.0, 0.0, 0.0, 0.5), Waypoint(1.0, 0.0, 49.5, 50.5),
                 Waypoint(0.5, 0.01, -1.0, -0.5)]   # the last: no frame while hovering
    world = build_world("landmarks", 1)
    info = select_views(recorded, waypoints, tmp_path / "flight", {"pattern": "test"}, world,
                        NEST)
    flight = read_flight(tmp_path / "flight")
    assert info["views"] == 3 == len(flight) and info["points_without_view"] == []
    assert [p.north_m for p in flight.poses] == pytest.approx([0.0, 0.5, 1.0])
    assert np.array_equal(flight.frame(2), frames[50])
    assert flight.meta.vehicle["pattern"] == "test" and flight.meta.origin_enu_m == NEST
    # a point with no frame within 0.1 m is reported, and too few views is an error
    far = [Waypoint(5.0, 5.0, 0, 1)] * 4 + waypoints[:1]
    with pytest.raises(ValueError, match="only 1 of 5 learning points"):
        select_views(recorded, far, tmp_path / "flight2", {}, world, NEST)


def _record_climb_and_hover(folder: Path) -> list[np.ndarray]:
    """A recorder's flight: the climb over the nest (a frame per 0.3 m up to 1.8 m), a frame
    2 cm beside the nest at 1.89 m, then 1 m north."""
    poses = [(0.0, 0.0, -h) for h in np.arange(0.3, 1.81, 0.3)]
    poses += [(0.0, 0.02, -1.89), (0.5, 0.0, -1.89), (1.0, 0.0, -1.89)]
    frames = []
    with FlightWriter(folder, FlightMeta(lens=default_lens(64), nest_ned_m=(0.0, 0.0))) as w:
        for k, (n, e, d) in enumerate(poses):
            frames.append(np.full((64, 64), k, dtype=np.uint8))
            w.append(frames[-1], FlightPose(float(k), n, e, d, 0.0, "ekf"))
    return frames


def test_the_nest_view_is_the_frame_at_flight_altitude(tmp_path: Path) -> None:
    recorded = tmp_path / "recorded"
    assert recorded_poses(recorded) == ()       # the recorder has not started yet
    frames = _record_climb_and_hover(recorded)
    poses = recorded_poses(recorded)
    assert len(poses) == 9
    # the climb's frames are over the nest but low: the first at the nest is the one at 1.89 m
    assert nest_frame_time(poses, 1.89) == 6.0
    assert nest_frame_time(poses, 1.89, tol_m=0.01) is None
    # the hover's window holds the climb too; with the altitude the frame at 1.89 m is chosen,
    # without it (horizontal distance only) the climb's first frame, 1.6 m low
    points = [Waypoint(0.0, 0.0, 0.0, 6.5), Waypoint(0.5, 0.0, 6.5, 7.5),
              Waypoint(1.0, 0.0, 7.5, 8.5)]
    info = select_views(recorded, points, tmp_path / "flight", {}, build_world("landmarks", 1),
                        NEST, altitude_m=1.89)
    flight = read_flight(tmp_path / "flight")
    assert np.array_equal(flight.frame(0), frames[6]) and info["views"] == 3
    assert info["nest_view_m"] == pytest.approx(0.02)
    assert info["view_offset_m_max"] == pytest.approx(0.02)
    flat = select_views(recorded, points, tmp_path / "flat", {}, build_world("landmarks", 1),
                        NEST)
    assert np.array_equal(read_flight(tmp_path / "flat").frame(0), frames[0])
    assert flat["nest_view_m"] == 0.0


def test_the_nest_point_takes_the_hover_window() -> None:
    hover = Waypoint(0.0, 0.0, 1.0, 9.0)
    flown = [Waypoint(0.0, 0.0, 20.0, 21.0), Waypoint(0.06, -0.02, 21.0, 22.0)]
    assert with_nest_view(flown, hover) == [hover, flown[1]]
    # a pattern without the nest (the grid's first points) gets it first: one point more
    grid = [Waypoint(-5.0, -5.0, 30.0, 31.0), Waypoint(-5.0, -4.0, 32.0, 33.0)]
    assert with_nest_view(grid, hover) == [hover, *grid]


def test_a_mission_homes_by_view_by_default() -> None:
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert config_from_args(p.parse_args(["--out", "m"])).method == "view"
    assert MissionConfig(out=Path("m")).method == "view"
    for method in ("network", "paper"):
        assert config_from_args(p.parse_args(["--out", "m", "--method", method])).method == method


def test_starting_points_are_on_the_edge_first_north_clockwise() -> None:
    s = starting_points_ne(4, 5.0)
    assert s == pytest.approx(np.array([[5, 0], [0, 5], [-5, 0], [0, -5]]), abs=1e-12)
    assert np.hypot(*starting_points_ne(12, 3.0).T) == pytest.approx(np.full(12, 3.0))


def test_mean_trajectory_per_start_pads_short_runs() -> None:
    runs = [
        {"status": "done", "start_index": 0, "at_steps_enu_m": [[0, 0], [1, 0], [2, 0]]},
        {"status": "done", "start_index": 0, "at_steps_enu_m": [[0, 2], [1, 2]]},
        {"status": "failed", "start_index": 1},
        {"status": "done", "start_index": 1, "at_steps_enu_m": [[5, 5]]},
    ]
    means = mean_trajectories(runs)
    assert list(means) == [0, 1]
    assert means[0].tolist() == [[0, 1], [1, 1], [1.5, 1]]
    assert means[1].tolist() == [[5, 5]]


def test_summary_counts_home_runs_and_mean_steps_over_them() -> None:
    def run(success: bool, steps: int | None, final: float, onboard: str = "arrived") -> dict:
        return {"status": "done", "outcome": {"success": success, "steps": steps,
                                              "final_distance_m": final},
                "onboard": {"onboard_outcome": onboard}}

    results = [run(True, 30, 0.2), run(True, 37, 0.4), run(False, None, 2.5, "max_steps"),
               {"status": "failed", "reason": "boom"}]
    s = summarize(results, "spiral")
    # declared home at 0.2 m (right) and at 0.4 m (a false arrival, though it passed within)
    assert (s.arrived_home, s.false_arrivals) == (1, 1)
    assert (s.runs, s.successes, s.failed_runs, s.mean_steps) == (4, 2, 1, 33.5)
    assert s.final_error_m == [0.2, 0.4, 2.5, None] and s.steps == [30, 37, None, None]
    assert s.mean_final_error_m == pytest.approx(1.033, abs=1e-3)
    assert s.paper == {"runs": 12, "successes": 10, "mean_steps": 33.5}


def test_seeds_table_resumes_finished_seeds_and_sums_over_them(tmp_path: Path,
                                                                monkeypatch) -> None:
    import json
    from dataclasses import asdict

    import homing.sitl.campaign as campaign

    def fake(seed: int, finals: list[float], steps: list[int | None], declared: list[str]):
        results = [{"status": "done", "outcome": {"success": st is not None, "steps": st,
                                                  "final_distance_m": f},
                    "onboard": {"onboard_outcome": d}}
                   for f, st, d in zip(finals, steps, declared, strict=True)]
        return {**asdict(summarize(results, "spiral")), "results": results, "wall_time_s": 60.0}

    docs = {1: fake(1, [0.05, 0.1], [6, 8], ["arrived", "arrived"]),
            2: fake(2, [0.3, 0.07], [None, 5], ["arrived", "arrived"])}
    flown: list[int] = []

    def run_campaign(cfg, command):  # what the real one leaves behind, per seed
        flown.append(cfg.seed)
        cfg.out.mkdir(parents=True)
        (cfg.out / "summary.json").write_text(json.dumps(docs[cfg.seed]))

    monkeypatch.setattr(campaign, "run_campaign", run_campaign)
    cfg = CampaignConfig(out=tmp_path / "c", runs=2)
    table = run_seeds(cfg, [1, 2], "homing-sitl campaign --seeds 1,2")
    assert flown == [1, 2] and seed_done(tmp_path / "c" / "seed1")
    assert table["seeds"]["2"]["arrived_home"] == 1 and table["seeds"]["2"]["false_arrivals"] == 1
    assert table["all"] == {"runs": 4, "arrived_home": 3, "successes": 3, "false_arrivals": 1,
                            "mean_steps": 6.33, "mean_final_distance_m": 0.13,
                            "wall_time_s": 120.0}
    md = (tmp_path / "c" / "seeds.md").read_text()
    assert "| all | 3 / 4 | 1 | 6.33 | 0.130 m | 2.0 min |" in md
    run_seeds(cfg, [1, 2], "again")
    assert flown == [1, 2]   # both finished: nothing flown again
    with pytest.raises(ValueError, match="--seeds: expected distinct forest seeds"):
        parse_seeds("1,1")
    with pytest.raises(ValueError, match="--seeds: expected forest seeds like 1,2,3, got 'a'"):
        parse_seeds("a")


def test_outbound_direction_is_seeded_and_settable() -> None:
    a = MissionConfig(out=Path("x"), seed=1).direction_rad()
    assert a == MissionConfig(out=Path("y"), seed=1).direction_rad()
    assert a != MissionConfig(out=Path("x"), seed=2).direction_rad()
    assert MissionConfig(out=Path("x"), direction_deg=270).direction_rad() == pytest.approx(
        -math.pi / 2)


@pytest.mark.parametrize(("cls", "field", "value", "message"), [
    (MissionConfig, "max_steps", 0, "--max-steps 0"),
    (MissionConfig, "pattern", "zigzag", "--pattern 'zigzag'"),
    (MissionConfig, "outbound_m", -1.0, "--outbound-m -1.0"),
    (CampaignConfig, "runs", 0, "--runs 0"),
    (CampaignConfig, "start_radius_m", 20.0, "--start-radius 20.0"),
    (CampaignConfig, "executor", "slurm", "--executor 'slurm'"),
])
def test_bad_options_name_the_option(cls, field, value, message) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        cls(out=Path("x"), **{field: value})


@pytest.mark.parametrize("argv", [
    ["mission", "--out", "m", "--max-steps", "0"],
    ["campaign", "--out", "c", "--runs", "0"],
    ["soak", "--out", "s", "--missions", "0"],
])
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path: Path, argv: list[str]) -> None:
    r = subprocess.run([sys.executable, "-m", "homing.sitl.cli", *argv], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "must be >= 1" in r.stderr
    assert not (tmp_path / argv[2]).exists()


@pytest.mark.parametrize("onboard, int8, expected", [
    (True, True, [["homing-onboard", "learn", "FLIGHT", "--out", "train/model-int8.onnx",
                   "--preset", "fast", "--seed", "4", "--force", "--int8"]]),
    (True, False, [["homing-onboard", "learn", "FLIGHT", "--out", "train/model.onnx",
                    "--preset", "fast", "--seed", "4", "--force"]]),
    (False, True, [["homing-train", "FLIGHT", "--out", "train/run", "--preset", "fast",
                    "--seed", "4", "--force"],
                   ["homing-export", "train/run", "--out", "train/model-int8.onnx", "--int8"]]),
])
def test_the_training_stage_runs_the_onboard_learner_or_homing_train(
        tmp_path: Path, monkeypatch, onboard: bool, int8: bool, expected) -> None:
    from homing.sitl import mission

    calls: list[list[str]] = []

    def record(tool: str, args: list, *_: object, **__: object) -> None:
        calls.append([tool, *(str(a).replace(f"{tmp_path}/", "") for a in args)])

    monkeypatch.setattr(mission, "run_tool", record)
    cfg = MissionConfig(out=tmp_path, preset="fast", int8=int8, train_seed=4,
                        learn_onboard=onboard, quiet=True)
    model = mission.stage_train(cfg, Path("FLIGHT"), lambda _text: None)
    assert calls == expected
    assert model == tmp_path / expected[-1][expected[-1].index("--out") + 1]


@pytest.mark.parametrize("int8, model", [(True, "train/model-int8.onnx"),
                                         (False, "train/model.onnx")])
def test_learn_online_records_with_learn_and_the_training_stage_uses_that_model(
        tmp_path: Path, monkeypatch, int8: bool, model: str) -> None:
    from homing.sitl import mission
    from homing.sitl.mission_tools import ToolError

    cfg = MissionConfig(out=tmp_path, int8=int8, train_seed=4, learn_online=True, quiet=True)
    args = [str(a).replace(f"{tmp_path}/", "")
            for a in mission.recorder_args(cfg, "udpin:M", "http://C", tmp_path / "learning")]
    assert args[args.index("--learn"):] == ["--learn", model, "--learn-seed", "4",
                                            *(["--learn-int8"] if int8 else [])]
    assert (tmp_path / "train").is_dir()   # the recorder writes the model there
    plain = mission.recorder_args(MissionConfig(out=tmp_path), "udpin:M", "http://C",
                                  tmp_path / "learning")
    assert "--learn" not in [str(a) for a in plain]
    calls: list[object] = []
    monkeypatch.setattr(mission, "run_tool", lambda *a, **k: calls.append(a))
    with pytest.raises(ToolError, match="wrote no"):
        mission.stage_train(cfg, Path("FLIGHT"), lambda _text: None)
    (tmp_path / model).write_bytes(b"onnx")
    assert mission.stage_train(cfg, Path("FLIGHT"), lambda _text: None) == tmp_path / model
    assert calls == []   # neither homing-train nor homing-onboard learn


def test_learn_online_and_learn_onboard_exclude_each_other() -> None:
    with pytest.raises(ValueError, match="--learn-online and --learn-onboard: choose one"):
        MissionConfig(out=Path("m"), learn_online=True, learn_onboard=True)
