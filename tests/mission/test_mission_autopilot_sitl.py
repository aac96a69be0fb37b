"""SITL: `homing-sitl mission --autopilot URL` against an autopilot it did not start.

The stand-in autopilot is a `homing-sitl run` started here (landmarks world, no drift, no
camera of its own), sending its MAVLink to a UDP port as MAVProxy's --out would; the mission
gets that port as `--autopilot udpin:...`. A short mission: the spiral's first 24 points,
240 px follow camera, `--preset fast`, 2 m out and back to 1 m, 3 homing steps. Checked: every
stage ran, against that process (its own truth file shows the flight), with no simulator of
the mission's own; the truth source is reported; the mission's truth from the link agrees
with the stand-in's own truth where the vehicle rests; the flown learning flight has its view
at the nest (at flight altitude) and the mission homes by view (its default) with the memory
it built from that flight.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from homing.deploy.formats.learning_flight import read_flight
from homing.deploy.formats.truth import read_truth
from homing.deploy.formats.view_memory import load_view_memory
from homing.sitl.mission import ALTITUDE_M, STAGES
from homing.sitl.pose_follow import ESTIMATE
from homing.sitl.process import SitlProcess
from homing.sitl.world import build_world

pytestmark = pytest.mark.slow


def stub_position_at(records: list, t_s: float) -> tuple[float, float]:
    times = np.array([r.t_s for r in records])
    i = int(np.clip(np.searchsorted(times, t_s), 0, len(records) - 1))
    return records[i].east_m, records[i].north_m


@pytest.mark.timeout(240)
def test_mission_against_an_external_autopilot(tmp_path: Path) -> None:
    nest = build_world("landmarks", seed=1).nest_enu_m
    out = tmp_path / "m"
    with SitlProcess("--drift", "none", world="landmarks", peers=1, camera=False) as stub:
        url = "udpin:" + stub.mavlink_urls[0].split(":", 1)[1]
        r = subprocess.run(
            [sys.executable, "-m", "homing.sitl.cli", "mission", "--autopilot", url,
             "--world", "landmarks", "--pattern", "spiral", "--pattern-points", "24",
             "--camera-size", "240", "--preset", "fast", "--outbound-m", "2",
             "--direction-deg", "90", "--edge-m", "1", "--max-steps", "3", "--out", str(out)],
            capture_output=True, text=True, timeout=220)
        assert stub.truth_path is not None
        stub_truth = read_truth(stub.truth_path)
    print(r.stderr[-3000:])
    assert r.returncode in (0, 1), r.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "done"
    assert list(summary["stage_times_s"]) == list(STAGES)
    assert summary["autopilot"] == url and summary["config"]["autopilot"] == url
    # the truth source is said, in the summary and on stdout
    for stage in ("learning", "homing"):
        assert summary["truth"][stage]["source"] == ESTIMATE
        assert summary["truth"][stage]["autopilot"] == url
    assert f"truth: {ESTIMATE}" in r.stdout
    # no simulator of the mission's own: a follow camera per stage instead
    for stage in ("learning", "homing"):
        assert not (out / stage / "sitl.log").exists()
        assert (out / stage / "camera.log").exists() and (out / stage / "calib.yaml").exists()
    assert summary["learning"]["views"] >= 20 and summary["learning"]["points"] == 24
    # the view at the nest, recorded hovering over it at flight altitude, within a few cm
    flight = read_flight(out / "learning" / "flight")
    nest_m = min(math.dist((p.north_m, p.east_m, p.down_m), (0.0, 0.0, -ALTITUDE_M))
                 for p in flight.poses)
    assert nest_m <= 0.05 and summary["learning"]["nest_view_m"] == pytest.approx(nest_m,
                                                                                   abs=1e-4)
    # homing by view, the default, with the memory made from that flight
    assert summary["config"]["method"] == "view"
    memory = load_view_memory(out / "train" / "memory.npz")
    assert len(memory.distances_m) == len(flight) and memory.distances_m.min() <= 0.05
    # ... and never a training location (homing-train excludes the nest's 0.05 m)
    trained = json.loads((out / "train" / "run" / "summary.json").read_text())
    assert memory.nest_index() in trained["excluded_locations"]
    # the stand-in flew it: armed in GUIDED, out 2 m east of the nest and back
    flown = [r for r in stub_truth if r.armed]
    assert flown and {r.mode for r in flown} >= {"GUIDED"}
    east = max(r.east_m - nest[0] for r in stub_truth)
    assert 1.9 < east < 2.2
    steps = [x for x in map(json.loads, (out / "homing" / "homing.jsonl").read_text()
                            .splitlines()) if x.get("event") == "step" and x.get("command")]
    assert summary["outcome"]["steps_total"] == len(steps) and 1 <= len(steps) <= 3
    assert all("nest_ratio" in x["view"] for x in steps)
    # the mission's truth (from the link) is where the stand-in says it was, at rest
    link = read_truth(out / "homing" / "truth.jsonl")
    last = link[-1]
    e, n = stub_position_at(stub_truth, last.t_s)
    assert math.hypot(last.east_m - e, last.north_m - n) < 0.05
    o = summary["outcome"]
    assert o["final_distance_m"] == pytest.approx(math.hypot(e - nest[0], n - nest[1]),
                                                  abs=0.05)


@pytest.mark.timeout(240)
def test_campaign_runs_in_turn_on_an_external_autopilot(tmp_path: Path) -> None:
    """Two runs (3 m north, then 3 m south) on one external vehicle: the second run takes
    the vehicle back from the first run's arrival (LOITER) and flies it to its start."""
    nest = build_world("landmarks", seed=1).nest_enu_m
    out = tmp_path / "c"
    model = Path(__file__).resolve().parent / "data" / "campaign_model.onnx"
    with SitlProcess("--drift", "none", world="landmarks", peers=1, camera=False) as stub:
        url = "udpin:" + stub.mavlink_urls[0].split(":", 1)[1]
        r = subprocess.run(
            [sys.executable, "-m", "homing.sitl.cli", "campaign", "--autopilot", url,
             "--world", "landmarks", "--pattern", "spiral", "--model", str(model),
             "--camera-size", "240", "--start-radius", "3", "--runs", "2", "--starts", "2",
             "--max-steps", "40", "--quiet", "--out", str(out)],
            capture_output=True, text=True, timeout=220)
        assert stub.truth_path is not None
        stub_truth = read_truth(stub.truth_path)
    summary = json.loads((out / "summary.json").read_text())
    failures = [(x["index"], x.get("reason")) for x in summary["results"]
                if x["status"] != "done"]
    assert r.returncode == 0 and not failures, (failures, r.stderr[-3000:])
    assert summary["config"]["autopilot"] == url and summary["config"]["jobs"] == 1
    for x in summary["results"]:
        assert x["truth"]["source"] == ESTIMATE and x["truth"]["autopilot"] == url
        assert 2.9 < x["outcome"]["start_distance_m"] < 3.1
    # the stand-in itself was flown to both starting points
    north = [r.north_m - nest[1] for r in stub_truth]
    assert max(north) > 2.9 and min(north) < -2.9
    print([x["onboard"] for x in summary["results"]])
    if summary["results"][0]["onboard"]["onboard_outcome"] == "arrived":
        # homing-onboard's LOITER after the first arrival, then GUIDED again for the second
        modes = [r.mode for r in stub_truth]
        first_loiter = modes.index("LOITER")
        assert "GUIDED" in modes[first_loiter:]
