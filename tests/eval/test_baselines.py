"""The baselines (train/baselines.py) on inputs whose answer is known by construction, and
`homing-eval baselines` end to end on small noise-frame flights with its argument errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from eval_flight_support import GRID, SCATTER, stub_run, write_flight

from homing.deploy.formats.view_memory import ViewMemory, load_view_memory
from homing.deploy.ridf import CODE_COLS, normalise_code
from homing.train.baselines import (
    descent_relative_rad,
    neighbourhood,
    perfect_memory_relative_rad,
    plane_gradients,
)
from homing.train.cli import eval_main
from homing.train.evaluate import EvaluationError


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def test_perfect_memory_takes_the_matching_views_label_turned_by_the_roll() -> None:
    rng = np.random.default_rng(3)
    codes = np.stack([normalise_code(rng.normal(size=(8, CODE_COLS))) for _ in range(5)])
    offsets = np.array([[2.0, 0.0], [0.0, 3.0], [-1.0, -1.0], [0.5, 0.0], [3.0, 4.0]])
    gazes = np.array([0.3, -1.2, 2.0, 0.0, 0.7])
    memory = ViewMemory(codes, offsets, gazes, "test")
    looks, expected = [], []
    for j, turn_deg in ((1, 25), (4, -70), (2, 0), (0, 179)):
        # A look whose gaze is turn_deg counter-clockwise of stored view j sees its scene
        # turn_deg columns further right (one code column = 1 degree).
        looks.append(np.roll(codes[j], turn_deg, axis=1))
        look_gaze = gazes[j] - math.radians(turn_deg)
        home = math.atan2(-offsets[j, 1], -offsets[j, 0])
        expected.append(wrap(home - look_gaze))
    got = perfect_memory_relative_rad(looks, memory)
    np.testing.assert_allclose([wrap(g - e) for g, e in zip(got, expected, strict=True)], 0.0,
                               atol=1e-6)


def test_descent_of_a_bowl_points_at_its_bottom_on_the_grid() -> None:
    axis = np.arange(-2.0, 2.01, 0.5)
    nn, ee = np.meshgrid(axis, axis, indexing="ij")
    pts = np.stack([nn.ravel(), ee.ravel()], axis=1)
    bottom = np.array([0.25, -0.5])
    d = np.sum((pts - bottom) ** 2, axis=1)
    interior = np.flatnonzero((np.abs(pts) < 1.9).all(axis=1))
    g = plane_gradients(pts, d, at=interior)
    np.testing.assert_allclose(g, 2 * (pts[interior] - bottom), atol=1e-9)  # central diff.
    rel = descent_relative_rad(g, np.zeros(len(interior)))  # gaze north: rel = bearing
    to_bottom = np.arctan2(bottom[1] - pts[interior, 1], bottom[0] - pts[interior, 0])
    away = np.hypot(*(pts[interior] - bottom).T) > 0
    np.testing.assert_allclose(np.angle(np.exp(1j * (rel - to_bottom)))[away], 0.0, atol=1e-9)


def test_descent_gradient_of_a_plane_on_a_spiral_and_relative_to_the_gaze() -> None:
    theta = np.arange(0.0, 8 * np.pi, 0.08 * np.pi)
    r = 0.25 * theta
    pts = np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1)
    d = 3.0 + 0.4 * pts[:, 0] - 0.7 * pts[:, 1]
    g = plane_gradients(pts, d)
    np.testing.assert_allclose(g, np.tile([0.4, -0.7], (len(pts), 1)), atol=1e-9)
    # D grows north: descend south; seen from a gaze east that is 90 deg clockwise
    rel = descent_relative_rad(np.array([[1.0, 0.0], [1.0, 0.0]]), np.array([0.0, np.pi / 2]))
    np.testing.assert_allclose(np.abs(rel[0]), np.pi)
    np.testing.assert_allclose(rel[1], np.pi / 2)


def test_neighbourhood_grows_until_it_spans_two_directions() -> None:
    line = np.stack([np.arange(8) * 0.1, np.zeros(8)], axis=1)
    pts = np.vstack([line, [[0.0, 1.0]]])
    sel = neighbourhood(pts, 0)
    assert 8 in sel and len(sel) == 9
    assert sorted(neighbourhood(np.vstack([line[:4], [[0.0, 0.35]]]), 0)) == [0, 1, 2, 3, 4]
    with pytest.raises(EvaluationError, match="do not span two directions"):
        neighbourhood(line, 0)


# --- the command ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def flights(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("baselines")
    return {"grid": write_flight(root / "grid", GRID),
            "scatter": write_flight(root / "scatter", SCATTER),
            "run": stub_run(root / "run")}


@pytest.mark.slow
def test_baselines_on_their_own_flight_and_with_the_cnn(flights: dict[str, Path],
                                                        tmp_path: Path, capsys) -> None:
    """Scored on the learning flight itself, perfect memory finds each view in memory: the
    error is only the sub-degree parabola refinement of the best turn."""
    out = tmp_path / "b"
    assert eval_main(["baselines", str(flights["grid"]), "--on-flight", str(flights["grid"]),
                      "--out", str(out), "--run", str(flights["run"]), "--timing-looks", "2",
                      "--gazes", "3", "--quiet"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    s = json.loads((out / "summary.json").read_text())
    rows = {r["method"]: r for r in s["baselines"]}
    assert s["source"] == "flight" and s["locations"] == 8 and s["memory_views"] == 9
    assert list(rows) == ["cnn", "cnn_k3", "perfect_memory", "ridf_descent"]
    assert rows["perfect_memory"]["error_deg_mean"] < 0.6
    assert rows["cnn_k3"]["error_deg_mean"] != pytest.approx(rows["cnn"]["error_deg_mean"])
    assert last["perfect_memory"]["error_deg_mean"] == rows["perfect_memory"]["error_deg_mean"]
    # what each method keeps onboard, by the file it would carry
    assert rows["perfect_memory"]["memory_bytes"] == (out / "memory.npz").stat().st_size
    assert rows["ridf_descent"]["memory_bytes"] == (out / "nest_view.npz").stat().st_size
    assert len(load_view_memory(out / "memory.npz")) == 9
    assert len(load_view_memory(out / "nest_view.npz")) == 1
    assert rows["cnn"]["memory_bytes"] == 4 * 11010  # no model.onnx: fp32 parameters
    for r in rows.values():
        assert r["count"] == 8 and r["time_looks"] == 2 and r["time_per_look_ms"] > 0
        assert r["time_per_look_cpu_ms"] > 0
        assert 0 <= r["error_deg_mean"] <= 180
        assert (out / r["method"] / "stream_plot.png").exists()  # the locations are a grid
    # the stub CNN's errors are those of homing-eval --on-flight on the same views
    assert eval_main([str(flights["run"]), "--on-flight", str(flights["grid"]), "--out",
                      str(tmp_path / "e"), "--quiet"]) == 0
    e = json.loads((tmp_path / "e" / "summary.json").read_text())
    assert rows["cnn"]["error_deg_mean"] == pytest.approx(e["eval_error_deg_mean"], abs=1e-9)
    table = (out / "table.md").read_text()
    assert "| perfect_memory |" in table and "| ridf_descent |" in table


def test_baselines_on_scattered_locations(flights: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "s"
    assert eval_main(["baselines", str(flights["grid"]), "--on-flight", str(flights["scatter"]),
                      "--out", str(out), "--timing-looks", "1", "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    rows = {r["method"]: r for r in s["baselines"]}
    assert list(rows) == ["perfect_memory", "ridf_descent"] and s["locations"] == 4
    assert rows["ridf_descent"]["convergence_offset_m"] is None
    assert (out / "perfect_memory" / "error_map.png").exists()


@pytest.mark.parametrize(("extra", "message"), [
    (["--batch", "0"], "--batch must be >= 1"),
    (["--timing-looks", "0"], "--timing-looks must be >= 1"),
    (["--exclude-radius", "-1"], "--exclude-radius must be >= 0"),
    (["--eval-grid", "0"], "--eval-grid must be > 0"),
    (["--on-flight", "X", "--view-cache", "c"], "--on-flight scores the flight's own frames"),
    (["--gazes", "4"], "--gazes: gaze count k=4 is not allowed"),
    (["--gazes", "3"], "give the CNN with --run"),
])
def test_baselines_argument_errors(flights: dict[str, Path], tmp_path: Path, capsys,
                                   extra: list[str], message: str) -> None:
    assert eval_main(["baselines", str(flights["grid"]), "--out", str(tmp_path / "b"),
                      *extra]) == 2
    assert message in capsys.readouterr().err


def test_baselines_refuse_bad_inputs_with_one_line(flights: dict[str, Path], tmp_path: Path,
                                                   capsys) -> None:
    with pytest.raises(SystemExit) as exc:  # argparse: one place to score, not two
        eval_main(["baselines", str(flights["grid"]), "--out", str(tmp_path / "b"),
                   "--on-flight", str(flights["scatter"]), "--eval-grid", "0.5"])
    assert exc.value.code == 2
    assert "not allowed with argument" in capsys.readouterr().err
    assert eval_main(["baselines", str(tmp_path / "nowhere"), "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nowhere" in err[0]
    # a flight without a simulated world has no grid to render
    assert eval_main(["baselines", str(flights["grid"]), "--out", str(tmp_path / "b"),
                      "--eval-grid", "0.5", "--quiet"]) == 2
    assert "--world-file" in capsys.readouterr().err
