"""SITL regression: a reduced homing campaign must bring at least 3 of 4 runs home.

`homing-sitl campaign` as a user runs it, in a subprocess: 4 runs from 4 starting points 3 m
from the nest in the landmarks world (seed 1: three trees, the reduced world), two at a time,
each a `homing-sitl run` vehicle flown to its start by the campaign's ground-station script and
homed by `homing-onboard` against the 240 px camera stream, with one shared small network
(data/campaign_model.onnx: the spiral, homing-train --preset paper, fp32). Home = the SITL
truth within 0.25 m of the nest, as in the full campaigns. The campaign homes by view (its
default `--method view`: the rendered learning flight kept as a view memory), so the vehicle
must also declare its own arrival there, and never farther out.

The network is trained once and kept (training it here would take most of the suite's time
budget). If the world or the renderer changes under it, the first test says so; then run
`.venv/bin/python tests/mission/regenerate.py campaign` (and review the campaign figures).

The Ray executor runs a 1-run campaign on a local Ray instance where Ray is installed (the
`homing[cluster]` extra).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

DATA = Path(__file__).resolve().parent / "data"
COMMON = ["--world", "landmarks", "--seed", "1", "--pattern", "spiral", "--model",
          str(DATA / "campaign_model.onnx"), "--camera-size", "240", "--start-radius", "3",
          "--max-steps", "40", "--quiet"]


def campaign(out: Path, *args: str, timeout_s: float) -> subprocess.CompletedProcess:
    """The campaign in its own process group, so that a timeout takes its vehicles too."""
    argv = [sys.executable, "-m", "homing.sitl.cli", "campaign", "--out", str(out), *COMMON,
            *args]
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        out_text, err_text = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
        out_text, err_text = p.communicate()
        pytest.fail(f"campaign did not finish in {timeout_s} s: {err_text[-2000:]}")
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    return subprocess.CompletedProcess(argv, p.returncode, out_text, err_text)


def test_the_network_still_fits_the_world() -> None:
    """The world document and the raw view at the nest are what the network was trained on."""
    import cv2
    import numpy as np

    from homing.sitl.render import CameraPose, Renderer, default_lens
    from homing.sitl.world import build_world

    meta = json.loads((DATA / "campaign_model.json").read_text())
    world = build_world(meta["world"], meta["seed"])
    doc = json.dumps(world.to_dict(), sort_keys=True, separators=(",", ":"))
    regenerate = "run: .venv/bin/python tests/mission/regenerate.py campaign"
    assert hashlib.sha256(doc.encode()).hexdigest() == meta["world_sha256"], \
        f"the {meta['world']} world changed since data/campaign_model.onnx was trained; " \
        + regenerate
    view = Renderer(world, default_lens(meta["camera_size"])).raw(
        CameraPose(*world.nest_enu_m, 0.0)).astype(np.int16)
    trained = cv2.imread(str(DATA / "campaign_nest.png")).astype(np.int16)
    change = float(np.abs(view - trained).mean())
    assert change < 2.0, f"the renderer's view at the nest changed by {change:.1f} grey " \
                         "levels since the network was trained; " + regenerate


@pytest.mark.timeout(400)
def test_reduced_campaign_brings_three_of_four_home(tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    r = campaign(out, "--runs", "4", "--starts", "4", "--jobs", "2", timeout_s=380)
    summary = json.loads((out / "summary.json").read_text())
    failures = [(x["index"], x.get("reason")) for x in summary["results"]
                if x["status"] != "done"]
    assert r.returncode == 0 and not failures, (failures, r.stderr[-3000:])
    assert summary["runs"] == 4 and len(summary["final_error_m"]) == 4
    assert summary["successes"] >= 3, summary["final_error_m"]
    # each run really started on the edge and was judged on the truth
    for x in summary["results"]:
        o = x["outcome"]
        assert 2.7 < o["start_distance_m"] < 3.3
        assert o["success"] == (o["min_distance_m"] <= 0.25)
        assert o["steps_total"] <= 40 and o["path_length_m"] >= 2.5
    home = [x["outcome"]["steps"] for x in summary["results"] if x["outcome"]["success"]]
    assert summary["mean_steps"] == pytest.approx(sum(home) / len(home), abs=0.01)
    # homing by view (the default): steps of up to 0.9 m far out, then straight to the nest
    # from where the look localises; 3 m take at least 3 steps, the paper's 0.25 m ones 12
    assert 3 <= summary["mean_steps"] <= 15
    assert summary["arrived_home"] >= 3 and summary["false_arrivals"] == 0
    assert f"{summary['successes']} of 4 home" in r.stdout
    report = (out / "report.md").read_text()
    assert "| paper | 12 | 10 | 33.5 |" in report and (out / "campaign.png").stat().st_size > 0


@pytest.mark.timeout(200)
def test_ray_executor_runs_a_tiny_campaign(tmp_path: Path) -> None:
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'homing[cluster]')")
    out = tmp_path / "ray"
    r = campaign(out, "--runs", "1", "--starts", "4", "--jobs", "1", "--executor", "ray",
                 timeout_s=180)
    summary = json.loads((out / "summary.json").read_text())
    assert r.returncode == 0, r.stderr[-3000:]
    assert summary["runs"] == 1 and summary["results"][0]["status"] == "done"
    assert summary["config"]["executor"] == "ray"
