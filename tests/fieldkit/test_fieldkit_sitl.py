"""The field kit against the SITL vehicle on loopback: `--check` (all OK, and each part
missing with the right reason), one real homing flight with the live status (HTTP page,
NAMED_VALUE_FLOAT and STATUSTEXT seen by a raw pymavlink tap on the link), the flight report
from its log and truth, and replay (the same model reproduces every decision exactly; another
model differs). Models are seeded untrained BearingNets (conftest.export_model): the tests
need a deterministic model with the SITL calibration's hash, not a good one.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from homing.deploy.formats.calib import load_calibration
from homing.deploy.formats.homing_log import read_log
from homing.deploy.home import build_parser
from homing.deploy.onboard import main
from homing.deploy.preflight import checks
from homing.deploy.replay import replay_log
from homing.firmware_bridge import LinkConfig, MavlinkLink, SafetyRefusal
from homing.sitl.process import SitlProcess, free_port
from homing.sitl.world import build_world

pytestmark = pytest.mark.slow

WORLD, SEED, SIZE, ALT_M = "landmarks", 1, 240, 1.89
NEST_ENU = tuple(build_world(WORLD, seed=SEED).nest_enu_m)


@pytest.fixture(scope="module")
def sitl() -> Iterator[SitlProcess]:
    start = (NEST_ENU[0] - 2.0, NEST_ENU[1] - 1.5)
    with SitlProcess(world=WORLD, seed=SEED, start=start, camera_size=SIZE, peers=2) as s:
        yield s


@pytest.fixture(scope="module")
def kit(sitl: SitlProcess, model_factory, tmp_path_factory) -> dict[str, Path]:
    """The SITL calibration (copied: the SITL removes its own at exit) and two models."""
    tmp = tmp_path_factory.mktemp("kit")
    calib = tmp / "calib.yaml"
    shutil.copy(sitl.calib_path, calib)
    lens = load_calibration(calib)
    other_lens = lens.with_changes(radius_inner_px=lens.radius_inner_px + 4.0)
    return {"calib": calib, "model": model_factory(lens, 0, "sitl-0.onnx"),
            "other": model_factory(lens, 1, "sitl-1.onnx"),
            "mismatch": model_factory(other_lens, 0, "other-calib.onnx")}


def _base(url: str, camera: str, kit: dict[str, Path], model: str = "model") -> list[str]:
    return ["--mavlink", url, "--camera", camera, "--model", str(kit[model]),
            "--calib", str(kit["calib"])]


def test_check_all_ok_against_the_sitl(sitl, kit, tmp_path: Path, capsys) -> None:
    code = main([*_base(sitl.peer_urls[0], sitl.camera_url, kit), "--check",
                 "--log", str(tmp_path / "logs" / "homing.jsonl"),
                 "--save-frames", str(tmp_path / "frames")])
    out = capsys.readouterr().out.splitlines()
    assert code == 0, out
    names = [line.split()[0] for line in out[:-1]]
    assert names == ["calibration", "model", "parity", "method", "camera", "autopilot", "disk"]
    assert all(line.split()[1] == "OK" for line in out[:-1]) and out[-1] == "pre-flight: all OK"
    assert "parity here <=" in out[2] and "network: the network's bearing" in out[3]
    assert f"{SIZE} x {SIZE} px frame" in out[4] and "inference confidence" in out[4]
    assert "ardupilot system 1" in out[5]
    assert not (tmp_path / "logs").exists()        # a check writes nothing


def _args(argv: list[str]) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def test_check_names_each_missing_part(sitl, kit, tmp_path: Path) -> None:
    base = _base(sitl.peer_urls[0], sitl.camera_url, kit)
    quick = ["--check", "--check-timeout", "1", "--log", str(tmp_path / "homing.jsonl")]

    def failing(*override: str) -> dict[str, str]:
        return {c.name: c.detail for c in checks(_args([*base, *quick, *override])) if not c.ok}

    dead_camera = f"http://127.0.0.1:{free_port()}/stream.mjpg"
    dead_link = f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"
    cases = {
        "calibration": (["--calib", str(tmp_path / "gone.yaml")], "gone.yaml"),
        "model": (["--model", str(kit["mismatch"])], "calibration"),
        "camera": (["--camera", dead_camera], "no frame in"),
        "autopilot": (["--mavlink", dead_link], "heartbeat"),
        "disk": (["--min-free-mb", "1e12"], "need 1e+12 MB"),
        "method": (["--memory", str(tmp_path / "none.npz")], "no such view memory"),
    }
    for part, (override, reason) in cases.items():
        failed = failing(*override)
        # a model that could not be checked leaves its parity unchecked too
        expected = ({part, "model", "parity"} if part == "calibration" else
                    {part, "parity"} if part == "model" else {part})
        assert set(failed) == expected, (part, failed)
        assert reason in failed[part], (part, failed[part])
    missing_model = failing("--model", str(tmp_path / "none.onnx"))
    assert set(missing_model) == {"model", "parity"} and "none.onnx" in missing_model["model"]


class Pilot:
    def __init__(self, url: str) -> None:
        self.v = MavlinkLink.connect(LinkConfig(url=url))

    def airborne(self) -> None:
        deadline = time.monotonic() + 20
        while self.v.telemetry().north_m is None:
            assert time.monotonic() < deadline, "no position from the SITL"
            time.sleep(0.1)
        assert self.v.set_mode("GUIDED").accepted
        if -(self.v.telemetry().down_m or 0.0) >= ALT_M - 0.3:
            return   # still in the air from an earlier flight of this module's vehicle
        assert self.v.arm().accepted
        assert self.v.takeoff(ALT_M).accepted
        while -(self.v.telemetry().down_m or 0.0) < ALT_M - 0.1:
            assert time.monotonic() < deadline, "takeoff did not complete"
            time.sleep(0.05)

    def hold(self) -> None:
        """LOITER after a flight. When homing-onboard arrived it has put the vehicle in LOITER
        itself, which this link sees as a mode change by someone else and will not undo."""
        try:
            self.v.set_mode("LOITER")
        except SafetyRefusal as e:
            assert e.code == "pilot_override", e
            deadline = time.monotonic() + 5
            while self.v.telemetry().mode != "LOITER":
                assert time.monotonic() < deadline, f"in {self.v.telemetry().mode}, not LOITER"
                time.sleep(0.05)


def _get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=5) as r:
        assert r.status == 200
        return r.read()


@pytest.fixture(scope="module")
def flight(sitl, kit, tmp_path_factory, mavlink_tap) -> dict:
    """One real homing flight (5 steps) through a MAVLink tap, with the status page polled
    while it flies."""
    tmp = tmp_path_factory.mktemp("flight")
    pilot = Pilot(sitl.peer_urls[1])
    pilot.airborne()
    onboard_port = free_port(socket.SOCK_DGRAM)
    sitl_port = int(sitl.peer_urls[0].rsplit(":", 1)[1])
    log, frames = tmp / "homing.jsonl", tmp / "frames"
    seen: dict = {"status": []}
    with mavlink_tap(sitl_port, onboard_port) as tap:   # the SITL's first endpoint
        argv = [sys.executable, "-m", "homing.deploy.onboard",
                *_base(f"udpin:127.0.0.1:{onboard_port}", sitl.camera_url, kit),
                "--log", str(log), "--save-frames", str(frames), "--max-steps", "5",
                "--status-http", "127.0.0.1:0", "--status-rate", "4", "--min-confidence", "0"]
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            line = proc.stderr.readline()
            assert "status page at http://127.0.0.1:" in line, line
            url = line.split("status page at ")[1].strip()
            deadline = time.monotonic() + 60
            while proc.poll() is None and time.monotonic() < deadline:
                try:
                    seen["status"].append(json.loads(_get(url + "status.json")))
                    if seen["status"][-1]["looks"] >= 2 and "png" not in seen:
                        seen["png"] = _get(url + "panorama.png")
                        seen["html"] = _get(url).decode()
                except OSError:
                    pass        # the server closes as the process ends
                time.sleep(0.2)
            _, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        seen.update(code=proc.returncode, err=err, nvf=tap.of_type("NAMED_VALUE_FLOAT"),
                    texts=[m.text for m in tap.of_type("STATUSTEXT")])
    pilot.hold()
    pilot.v.close()
    seen.update(log=log, frames=frames, records=read_log(log))
    return seen


def test_flight_status_page_and_named_values(flight) -> None:
    assert flight["code"] == 3, flight["err"][-2000:]        # 5 steps without arriving
    steps = [r for r in flight["records"] if r["event"] == "step"]
    looks = [s for s in steps if s.get("frame_file")]
    assert len([s for s in steps if s["decision"] == "step"]) == 5 and looks
    # /status.json followed the flight: phase, counters, last look
    status = flight["status"]
    assert {"waiting", "homing"} <= {s["phase"] for s in status}
    last = status[-1]
    assert last["looks"] >= 2 and last["confidence"] is not None
    assert last["frame_age_s"] is not None and 0 <= last["frame_age_s"] < 0.5
    logged = {s["frame_seq"]: s for s in steps}
    assert math.isclose(last["confidence"], logged[last["frame_seq"]]["confidence"])
    # the PNG is the panorama with the predicted direction in red
    png = cv2.imdecode(np.frombuffer(flight["png"], np.uint8), cv2.IMREAD_COLOR)
    assert png.shape == (201, 1800, 3)
    red = (png[:, :, 2] > 200) & (png[:, :, 1] < 50) & (png[:, :, 0] < 50)
    assert red.sum(axis=0).max() > 150          # a full-height red line: the home direction
    assert "status.json" in flight["html"] and "panorama.png" in flight["html"]
    # NAMED_VALUE_FLOAT on the wire, decoded by raw pymavlink
    names = {m.name for m in flight["nvf"]}
    assert {"hm_phase", "hm_steps", "hm_looks", "hm_bear", "hm_conf", "hm_age"} <= names
    phases = {m.value for m in flight["nvf"] if m.name == "hm_phase"}
    assert 3.0 in phases                         # homing
    top_steps = max(m.value for m in flight["nvf"] if m.name == "hm_steps")
    assert 4.0 <= top_steps <= 5.0
    texts = " ".join(flight["texts"])
    assert "homing: homing: step 0.25 m" in texts and "homing: stopped:" in texts


def test_flight_report_from_the_sitl_flight(flight, sitl, tmp_path: Path) -> None:
    from homing.train.cli import eval_main

    out = tmp_path / "report"
    assert eval_main(["flight", str(flight["log"]), "--truth", str(sitl.truth_path),
                      "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    steps = [r for r in flight["records"] if r["event"] == "step"]
    assert summary["looks"] == len(steps) and summary["steps"] == 5
    assert summary["frames_saved"] == summary["contact_sheet_tiles"] == len(
        [s for s in steps if s.get("frame_file")])
    assert summary["outcome"] == "max_steps"
    assert summary["truth_path_m"] > 0.5          # five 0.25 m steps were flown
    for name in ("trajectory.png", "timeline.png", "contact_sheet.png"):
        image = cv2.imread(str(out / name))
        assert image is not None and image.shape[0] > 200, name
    sheet = cv2.imread(str(out / "contact_sheet.png"))
    tiles = summary["contact_sheet_tiles"]
    rows = math.ceil(tiles / (2 if tiles > 6 else 1))
    assert sheet.shape[0] == rows * (100 + 22)    # half-size panoramas + caption bars
    assert "max_steps" in (out / "report.md").read_text()


def test_replay_with_the_same_model_reproduces_every_decision(flight, kit, capsys) -> None:
    report = replay_log(flight["log"])
    assert report.identical and report.summary["replayed"] >= 5
    for row in report.rows:
        if row.replayed is not None:
            assert row.replayed == row.original and row.angle_diff_deg == 0.0
    assert main(["replay", "--log", str(flight["log"]), "--frames", str(flight["frames"]),
                 "--model", str(kit["model"])]) == 0
    assert "identical decisions" in capsys.readouterr().out


def test_replay_with_another_model_shows_where_it_differs(flight, kit, tmp_path: Path,
                                                          capsys) -> None:
    out = tmp_path / "diff.json"
    assert main(["replay", "--log", str(flight["log"]), "--model", str(kit["other"]),
                 "--json", str(out)]) == 1
    text = capsys.readouterr().out
    doc = json.loads(out.read_text())
    s = doc["summary"]
    assert not s["identical"] and s["differing"] == s["replayed"] >= 5
    assert s["angle_diff_deg_max"] > 1.0 and "<- differs" in text
    # a stricter threshold turns exactly the less confident looks into holds
    confidences = sorted(r.original.confidence for r in replay_log(flight["log"]).rows
                         if r.original.confidence is not None)
    threshold = confidences[len(confidences) // 2]     # the median look's
    strict = replay_log(flight["log"], min_confidence=threshold)
    low = {r.look for r in strict.rows if r.original.confidence is not None
           and r.original.confidence < threshold}
    assert low and {r.look for r in strict.differences()} == low
    assert all(r.replayed.decision == "hold" and r.replayed.target is None
               and r.replayed.refusal.startswith("low confidence")
               for r in strict.differences())
    assert strict.summary["steps_to_holds"] == len(low)
    # a model for another calibration is refused, naming the field
    assert main(["replay", "--log", str(flight["log"]), "--model", str(kit["mismatch"])]) == 2
    assert "radius_inner is" in capsys.readouterr().err


@pytest.fixture(scope="module")
def view_flight(sitl, kit, tmp_path_factory) -> dict:
    """A short flight homed by view (--memory from the world's spiral views), frames saved."""
    from homing.deploy.memory_cli import run as memory_run
    from homing.sitl.learning_flight import fly
    from homing.sitl.patterns import spiral_offsets

    tmp = tmp_path_factory.mktemp("view")
    fly(build_world(WORLD, seed=SEED), tmp / "lf", spiral_offsets()[:40], size_px=SIZE)
    memory = tmp / "memory.npz"
    assert memory_run(argparse.Namespace(flight=tmp / "lf", out=memory, radius=None)) == 0
    pilot = Pilot(sitl.peer_urls[1])
    pilot.airborne()
    log, frames = tmp / "homing.jsonl", tmp / "frames"
    argv = [sys.executable, "-m", "homing.deploy.onboard",
            *_base(sitl.peer_urls[0], sitl.camera_url, kit), "--memory", str(memory),
            "--log", str(log), "--save-frames", str(frames), "--max-steps", "4",
            "--min-confidence", "0"]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    pilot.hold()
    pilot.v.close()
    return {"log": log, "code": proc.returncode, "err": proc.stderr, "records": read_log(log)}


def test_replay_of_a_flight_homed_by_view_reproduces_it(view_flight) -> None:
    start = view_flight["records"][0]
    assert start["method"] == "view" and start["adaptive_step"] is True, view_flight["err"]
    looks = [r for r in view_flight["records"] if r["event"] == "step" and "view" in r]
    assert looks and all(r["view"]["nest_ratio"] > 0 for r in looks)
    report = replay_log(view_flight["log"])
    assert report.identical and report.summary["replayed"] >= len(looks)
