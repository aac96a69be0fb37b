"""The onboard side of the attitude-compensated unwarp: ATTITUDE in the bridge's telemetry,
the attitude at a frame's capture time, the option, the controller's look and log, replay."""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from onboard_fakes import FakeVehicle  # tests/onboard (conftest.py puts it on sys.path)
from pymavlink.dialects.v20 import ardupilotmega as mav

from homing.deploy import home
from homing.deploy.attitude import Attitude, attitude_at, attitude_at_capture, recorded_attitude
from homing.deploy.camera import Frame
from homing.deploy.controller import ControllerConfig, HomingController
from homing.deploy.formats import cli
from homing.deploy.formats.config import parse_with_config
from homing.deploy.formats.homing_log import FrameStore, HomingLog, read_log
from homing.deploy.lens import LensModel
from homing.deploy.pipeline import Pipeline
from homing.deploy.unwarp import Unwarper
from homing.firmware_bridge.flavours import ARDUPILOT
from homing.firmware_bridge.receive import Inbound, TelemetryCache

MISSION = Path(__file__).resolve().parents[1] / "mission" / "data"


# --- the attitude at capture ------------------------------------------------------------------


def test_attitude_is_interpolated_at_the_capture_time() -> None:
    samples = [(10.0, 0.02, -0.04), (10.05, 0.04, -0.02), (10.10, 0.10, 0.0)]
    a = attitude_at(samples, 10.025)
    assert (a.roll_rad, a.pitch_rad) == pytest.approx((0.03, -0.03))
    a = attitude_at(samples, 10.08)
    assert (a.roll_rad, a.pitch_rad) == pytest.approx((0.076, -0.008))
    # outside the history: the nearest end holds
    assert attitude_at(samples, 10.5) == Attitude(0.10, 0.0)
    assert attitude_at(samples, 9.0) == Attitude(0.02, -0.04)
    assert attitude_at(samples, 10.05) == Attitude(0.04, -0.02)
    assert attitude_at([], 10.0) is None
    # across +-pi (a flip, never a hover): the short way round
    a = attitude_at([(0.0, math.pi - 0.1, 0.0), (1.0, -math.pi + 0.1, 0.0)], 0.25)
    assert a.roll_rad == pytest.approx(math.pi - 0.05)


def test_a_snapshot_without_history_gives_its_latest_or_none() -> None:
    class Snap:
        roll_rad, pitch_rad, attitudes = 0.1, -0.2, ()

    assert attitude_at_capture(Snap(), 5.0) == Attitude(0.1, -0.2)  # type: ignore[arg-type]
    Snap.roll_rad = None
    assert attitude_at_capture(Snap(), 5.0) is None  # type: ignore[arg-type]


def test_recorded_attitude_of_a_log_line() -> None:
    assert recorded_attitude({"roll_rad": 0.1, "pitch_rad": -0.05}, "x") == Attitude(0.1, -0.05)
    assert recorded_attitude({}, "x") is None
    with pytest.raises(ValueError, match="homing.jsonl line 7: roll_rad/pitch_rad"):
        recorded_attitude({"roll_rad": 0.1}, "homing.jsonl line 7")
    with pytest.raises(ValueError, match="finite"):
        Attitude(float("nan"), 0.0)


