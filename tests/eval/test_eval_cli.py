"""`homing-eval` end to end on a tiny run: a 9-frame landmarks flight, an untrained BearingNet,
a 5 x 5 evaluation grid (and the rotated-array comparison)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from homing.deploy.conventions import ned_from_enu
from homing.deploy.formats.learning_flight import FlightMeta, FlightPose, FlightWriter
from homing.deploy.lens import LensModel
from homing.sitl.patterns import grid_offsets
from homing.sitl.render import CameraPose, Renderer
from homing.sitl.world import build_world
from homing.train.cli import eval_main
from homing.train.model import BearingNet

pytestmark = pytest.mark.slow

LENS = LensModel(image_width_px=240, image_height_px=240, center_x_px=119.5, center_y_px=119.5,
                 radius_inner_px=56.0, radius_outer_px=118.0, yaw_offset_deg=10.0)
ORIGIN_ENU = (535.0, 571.0)  # EKF origin: the nest is 3 m east, 2 m north of it


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("eval")
    world = build_world("landmarks", seed=1)
    nest_ned = tuple(ned_from_enu(np.subtract(world.nest_enu_m, ORIGIN_ENU)))
    renderer = Renderer(world, LENS)
    meta = FlightMeta(lens=LENS, nest_ned_m=nest_ned, origin_enu_m=ORIGIN_ENU,
                      world={"kind": "landmarks", "seed": 1})
    with FlightWriter(root / "flight", meta) as writer:
        for i, (dn, de) in enumerate(grid_offsets(6.0, 2.0)):
            yaw = math.radians(37.0 * i)
            east, north = ORIGIN_ENU[0] + nest_ned[1] + de, ORIGIN_ENU[1] + nest_ned[0] + dn
            frame = renderer.raw(CameraPose(east_m=east, north_m=north, yaw_rad=yaw))
            writer.append(frame, FlightPose(float(i), nest_ned[0] + dn, nest_ned[1] + de, -1.89,
                                            yaw, "sitl-truth"))
    run = root / "run"
    run.mkdir()
    torch.manual_seed(3)
    torch.save(BearingNet().state_dict(), run / "model.pt")
    (run / "summary.json").write_text(json.dumps({"flight": str(root / "flight"),
                                                  "pattern": "grid", "seed": 3}))
    return run


def test_eval_writes_summary_report_and_figures(tiny_run: Path, capsys) -> None:
    out, cache = tiny_run.parent / "eval", tiny_run.parent / "views"
    assert eval_main([str(tiny_run), "--out", str(out), "--eval-grid", "2.5", "--quiet",
                      "--view-cache", str(cache)]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    s = json.loads((out / "summary.json").read_text())
    assert last["eval_error_deg_mean"] == s["eval_error_deg_mean"]
    assert s["train_count"] == 8  # 9 grid points, the nest excluded
    assert s["eval_count"] == 24  # 5 x 5, the nest excluded
    for key in ("train_error_deg_mean", "train_error_deg_std", "eval_error_deg_mean",
                "eval_error_deg_std", "confidence_mean", "catchment_fraction"):
        assert math.isfinite(s[key]), key
    assert 0 <= s["eval_error_deg_mean"] <= 180 and 0 < s["confidence_mean"] <= math.sqrt(2)
    # one gaze by default: the K-gaze error is the single gaze's
    assert s["gazes_k"] == 1 and s["eval_error_deg_mean_k1"] == s["eval_error_deg_mean"]
    if s["attractors"]:
        assert math.isfinite(s["convergence_offset_m"])
    else:
        assert s["convergence_offset_m"] is None
    assert s["flight_render_mismatch"] < 0.5  # the flight was rendered by this very code
    assert s["world"] == "landmarks" and s["compare"]["world"] == "landmarks_rotated"
    assert math.isfinite(s["compare"]["follows_array_deg"])
    for name in ("bearing_map.png", "error_map.png", "confidence_map.png", "stream_plot.png",
                 "gradcam.png", "landmarks.png"):
        assert name in s["figures"]
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    report = (out / "report.md").read_text()
    assert "17.66 +- 18.43" in report and f"{s['eval_error_deg_mean']:.2f}" in report
    with np.load(out / "predictions.npz") as p:
        assert p["grid_output_xy"].shape == (24, 2) and p["train_output_xy"].shape == (8, 2)


def test_eval_refuses_bad_input_with_one_line(tmp_path: Path, tiny_run: Path, capsys) -> None:
    assert eval_main([str(tmp_path / "nowhere"), "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such run folder" in err[0]
    assert eval_main([str(tiny_run), "--out", str(tmp_path / "e"), "--eval-grid", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "whole number" in err[0]
    bad = tmp_path / "bad_run"
    bad.mkdir()
    (bad / "model.pt").write_bytes(b"not a checkpoint")
    assert eval_main([str(bad), "--out", str(tmp_path / "e")]) == 2
    assert "model.pt" in capsys.readouterr().err
    assert eval_main([str(tiny_run), "--out", str(tmp_path / "e"), "--gazes", "4"]) == 2
    assert "--gazes: gaze count k=4 is not allowed" in capsys.readouterr().err


def test_eval_scores_k_gaze_looks_beside_the_single_gaze(tiny_run: Path, tmp_path: Path
                                                        ) -> None:
    one, nine = tmp_path / "k1", tmp_path / "k9"
    for out, k in ((one, "1"), (nine, "9")):
        assert eval_main([str(tiny_run), "--out", str(out), "--eval-grid", "2.5", "--quiet",
                          "--no-gradcam", "--compare-world", "none", "--gazes", k]) == 0
    s1, s9 = (json.loads((d / "summary.json").read_text()) for d in (one, nine))
    assert s9["gazes_k"] == 9 and s9["eval_error_deg_mean_k1"] == s1["eval_error_deg_mean"]
    assert s9["eval_error_deg_mean"] != s9["eval_error_deg_mean_k1"]



def test_view_cache_is_read_back_not_rendered_again(tiny_run: Path, tmp_path: Path) -> None:
    """Runs after the test above: its cache holds the grid and the rotated world's views."""
    cache = tiny_run.parent / "views"
    files = sorted(cache.glob("views-*.npy"))
    assert len(files) == 2 and np.load(files[0], mmap_mode="r").shape == (24, 201, 1800)
    stamps = [f.stat().st_mtime_ns for f in files]
    assert eval_main([str(tiny_run), "--out", str(tmp_path / "b"), "--eval-grid", "2.5",
                      "--quiet", "--no-gradcam", "--view-cache", str(cache)]) == 0
    assert [f.stat().st_mtime_ns for f in files] == stamps and len(list(cache.iterdir())) == 2
    with np.load(tiny_run.parent / "eval" / "predictions.npz") as a, \
            np.load(tmp_path / "b" / "predictions.npz") as b:
        np.testing.assert_array_equal(a["grid_output_xy"], b["grid_output_xy"])


def test_raw_views_go_through_the_flights_unwarp(tiny_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "raw"
    assert eval_main([str(tiny_run), "--out", str(out), "--eval-grid", "5", "--views", "raw",
                      "--quiet", "--no-gradcam", "--compare-world", "none"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["views"] == "raw" and s["eval_count"] == 8 and math.isfinite(s["eval_error_deg_mean"])


def test_the_unseen_grid_renders_under_the_homing_conditions(tiny_run: Path,
                                                             tmp_path: Path) -> None:
    outputs = {}
    for name in ("clear", "overcast"):
        out = tmp_path / name
        assert eval_main([str(tiny_run), "--out", str(out), "--eval-grid", "5", "--quiet",
                          "--no-gradcam", "--compare-world", "none", "--conditions",
                          name]) == 0
        assert json.loads((out / "summary.json").read_text())["conditions"] == name
        with np.load(out / "predictions.npz") as p:
            outputs[name] = p["grid_output_xy"]
    assert not np.allclose(outputs["clear"], outputs["overcast"])  # other views, other outputs
