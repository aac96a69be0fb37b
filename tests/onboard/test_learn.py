"""`homing-onboard learn`: the torch-free loop resumes to the same weights as an uninterrupted
run, refuses another run's checkpoint, and the command writes a model that the onboard engine
opens, reports over MAVLink, leaves the flight untouched and runs with torch and onnx absent."""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from homing.deploy import conventions as cv
from homing.deploy import learn_cli
from homing.deploy.dataset import PanoramaDataset
from homing.deploy.engine import InferenceEngine
from homing.deploy.formats.calib import save_calibration
from homing.deploy.formats.learning_flight import FlightMeta, FlightPose, FlightWriter
from homing.deploy.learning import (
    CHECKPOINT,
    PRESETS,
    LearnConfig,
    LearnError,
    Plateau,
    Preset,
    learn,
)
from homing.deploy.lens import LensModel
from homing.deploy.onboard import main as onboard_main

LENS = LensModel(image_width_px=240, image_height_px=240, center_x_px=119.5, center_y_px=119.5,
                 radius_inner_px=56.0, radius_outer_px=118.0, yaw_offset_deg=10.0)
OFFSETS = [(0.0, 0.02), (1.0, 0.5), (-0.7, 1.2), (0.4, -1.5), (-1.1, -0.6)]


def _dataset(seed: int = 0) -> PanoramaDataset:
    rng = np.random.default_rng(seed)
    panos = rng.integers(0, 256, (4, cv.PANO_ROWS, cv.PANO_COLS), dtype=np.uint8)
    return PanoramaDataset(panos, np.array(OFFSETS[1:]), rng.uniform(-3, 3, 4), (0.0, 0.0),
                           mount_offset_rad=0.2)


def _flight(folder: Path) -> Path:
    """Five noise frames; the first within the exclusion radius of the nest."""
    rng = np.random.default_rng(3)
    with FlightWriter(folder, FlightMeta(lens=LENS, nest_ned_m=(0.0, 0.0))) as writer:
        for i, (n, e) in enumerate(OFFSETS):
            frame = rng.integers(0, 256, (LENS.image_height_px, LENS.image_width_px),
                                 dtype=np.uint8)
            writer.append(frame, FlightPose(float(i), n, e, -1.5, 0.3 * i, "test"))
    return folder