def test_the_bridge_keeps_attitude_from_attitude_messages() -> None:
    cache = TelemetryCache(ARDUPILOT, 1, 1)
    tx = mav.MAVLink(None, srcSystem=1, srcComponent=1)

    def send(t: float, roll: float, pitch: float) -> None:
        data = mav.MAVLink_attitude_message(int(t * 1000), roll, pitch, 1.0, 0, 0, 0).pack(tx)
        for m in Inbound().feed(data):
            cache.update(m, t)

    def snap(t: float):
        return cache.snapshot(t, link_ok=True, link_losses=0, pilot_override=False,
                              homing_active=False)

    assert snap(0.0).roll_rad is None and snap(0.0).attitudes == ()
    for i in range(50):
        send(1.0 + 0.05 * i, 0.01 * i, -0.002 * i)
    t = snap(3.5)
    assert t.roll_rad == pytest.approx(0.49) and t.pitch_rad == pytest.approx(-0.098)
    assert len(t.attitudes) == 40 and t.attitudes[-1][0] == pytest.approx(3.45)
    assert t.attitudes[0] == pytest.approx((1.5, 0.10, -0.02))   # 2 s kept, float32 values
    a = attitude_at_capture(t, 3.425)
    assert a.roll_rad == pytest.approx(0.485, abs=1e-6)
    send(3.5, float("nan"), 0.0)      # an unknown attitude is not interpolated across
    t = snap(3.6)
    assert t.roll_rad is None and t.attitudes == () and attitude_at_capture(t, 3.5) is None


# --- the option -------------------------------------------------------------------------------


def _parse(argv: list[str]):
    parser = cli.command_parser("homing-onboard", home, config=True)
    base = ["--mavlink", "udpin:127.0.0.1:14550", "--camera", "0", "--calib", "c.yaml",
            "--model", "m.onnx"]
    return parse_with_config(parser, base + argv).args


def test_attitude_unwarp_is_off_by_default_and_can_be_turned_on(tmp_path: Path) -> None:
    assert _parse([]).attitude_unwarp is False
    assert _parse(["--attitude-unwarp"]).attitude_unwarp is True
    assert _parse(["--no-attitude-unwarp"]).attitude_unwarp is False
    cfg = tmp_path / "onboard.toml"
    cfg.write_text("attitude_unwarp = true\n")
    assert _parse(["--config", str(cfg)]).attitude_unwarp is True
    assert _parse(["--config", str(cfg), "--no-attitude-unwarp"]).attitude_unwarp is False


# --- the controller's look --------------------------------------------------------------------

LENS = LensModel(64, 64, 31.5, 31.5, 10.0, 30.0, yaw_offset_deg=30.0)


class StillCamera:
    """Frames captured at a known time (the attitude history brackets it)."""

    def __init__(self, t_capture_s: float) -> None:
        self.t, self.seq = t_capture_s, 0

    def read_latest(self, max_age_s, *, newer_than_s=None, timeout_s=0.0) -> Frame:
        self.seq += 1
        image = np.random.default_rng(self.seq).integers(0, 256, (64, 64), dtype=np.uint8)
        return Frame(image, self.t, self.seq)


class SpyEngine:
    def __init__(self) -> None:
        self.panoramas: list[np.ndarray] = []

    def infer(self, pano):
        from dataclasses import dataclass

        @dataclass
        class Inf:
            angle_rad: float = 0.0
            confidence: float = 0.1   # below the gate: hold, look again
            output_xy: tuple[float, float] = (0.1, 0.0)

        self.panoramas.append(pano.copy())
        return Inf()


@pytest.mark.parametrize("on", [True, False])
def test_the_look_unwarps_at_the_attitude_of_the_capture_and_logs_it(tmp_path: Path,
                                                                      on: bool) -> None:
    now = time.monotonic()
    vehicle = FakeVehicle(2.0, 0.0)
    from dataclasses import replace
    vehicle.tel = replace(vehicle.tel, roll_rad=0.3, pitch_rad=0.3,   # the latest: not used
                          attitudes=((now - 0.1, 0.04, -0.06), (now + 0.1, 0.08, -0.02)))
    camera, engine = StillCamera(now), SpyEngine()
    with HomingLog(tmp_path / "homing.jsonl") as log:
        ctl = HomingController(vehicle, camera, Pipeline(LENS, engine, attitude_unwarp=on),
                               log, ControllerConfig(max_refusals=2, max_frame_age_s=60.0))
        ctl.run()
    steps = [r for r in read_log(tmp_path / "homing.jsonl") if r["event"] == "step"]
    assert len(steps) == 2
    assert steps[0]["roll_rad"] == pytest.approx(0.06)
    assert steps[0]["pitch_rad"] == pytest.approx(-0.04)
    frame = np.random.default_rng(1).integers(0, 256, (64, 64), dtype=np.uint8)
    unwarp = Unwarper(LENS)
    expected = unwarp(frame, 0.06, -0.04) if on else unwarp(frame)
    assert np.array_equal(engine.panoramas[0], expected)
    assert not np.array_equal(unwarp(frame, 0.06, -0.04), unwarp(frame))
    assert ("maps" in steps[0]["timings_ms"]) == on


