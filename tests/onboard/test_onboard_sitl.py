"""Acceptance: `homing-onboard` and `homing-onboard record` against the SITL vehicle on loopback,
with a small model trained once per session (homing-sitl learning-flight -> homing-train
--preset fast -> homing-export).

One simulated vehicle serves the whole module (its renderer takes seconds to build): a test
"pilot" (the bridge, on the second MAVLink endpoint) takes off and puts the vehicle where each
test needs it, in file order. Truth comes from the SITL's side file (truth.jsonl).
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from onboard_sitl_support import console, finish, steps_sent, truth

from homing.deploy.formats.homing_log import read_log
from homing.deploy.formats.learning_flight import read_flight
from homing.firmware_bridge import LinkConfig, MavlinkLink, PositionTarget
from homing.sitl.process import SitlProcess
from homing.sitl.world import build_world

pytestmark = pytest.mark.slow

WORLD, SEED, SIZE, ALT_M = "landmarks", 1, 240, 1.89
NEST_ENU = tuple(build_world(WORLD, seed=SEED).nest_enu_m)
START_OFFSET_EN = (-2.0, -1.5)    # (east, north) metres from the nest: 2.5 m away
START_NE = (0.0, 0.0)             # the start is the EKF origin (local NED)


class Pilot:
    """The test's hand on the sticks: the bridge on the SITL's second endpoint."""

    def __init__(self, url: str) -> None:
        self.v = MavlinkLink.connect(LinkConfig(url=url))

    def tel(self):
        return self.v.telemetry()

    def guided_airborne(self) -> None:
        deadline = time.monotonic() + 20
        while self.tel().north_m is None:
            assert time.monotonic() < deadline, "no position from the SITL"
            time.sleep(0.1)
        if self.tel().mode != "GUIDED":
            assert self.v.set_mode("GUIDED").accepted
        if not self.tel().armed:
            assert self.v.arm().accepted
            assert self.v.takeoff(ALT_M).accepted
            while -self.tel().down_m < ALT_M - 0.1:
                assert time.monotonic() < deadline, "takeoff did not complete"
                time.sleep(0.05)
        self.v.end_homing()   # the onboard process's mode changes are not ours to judge

    def fly_to(self, north_m: float, east_m: float, yaw_rad: float = 0.0) -> None:
        """In legs the bridge accepts (<= 0.9 m), waiting to settle after the last."""
        self.guided_airborne()
        self.v.begin_homing()
        while True:
            t = self.tel()
            d = math.hypot(north_m - t.north_m, east_m - t.east_m)
            f = min(1.0, 0.9 / d) if d > 0 else 1.0
            target = PositionTarget(t.north_m + f * (north_m - t.north_m),
                                    t.east_m + f * (east_m - t.east_m), -ALT_M, yaw_rad)
            self.v.goto(target)
            if f == 1.0:
                assert self.v.wait_settled(target, 0.08, 15.0)
                break
            self.v.wait_settled(target, 0.3, 5.0)
        self.v.end_homing()   # the onboard process's mode changes are not ours to judge

    def set_mode(self, mode: str) -> None:
        assert self.v.set_mode(mode).accepted


@pytest.fixture(scope="module")
def sitl() -> Iterator[SitlProcess]:
    start = (NEST_ENU[0] + START_OFFSET_EN[0], NEST_ENU[1] + START_OFFSET_EN[1])
    with SitlProcess(world=WORLD, seed=SEED, start=start, camera_size=SIZE, peers=2) as s:
        yield s


@pytest.fixture(scope="module")
def pilot(sitl: SitlProcess) -> Iterator[Pilot]:
    p = Pilot(sitl.peer_urls[1])
    p.guided_airborne()
    yield p
    p.v.close()


def _distance_to_nest(rec: dict) -> float:
    return math.hypot(rec["east_m"] - NEST_ENU[0], rec["north_m"] - NEST_ENU[1])


def _onboard(sitl: SitlProcess, model: Path, log: Path, *extra: str,
             camera: str | None = None) -> subprocess.Popen:
    args = [sys.executable, "-m", "homing.deploy.onboard", "--mavlink", sitl.peer_urls[0],
            "--camera", camera or sitl.camera_url, "--model", str(model),
            "--calib", str(sitl.calib_path), "--log", str(log), *extra]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_dry_run_sends_nothing(sitl, pilot, small_model, tmp_path: Path) -> None:
    before = truth(sitl)[-1]
    log = tmp_path / "dry.jsonl"
    proc = _onboard(sitl, small_model, log, "--dry-run", "--max-steps", "3")
    code, err = finish(proc, 40)
    records = read_log(log)
    looks = [r for r in records if r["event"] == "step" and r["refusal"] is None]
    assert code == 3 and records[-1]["outcome"] == "max_steps", err
    assert len(looks) == 3 and all(r["command"] is None for r in looks)
    assert all(r["would_send"] is not None for r in looks)
    after = truth(sitl)[-1]
    moved = math.hypot(after["east_m"] - before["east_m"], after["north_m"] - before["north_m"])
    assert moved < 0.05 and after["mode"] == "GUIDED"


def test_brings_the_vehicle_home_within_the_step_budget(sitl, pilot, small_model,
                                                        tmp_path: Path) -> None:
    start = truth(sitl)[-1]
    assert 2.3 < _distance_to_nest(start) < 2.7
    log = tmp_path / "homing.jsonl"
    proc = _onboard(sitl, small_model, log, "--max-steps", "40")
    code, err = finish(proc, 100)
    records = read_log(log)
    summary = records[-1]
    assert code == 0 and summary["outcome"] == "arrived", err[-2000:]
    end = truth(sitl)[-1]
    assert _distance_to_nest(end) < 0.75, (summary, end)
    assert end["mode"] == "LOITER"
    steps = steps_sent(log)
    assert len(steps) == summary["steps"] <= 40
    assert all(r["frame_age_s"] < 0.5 and r["refusal"] is None for r in steps)


def test_pilot_override_stops_it_at_once(sitl, pilot, small_model, tmp_path: Path) -> None:
    pilot.fly_to(*START_NE)   # back out to the start
    log = tmp_path / "override.jsonl"
    proc = _onboard(sitl, small_model, log, "--max-steps", "40")
    try:
        _wait_for(lambda: len(steps_sent(log)) >= 2, 40, "two homing steps")
        pilot.set_mode("LOITER")
        t_override = time.monotonic()
        code, err = finish(proc, 10)
        exited_s = time.monotonic() - t_override
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    records = read_log(log)
    assert code == 0 and records[-1]["outcome"] == "pilot_override", err[-2000:]
    assert exited_s < 3.0
    sent_after = [r for r in steps_sent(log) if r["t_s"] > t_override]
    assert sent_after == []


def test_camera_loss_holds_the_vehicle(sitl, pilot, small_model, tmp_path: Path,
                                       tcp_relay) -> None:
    pilot.fly_to(*START_NE)
    port = int(sitl.camera_url.split(":")[2].split("/")[0])
    log = tmp_path / "camera.jsonl"
    with tcp_relay("127.0.0.1", port) as relay:
        url = f"http://127.0.0.1:{relay.port}/stream.mjpg"
        proc = _onboard(sitl, small_model, log, "--max-steps", "40", "--camera-lost", "3",
                        "--camera-stall", "1", camera=url)
        try:
            _wait_for(lambda: len(steps_sent(log)) >= 2, 40, "two homing steps")
            relay.cut.set()
            t_cut = time.monotonic()
            time.sleep(2.0)   # a step under way settles; then only holds may follow
            held_at = truth(sitl)[-1]
            code, err = finish(proc, 20)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    records = read_log(log)
    assert code == 3 and records[-1]["outcome"] == "camera_lost", err[-2000:]
    refusals = [r for r in records if r["event"] == "step" and r.get("refusal")]
    assert refusals and all("camera" in r["refusal"] for r in refusals)
    assert [r for r in steps_sent(log) if r["t_s"] > t_cut + 0.5] == []
    end = truth(sitl)[-1]
    assert math.hypot(end["east_m"] - held_at["east_m"], end["north_m"] - held_at["north_m"]) \
        < 0.1
    assert end["mode"] == "GUIDED"   # holding in GUIDED, not flown off


def test_recorded_flight_cut_by_sigkill_trains(sitl, pilot, tmp_path: Path) -> None:
    pilot.fly_to(*START_NE)
    out = tmp_path / "flight"
    rec = subprocess.Popen([sys.executable, "-m", "homing.deploy.onboard", "record",
                            "--mavlink", sitl.peer_urls[0], "--camera", sitl.camera_url,
                            "--calib", str(sitl.calib_path), "--out", str(out),
                            "--min-spacing-m", "0.3"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        poses = out / "poses.csv"
        _wait_for(poses.exists, 20, "the recorder to start")
        for north, east in ((1.0, 0.0), (1.0, 1.0), (0.0, 0.0)):
            pilot.fly_to(north, east)
        rows = len(poses.read_text().splitlines()) - 1
        rec.send_signal(signal.SIGKILL)
        rec.wait(timeout=10)
    finally:
        if rec.poll() is None:
            rec.kill()
        rec.communicate()
    flight = read_flight(out)
    assert len(flight) >= 8 and abs(len(flight) - rows) <= 1
    pos = flight.positions_ned_m()
    assert pos[:, 0].min() > -0.3 and pos[:, 0].max() > 0.7 and pos[:, 1].max() > 0.7
    times = [p.t_s for p in flight.poses]
    assert times == sorted(times)
    result = console("homing.train.cli", "train_main",
                     [str(out), "--out", str(tmp_path / "run"), "--preset", "fast",
                      "--epochs", "1", "--quiet"], tmp_path, 120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert (tmp_path / "run" / "model.pt").exists()


def test_homes_with_a_tilting_camera_compensating_its_attitude(small_model, tmp_path: Path
                                                               ) -> None:
    """`homing-sitl run --camera-attitude` (the camera tilts with the vehicle) and
    homing-onboard's attitude-compensated unwarp (--attitude-unwarp), from takeoff: home, every
    look logged with the roll and pitch at its capture time, and unwarped through the tilted
    maps."""
    start = (NEST_ENU[0] + START_OFFSET_EN[0], NEST_ENU[1] + START_OFFSET_EN[1])
    log = tmp_path / "homing.jsonl"
    with SitlProcess("--camera-attitude", world=WORLD, seed=SEED, start=start,
                     camera_size=SIZE) as s:
        proc = _onboard(s, small_model, log, "--takeoff", str(ALT_M), "--max-steps", "40",
                        "--attitude-unwarp")
        code, err = finish(proc, 150)
        end = truth(s)[-1]
    records = read_log(log)
    assert records[0]["event"] == "start" and records[0]["attitude_unwarp"] is True
    assert code == 0 and records[-1]["outcome"] == "arrived", err[-2000:]
    assert _distance_to_nest(end) < 0.75, (records[-1], end)
    looks = [r for r in records if r["event"] == "step" and r.get("predicted_rad") is not None]
    assert len(looks) >= 5
    assert all(math.isfinite(r["roll_rad"]) and abs(r["roll_rad"]) < 0.2 for r in looks)
    tilted = [r for r in looks if (r["roll_rad"], r["pitch_rad"]) != (0.0, 0.0)]
    assert tilted and all("maps" in r["timings_ms"] for r in tilted)
