"""`homing-eval RUN --on-flight OTHER`: errors against hand-computed ones for a network whose
output is known (a BearingNet with zero weights and a fixed output bias), on small flights of
noise frames: a 3 x 3 grid (maps and stream plot) and scattered locations (point maps)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from eval_flight_support import (
    GRID,
    LENS,
    NEST,
    OUTPUT_XY,
    SCATTER,
    YAWS_DEG,
    stub_run,
    write_flight,
)

from homing.deploy.formats.calib import calibration_hash
from homing.deploy.lens import LensModel
from homing.train.cli import eval_main


def hand_errors(positions: list[tuple[float, float]], radius: float = 0.05
                ) -> tuple[list[float], list[float]]:
    """(northward-gaze errors, all-roll errors) of the stub, computed here from scratch."""
    predicted = math.degrees(math.atan2(OUTPUT_XY[1], OUTPUT_XY[0]))
    north, every = [], []

    def err(home_deg: float, gaze_deg: float) -> float:
        return abs((predicted - (home_deg - gaze_deg) + 180.0) % 360.0 - 180.0)

    for i, (n, e) in enumerate(positions):
        if math.hypot(n - NEST[0], e - NEST[1]) <= radius:
            continue
        home = math.degrees(math.atan2(NEST[1] - e, NEST[0] - n))
        gaze0 = YAWS_DEG[i % len(YAWS_DEG)] + LENS.yaw_offset_deg
        wrapped = (gaze0 + 180.0) % 360.0 - 180.0
        north.append(err(home, gaze0 + round(-wrapped)))  # the roll to the nearest degree
        every += [err(home, gaze0 + k) for k in range(360)]
    return north, every


@pytest.fixture(scope="module")
def flights(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("onflight")
    return {"grid": write_flight(root / "grid", GRID),
            "scatter": write_flight(root / "scatter", SCATTER),
            "run": stub_run(root / "run")}


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["grid", "scatter"])
def test_on_flight_errors_are_the_hand_computed_ones(flights: dict[str, Path], kind: str,
                                                     tmp_path: Path, capsys) -> None:
    out = tmp_path / "eval"
    assert eval_main([str(flights["run"]), "--on-flight", str(flights[kind]), "--out", str(out),
                      "--quiet"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    s = json.loads((out / "summary.json").read_text())
    positions = GRID if kind == "grid" else SCATTER
    north, every = hand_errors(positions)
    assert s["source"] == "flight" and s["locations"] == len(north) == len(positions) - 1
    assert s["excluded_locations"] == [4 if kind == "grid" else 3]  # the view at the nest
    assert s["eval_error_deg_mean"] == pytest.approx(np.mean(north), abs=1e-4)
    assert s["eval_error_deg_std"] == pytest.approx(np.std(north), abs=1e-4)
    assert s["eval_error_deg_mean_all_gazes"] == pytest.approx(np.mean(every), abs=1e-4)
    assert s["eval_count_all_gazes"] == 360 * len(north)
    assert s["gazes_k"] == 1 and s["eval_error_deg_mean_k1"] == s["eval_error_deg_mean"]
    assert last["eval_error_deg_mean"] == s["eval_error_deg_mean"]
    assert last["locations"] == s["locations"]
    assert s["confidence_mean"] == pytest.approx(1.0, abs=1e-6)
    figures = {"bearing_map.png", "error_map.png", "confidence_map.png"}
    if kind == "grid":
        assert s["locations_form_grid"] and "stream_plot.png" in s["figures"]
        assert s["converged_fraction"] is not None
    else:
        assert not s["locations_form_grid"] and s["convergence_offset_m"] is None
    assert figures <= set(s["figures"])
    for name in s["figures"]:
        assert (out / name).read_bytes()[:4] == b"\x89PNG", name
    with np.load(out / "predictions.npz") as p:
        np.testing.assert_allclose(p["output_xy"], np.tile(OUTPUT_XY, (len(north), 1)),
                                   atol=1e-6)


@pytest.mark.slow
def test_on_flight_k_gazes_keep_the_single_gaze(flights: dict[str, Path], tmp_path: Path
                                                ) -> None:
    out = tmp_path / "k3"
    assert eval_main([str(flights["run"]), "--on-flight", str(flights["grid"]), "--out",
                      str(out), "--quiet", "--gazes", "3"]) == 0
    s = json.loads((out / "summary.json").read_text())
    north, _ = hand_errors(GRID)
    assert s["gazes_k"] == 3
    assert s["eval_error_deg_mean_k1"] == pytest.approx(np.mean(north), abs=1e-4)
    # a constant output turned back by each gaze's offset and averaged: still a unit vector
    # at the mean of the three offsets' directions, so a different error
    assert s["eval_error_deg_mean"] != pytest.approx(s["eval_error_deg_mean_k1"], abs=1e-3)


def test_on_flight_refuses_another_calibration_naming_both(flights: dict[str, Path],
                                                           tmp_path: Path, capsys) -> None:
    other_lens = LensModel(image_width_px=240, image_height_px=240, center_x_px=119.5,
                           center_y_px=119.5, radius_inner_px=60.0, radius_outer_px=118.0)
    other = write_flight(tmp_path / "other", GRID, other_lens)
    assert eval_main([str(flights["run"]), "--on-flight", str(other), "--out",
                      str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert calibration_hash(other_lens)[:16] in err[0] and calibration_hash(LENS)[:16] in err[0]
    assert "meta.json" in err[0] and "summary.json" in err[0]


def test_on_flight_option_errors(flights: dict[str, Path], tmp_path: Path, capsys) -> None:
    assert eval_main([str(flights["run"]), "--on-flight", str(flights["grid"]), "--out",
                      str(tmp_path / "e"), "--world", "forest"]) == 2
    assert "--on-flight scores the flight's own frames" in capsys.readouterr().err
    assert eval_main([str(flights["run"]), "--on-flight", str(tmp_path / "nowhere"), "--out",
                      str(tmp_path / "e")]) == 2
    assert "nowhere" in capsys.readouterr().err