# --- replay -----------------------------------------------------------------------------------


def _tilted_log(tmp_path: Path, attitude_unwarp: bool) -> Path:
    """The mission's recorded flight log with a roll and pitch on every look, as a flight
    with the option on or off would have logged it."""
    src = MISSION / "replay_log" / "homing.jsonl"
    lines = [json.loads(x) for x in src.read_text().splitlines() if x.strip()]
    out = []
    for i, rec in enumerate(lines):
        if rec["event"] == "start":
            rec = {**rec, "attitude_unwarp": attitude_unwarp}
        elif rec["event"] == "step":
            rec = {**rec, "roll_rad": 0.05 + 0.001 * i, "pitch_rad": -0.04}
        out.append(json.dumps(rec))
    path = tmp_path / "homing.jsonl"
    path.write_text("\n".join(out) + "\n")
    return path


def test_replay_unwarps_at_the_recorded_attitude_as_the_flight_did(tmp_path: Path) -> None:
    from homing.deploy.engine import InferenceEngine
    from homing.deploy.formats.calib import load_calibration
    from homing.deploy.replay import replay_log

    model, calib = MISSION / "replay_model.onnx", MISSION / "replay_log" / "calib.yaml"
    frames = MISSION / "replay_log" / "looks"
    off = replay_log(_tilted_log(tmp_path, False), frames, model, calib, tolerance_deg=0.2)
    assert off.identical           # the flight unwarped level: the attitude is only logged
    on = replay_log(_tilted_log(tmp_path, True), frames, model, calib)
    forced = replay_log(_tilted_log(tmp_path, False), frames, model, calib,
                        attitude_unwarp=True)
    # each replayed look is the pipeline's look through the recorded attitude, exactly
    lens = load_calibration(calib)
    pipeline = Pipeline(lens, InferenceEngine(model, lens), attitude_unwarp=True)
    records = [r for r in read_log(tmp_path / "homing.jsonl") if r["event"] == "step"]
    checked = 0
    for row, rec in zip(on.rows, records, strict=True):
        if row.replayed is None or row.replayed.predicted_rad is None:
            continue
        look = pipeline.look(FrameStore.load(frames, rec["frame_file"]), rec["yaw_rad"],
                             Attitude(rec["roll_rad"], rec["pitch_rad"]))
        assert row.replayed.predicted_rad == look.relative_rad
        checked += 1
    assert checked >= 10
    assert [r.replayed for r in on.rows] == [r.replayed for r in forced.rows]
    # these frames were level: compensating a tilt they did not have moves the angles
    assert on.summary["angle_diff_deg_max"] > 0.5


def test_replay_refuses_a_half_recorded_attitude(tmp_path: Path) -> None:
    from homing.deploy.replay import ReplayError, replay_log

    log = _tilted_log(tmp_path, True)
    lines = log.read_text().splitlines()
    i = next(k for k, x in enumerate(lines) if '"event": "step"' in x)
    rec = json.loads(lines[i])
    del rec["pitch_rad"]
    lines[i] = json.dumps(rec)
    log.write_text("\n".join(lines) + "\n")
    shutil.copy(MISSION / "replay_log" / "calib.yaml", tmp_path / "calib.yaml")
    with pytest.raises(ReplayError, match="look 1: step line: roll_rad/pitch_rad"):
        replay_log(log, MISSION / "replay_log" / "looks", MISSION / "replay_model.onnx",
                   tmp_path / "calib.yaml")
