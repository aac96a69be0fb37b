"""A SITL recording (`homing-sitl recording`: a video and a tlog, each on its own clock, with
the truth) imports with `--sync-offset auto`: the offset found is the recording's, so every
kept frame carries the simulated vehicle's pose at its own time, and the residual is
reported."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from homing.deploy.formats.learning_flight import read_flight
from homing.sitl.cli import main as sitl_main
from homing.sitl.learning_flight import pattern_offsets
from homing.sitl.recording import path_times, position_at, yaw_track
from homing.train.cli import train_main

START_S = 5.437  # not a multiple of the 0.1 s frame interval


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "rec"
    assert sitl_main(["recording", "--pattern", "grid", "--grid-size", "2", "--spacing", "1",
                      "--size", "160", "--video-start", str(START_S), "--out", str(out),
                      "--quiet"]) == 0
    return out


def test_the_recording_holds_its_truth(recording: Path) -> None:
    truth = json.loads((recording / "truth.json").read_text())
    assert truth["video_start_boot_s"] == START_S and truth["fps"] == 10.0
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(recording / "flight.tlog"))
    first = log.recv_match(type="LOCAL_POSITION_NED")
    assert first.time_boot_ms == round((START_S - 2.0) * 1000)  # 2 s of log before the video


def test_auto_sync_imports_the_recording_on_its_own_clock(recording: Path, tmp_path: Path,
                                                          capsys) -> None:
    out = tmp_path / "flight"
    assert train_main(["import", "--video", str(recording / "video.mp4"), "--log",
                       str(recording / "flight.tlog"), "--calib", str(recording / "calib.yaml"),
                       "--sync-offset", "auto", "--every-m", "0", "--nest", "0,0",
                       "--out", str(out), "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    sync = report["sync"]
    assert sync["method"] == "yaw" and sync["residual_deg"] < 0.5
    assert sync["offset_s"] == pytest.approx(START_S, abs=0.02)
    truth = json.loads((recording / "truth.json").read_text())
    flight = read_flight(out)
    assert len(flight) == report["frames"] == truth["frames"]
    offsets = pattern_offsets("grid", 1.0, 2.0)
    t_path = path_times(offsets, 0.5) + START_S
    frame_t = START_S + np.arange(len(flight)) / 10.0  # each frame's true boot time
    ne = np.array([[p.north_m, p.east_m] for p in flight.poses])
    assert np.hypot(*(ne - position_at(offsets, t_path, frame_t)).T).max() < 0.01  # <= 1 cm
    yaw = np.array([p.yaw_rad for p in flight.poses])
    yaw_err = np.angle(np.exp(1j * (yaw - yaw_track(offsets, t_path, frame_t))))
    assert np.abs(yaw_err).max() < math.radians(2.0)