def _tree_digest(folder: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(folder.rglob("*")):
        h.update(str(path.relative_to(folder)).encode())
        if path.is_file():
            h.update(path.read_bytes())
    return h.hexdigest()


SMALL = Preset("small", batch_size=2, lr=3e-3, epochs=1)


def test_a_stopped_run_resumes_to_the_weights_of_an_uninterrupted_one(tmp_path) -> None:
    ds = _dataset()
    config = LearnConfig(preset=SMALL, seed=4, epochs=0.5, checkpoint_every=50)  # 720 samples
    whole = learn(ds, config)
    seen = []
    stopped = learn(ds, config, tmp_path, progress=lambda n, _: seen.append(n),
                    stop=lambda: bool(seen) and seen[-1] >= 300)
    assert stopped.progress.seen == 300 and (tmp_path / CHECKPOINT).exists()
    resumed = learn(ds, config, tmp_path)
    assert resumed.resumed_from == 300 and resumed.progress.seen == 720
    for key, value in whole.state.items():
        assert np.array_equal(resumed.state[key], value), key
    assert np.array_equal(resumed.step_losses, whole.step_losses)
    assert resumed.progress.epoch_losses == whole.progress.epoch_losses


def test_a_resume_across_an_epoch_boundary_keeps_the_order_and_the_scheduler(tmp_path) -> None:
    ds = _dataset(1)
    config = LearnConfig(preset=SMALL, seed=2, epochs=1.25, checkpoint_every=100)
    whole = learn(ds, config)
    seen = []
    learn(ds, config, tmp_path, progress=lambda n, _: seen.append(n),
          stop=lambda: bool(seen) and seen[-1] >= 1500)  # epoch 2, 60 samples in
    resumed = learn(ds, config, tmp_path)
    assert resumed.progress.epoch == whole.progress.epoch == 2
    for key, value in whole.state.items():
        assert np.array_equal(resumed.state[key], value), key


def test_a_stop_at_the_last_sample_leaves_the_run_done(tmp_path) -> None:
    ds = _dataset()
    config = LearnConfig(preset=SMALL, seed=4, max_samples=100)
    done = learn(ds, config, tmp_path, stop=lambda: True)   # asked to stop at every step
    assert done.progress.seen == 2 and done.resumed_from == 0   # stopped after the first
    finished = learn(ds, config, tmp_path)
    assert finished.progress.seen == 100 and finished.progress.epoch_losses
    again = learn(ds, config, tmp_path, stop=lambda: True)   # resumes a finished run
    assert again.resumed_from == 100 and again.progress.seen == 100
    assert again.progress.epoch_losses == finished.progress.epoch_losses


def test_another_runs_checkpoint_is_refused_by_name(tmp_path) -> None:
    ds = _dataset()
    learn(ds, LearnConfig(preset=SMALL, seed=1, max_samples=40), tmp_path)
    with pytest.raises(LearnError, match=rf"{CHECKPOINT}.*another flight or recipe"):
        learn(ds, LearnConfig(preset=SMALL, seed=2, max_samples=40), tmp_path)
    (tmp_path / CHECKPOINT).write_bytes(b"half a file")
    with pytest.raises(LearnError, match="not a readable checkpoint"):
        learn(ds, LearnConfig(preset=SMALL, seed=1, max_samples=40), tmp_path)


def test_plateau_waits_patience_epochs_then_lowers_the_rate() -> None:
    p = Plateau(factor=0.5, patience=2)
    lrs = [p_lr := 1.0]
    for loss in [10.0, 9.0, 9.0, 9.0, 9.0, 8.0, 8.0, 8.0, 8.0]:
        p_lr = p.step(loss, p_lr)
        lrs.append(p_lr)
    assert lrs == [1.0, 1.0, 1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.5, 0.25]


def test_learning_reduces_the_loss_on_a_learnable_flight() -> None:
    """Each location's panorama is a bright band at its home direction: the network can read
    the home vector off the view, and a few hundred samples bring the loss well down."""
    rng = np.random.default_rng(5)
    positions = rng.uniform(-3, 3, (6, 2))
    positions[np.hypot(*positions.T) < 0.5] += 1.0
    yaws = rng.uniform(-math.pi, math.pi, 6)
    panos = np.full((6, cv.PANO_ROWS, cv.PANO_COLS), 40, np.uint8)
    home = np.arctan2(-positions[:, 1], -positions[:, 0])   # NED: bearing of the nest
    for i in range(6):
        col = int(round(float(cv.column_of_relative_azimuth(
            math.degrees(cv.wrap_angle(home[i] - yaws[i])))))) % cv.PANO_COLS
        cols = np.arange(col - 60, col + 60) % cv.PANO_COLS
        panos[i][:, cols] = 230
    ds = PanoramaDataset(panos, positions, yaws, (0.0, 0.0))
    result = learn(ds, LearnConfig(preset=PRESETS["fast"], seed=0, max_samples=2000))
    losses = result.step_losses
    assert losses[-25:].mean() < 0.5 * losses[:25].mean()


def test_learn_writes_a_model_the_engine_opens_and_leaves_the_flight_alone(
        tmp_path, capsys) -> None:
    flight = _flight(tmp_path / "flight")
    before = _tree_digest(flight)
    out = tmp_path / "m" / "model.onnx"
    code = onboard_main(["learn", str(flight), "--out", str(out), "--int8", "--max-samples",
                         "120", "--preset", "fast", "--quiet"])
    assert code == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["path"] == str(out) and line["int8"] is True and line["samples"] == 120
    assert 0 <= line["train_error_deg_mean"] <= 180 and line["time_s"] > 0
    assert _tree_digest(flight) == before
    save_calibration(LENS, tmp_path / "calib.yaml")
    engine = InferenceEngine(out, LENS)
    assert engine.metadata["int8"] == "true"
    summary = json.loads((tmp_path / "m" / "model.onnx.learn" / "summary.json").read_text())
    assert summary["excluded_locations"] == [0] and summary["locations"] == 4
    assert summary["trainer"].startswith("homing-onboard learn")
    assert onboard_main(["learn", str(flight), "--out", str(out), "--quiet"]) == 2
    assert "exists; pass --force" in capsys.readouterr().err


def test_sigterm_checkpoints_and_the_same_command_resumes(tmp_path, capsys, monkeypatch) -> None:
    flight = _flight(tmp_path / "flight")
    args = ["learn", str(flight), "--preset", "fast", "--max-samples", "400",
            "--checkpoint-every", "40", "--quiet"]
    assert onboard_main([*args, "--out", str(tmp_path / "whole.onnx")]) == 0
    capsys.readouterr()
    real_learn = learn_cli.learn

    def signalled(*a, progress=None, **kw):
        def on_step(done: int, loss: float) -> None:
            progress(done, loss)
            if done == 160:
                os.kill(os.getpid(), signal.SIGTERM)   # as systemd or a user would
        return real_learn(*a, progress=on_step, **kw)

    monkeypatch.setattr(learn_cli, "learn", signalled)
    out = tmp_path / "resumed.onnx"
    assert onboard_main([*args, "--out", str(out)]) == 3
    assert "resumes from" in capsys.readouterr().err and not out.exists()
    monkeypatch.setattr(learn_cli, "learn", real_learn)
    assert onboard_main([*args, "--out", str(out)]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["resumed_from"] == 160
    whole = json.loads((tmp_path / "whole.onnx.learn" / "summary.json").read_text())
    resumed = json.loads((tmp_path / "resumed.onnx.learn" / "summary.json").read_text())
    assert resumed["train_error_deg_mean"] == whole["train_error_deg_mean"]
    assert resumed["final_loss"] == whole["final_loss"]


def test_ground_report_sends_percent_at_most_once_a_second_and_text_at_10_percent() -> None:
    class Link:
        def __init__(self) -> None:
            self.sent: list[tuple[str, object]] = []

        def named_value_float(self, name: str, value: float) -> None:
            self.sent.append((name, round(value, 3)))

        def status_text(self, text: str, severity: str) -> None:
            self.sent.append(("text", text))

    link, clock = Link(), [0.0]
    report = learn_cli.GroundReport(link, total=100, clock=lambda: clock[0])
    for done in range(1, 101):
        clock[0] += 0.3
        report.update(done, loss=1.0 / done)
    values = [v for n, v in link.sent if n == learn_cli.VALUE_NAME]
    texts = [v for n, v in link.sent if n == "text"]
    assert len(values) == 26 and values[0] == 1.0 and values[-1] == 100.0  # 30 s at 1 Hz
    assert len(texts) == 10 and texts[0].startswith("learn: 10% (10/100)")
    assert texts[-1].startswith("learn: 100% (100/100)")
    losses = [v for n, v in link.sent if n == learn_cli.LOSS_NAME]
    assert len(losses) == 10 and losses[0] == round(float(np.mean(1.0 / np.arange(1, 11))), 3)


def test_a_link_that_fails_warns_once_and_training_goes_on(capsys) -> None:
    class Down:
        def named_value_float(self, *_: object) -> None:
            raise OSError("network is unreachable")

        status_text = named_value_float

    report = learn_cli.GroundReport(Down(), total=20, clock=iter(range(100)).__next__)
    for done in range(1, 21):
        report.update(done, 0.5)
    err = capsys.readouterr().err
    assert err.count("cannot report over MAVLink: network is unreachable") == 1


def test_learn_runs_with_torch_and_onnx_absent(tmp_path) -> None:
    flight = _flight(tmp_path / "flight")
    out = tmp_path / "model.onnx"
    code = ("import sys; sys.modules['torch'] = None; sys.modules['onnx'] = None\n"
            "from homing.deploy.onboard import main\n"
            f"sys.exit(main(['learn', {str(flight)!r}, '--out', {str(out)!r}, '--int8', "
            "'--max-samples', '40', '--preset', 'fast', '--quiet']))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["path"] == str(out)
    assert out.stat().st_size > 0


@pytest.mark.parametrize("argv, message", [
    (["--epochs", "0"], "--epochs must be > 0"),
    (["--max-samples", "0"], "--max-samples must be >= 1"),
    (["--exclude-radius", "-1"], "--exclude-radius must be >= 0"),
    (["--nice", "-5"], "--nice must be >= 0"),
])
def test_bad_options_are_named(tmp_path, capsys, argv, message) -> None:
    flight = _flight(tmp_path / "flight")
    code = onboard_main(["learn", str(flight), "--out", str(tmp_path / "m.onnx"), *argv])
    assert code == 2 and message in capsys.readouterr().err


def test_a_missing_flight_is_named(tmp_path, capsys) -> None:
    code = onboard_main(["learn", str(tmp_path / "nope"), "--out", str(tmp_path / "m.onnx")])
    assert code == 2 and "nope" in capsys.readouterr().err


def test_learn_reports_over_a_real_link_and_never_commands(tmp_path, capsys) -> None:
    """Through the bridge to a raw-pymavlink autopilot on 127.0.0.1: STATUSTEXT at the start,
    every 10 % and the end, hm_learn up to 100, and not one command, mode or setpoint."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "bridge"))
    from bridge_fake_autopilot import FakeAutopilot

    flight = _flight(tmp_path / "flight")
    with FakeAutopilot() as ap:
        code = onboard_main(["learn", str(flight), "--out", str(tmp_path / "m.onnx"),
                             "--preset", "fast", "--max-samples", "80", "--quiet",
                             "--mavlink", ap.url, "--heartbeat-timeout", "5"])
        assert code == 0, capsys.readouterr().err
        texts = [bytes(r.msg.text, "ascii", "replace").decode() if isinstance(r.msg.text, str)
                 else r.msg.text.decode() for r in ap.messages("STATUSTEXT")]
        values = [(r.msg.name, r.msg.value) for r in ap.messages("NAMED_VALUE_FLOAT")]
        kinds = {r.msg.get_type() for r in ap.received}
        commands = {r.msg.command for r in ap.messages("COMMAND_LONG")}
    assert texts[0].startswith("learn: training fast, 80 samples of 4 views")
    assert sum(t.startswith("learn: ") and "% (" in t for t in texts) == 10
    assert any(t.startswith("learn: done: ") for t in texts)
    percents = [v for n, v in values if n == learn_cli.VALUE_NAME]
    assert percents[-1] == pytest.approx(100.0) and percents == sorted(percents)
    # the bridge asks for its telemetry streams (SET_MESSAGE_INTERVAL, REQUEST_MESSAGE): no
    # arming, mode, takeoff or setpoint
    assert commands <= {mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                        mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE}
    assert not kinds & {"COMMAND_INT", "SET_MODE", "SET_POSITION_TARGET_LOCAL_NED",
                        "SET_POSITION_TARGET_GLOBAL_INT"}
