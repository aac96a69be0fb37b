"""`homing-eval closed-loop`: the onboard pipeline and decisions in the flight's own world,
without the SITL vehicle. With the view method, an untrained network does not matter near home:
from 0.4 m out every run must localise against the stored views and be declared home, by the
truth, within 0.25 m."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from homing.sitl.learning_flight import fly
from homing.sitl.patterns import spiral_offsets
from homing.sitl.render import default_lens
from homing.sitl.world import build_world
from homing.train.cli import eval_main


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cl") / "flight"
    fly(build_world("forest", 1), out, spiral_offsets()[:40], size_px=240)
    return out


def test_closed_loop_by_view_gets_home_from_near(flight: Path, model_factory, tmp_path: Path,
                                                 capsys) -> None:
    model = model_factory(default_lens(240), 0, "cl.onnx")
    out = tmp_path / "r.json"
    assert eval_main(["closed-loop", str(flight), "--model", str(model), "--starts", "3",
                      "--radius", "0.4", "--max-steps", "10", "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    result = json.loads(out.read_text())
    assert printed["home"] == result["home"] == 3 and result["false_arrivals"] == 0
    for run in result["per_run"]:
        assert run["outcome"] == "arrived" and run["final_distance_m"] <= 0.25
        assert set(run["modes"]) <= {"localised", "arrived"}


def test_closed_loop_by_perfect_memory_gets_home_under_evening_light(
        flight: Path, model_factory, tmp_path: Path) -> None:
    """Issue 17: the homing under another light than the learning flight's; the absolute
    nest ratio stays above the near zone's, the light-corrected one opens it."""
    model = model_factory(default_lens(240), 0, "cl.onnx")
    out = tmp_path / "r.json"
    assert eval_main(["closed-loop", str(flight), "--model", str(model), "--starts", "3",
                      "--radius", "0.4", "--max-steps", "10", "--method", "perfect-memory",
                      "--conditions", "evening", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["method"] == "perfect-memory" and result["conditions"] == "evening"
    assert result["config"]["no_veto"] is False and result["config"]["fixed_step"] is False
    assert result["home"] == 3 and result["false_arrivals"] == 0
    for run in result["per_run"]:
        assert run["outcome"] == "arrived" and run["final_distance_m"] <= 0.25


def test_closed_loop_refuses_bad_options(flight: Path, model_factory) -> None:
    from homing.deploy.formats.cli import UsageError
    from homing.train import closed_loop

    model = model_factory(default_lens(240), 0, "cl.onnx")
    parser = __import__("argparse").ArgumentParser()
    closed_loop.add_arguments(parser)
    with pytest.raises(UsageError, match="--no-veto is for --method view, not paper"):
        closed_loop.run(parser.parse_args([str(flight), "--model", str(model), "--method",
                                           "paper", "--no-veto"]))
    with pytest.raises(UsageError, match="--method paper: one gaze"):
        closed_loop.run(parser.parse_args([str(flight), "--model", str(model), "--method",
                                           "paper", "--gazes", "9"]))
