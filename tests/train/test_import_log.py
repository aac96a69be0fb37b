"""`homing-train import --video v.mp4 --log flight.tlog --sync-offset S`: a synthetic tlog
(written with pymavlink: LOCAL_POSITION_NED at 20 Hz, ATTITUDE at 25 Hz, on the boot clock) and
a synthetic video (cv2.VideoWriter, 10 fps, each frame's index drawn into it as 8 binary
blocks) of a known trajectory. Every kept frame must carry the truth at its own time (index /
10 + S), frames outside the log must be counted out, and --every-m must space the kept ones."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from homing.deploy.formats.calib import save_calibration
from homing.deploy.formats.learning_flight import read_flight
from homing.deploy.lens import LensModel
from homing.train.cli import train_main
from homing.train.import_log import (
    ATTITUDE,
    BIN_SOURCE,
    POSITION,
    SOURCE,
    FlightImportError,
    LogMessage,
    frame_time_s,
    pose_log,
    read_log,
)
from homing.train.import_sync import LogSeries, VideoMotion, find_offset

LENS = LensModel(160, 120, 79.5, 59.5, 20.0, 55.0)
FPS = 10.0
FRAMES = 120            # 12 s of video
SYNC_S = 99.0           # the video starts at boot time 99.0 s
LOG_START_S, LOG_END_S = 100.0, 110.0   # positions; attitude runs 99.5 .. 110.5 s


def truth(t_s: float) -> tuple[float, float, float, float]:
    """(north, east, down, yaw) at boot time t_s; the yaw turns 40 deg/s through +-180."""
    u = t_s - LOG_START_S
    yaw = math.remainder(math.radians(40.0 * u) + 2.5, 2 * math.pi)
    return 0.5 * u, math.sin(0.3 * u), -2.0 - 0.01 * u, yaw


def tlog_bytes(path_of=truth) -> bytes:
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    records = []
    for k in range(201):                       # 100.00 .. 110.00 s at 20 Hz
        t = LOG_START_S + 0.05 * k
        n, e, d, _ = path_of(t)
        records.append((t, mav2.MAVLink_local_position_ned_message(
            round(t * 1000), n, e, d, 0.5, 0.0, 0.0)))
    for k in range(276):                       # 99.50 .. 110.50 s at 25 Hz
        t = 99.5 + 0.04 * k
        records.append((t, mav2.MAVLink_attitude_message(round(t * 1000), 0.0, 0.0,
                                                         path_of(t)[3], 0.0, 0.0, 0.0)))
    records.append((100.5, mav2.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)))  # not ours
    records.sort(key=lambda r: r[0])
    # tlog: a big-endian uint64 of Unix microseconds (the receiving GCS's clock), then the frame
    return b"".join(struct.pack(">Q", int((1.7e9 + t) * 1e6)) + bytes(m.pack(mav))
                    for t, m in records)


def draw_index(i: int) -> np.ndarray:
    frame = np.full((LENS.image_height_px, LENS.image_width_px, 3), 90, np.uint8)
    for bit in range(8):
        if i >> bit & 1:
            frame[10:50, 20 * bit:20 * bit + 20] = 250
    return frame


def read_index(frame: np.ndarray) -> int:
    gray = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    return sum(1 << bit for bit in range(8) if gray[20:40, 20 * bit + 5:20 * bit + 15].mean()
               > 170)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("rec")
    (root / "flight.tlog").write_bytes(tlog_bytes())
    writer = cv2.VideoWriter(str(root / "v.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), FPS,
                             (LENS.image_width_px, LENS.image_height_px))
    assert writer.isOpened()
    for i in range(FRAMES):
        writer.write(draw_index(i))
    writer.release()
    save_calibration(LENS, root / "calib.yaml")
    return root / "v.mp4", root / "flight.tlog", root / "calib.yaml"


def run_import(recording: tuple[Path, Path, Path], out: Path, *extra: str) -> int:
    video, tlog, calib = recording
    return train_main(["import", "--video", str(video), "--log", str(tlog), "--calib",
                       str(calib), "--out", str(out), "--quiet", *extra])


def test_every_kept_frame_carries_the_truth_at_its_time(
        recording: tuple[Path, Path, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "flight"
    assert run_import(recording, out, "--sync-offset", str(SYNC_S), "--every-m", "0") == 0
    report = json.loads(capsys.readouterr().out)
    # Video frames 10..110 (boot time 100.0 .. 110.0 s) lie within the log's positions.
    assert report == {"out": str(out), "frames": 101, "video_frames": FRAMES,
                      "without_pose": FRAMES - 101, "too_close": 0, "video_span_s": [0.0, 11.9]}
    flight = read_flight(out)
    assert len(flight) == 101 and flight.meta.lens == LENS
    assert flight.meta.nest_ned_m == pytest.approx(truth(LOG_START_S)[:2], abs=1e-6)
    worst_m, worst_yaw = 0.0, 0.0
    for i, pose in enumerate(flight.poses):
        index = read_index(flight.frame(i))
        assert index == i + 10
        t = index / FPS + SYNC_S
        assert pose.t_s == pytest.approx(t, abs=1e-6) and pose.source == SOURCE
        n, e, d, yaw = truth(t)
        worst_m = max(worst_m, math.dist((pose.north_m, pose.east_m, pose.down_m), (n, e, d)))
        worst_yaw = max(worst_yaw, abs(math.remainder(pose.yaw_rad - yaw, 2 * math.pi)))
    assert worst_m < 1e-3                 # linear interpolation of a 20 Hz log: sub-mm
    assert worst_yaw < math.radians(0.01)  # along the shorter arc through +-180
    assert flight.frame(0).ndim == 2       # gray by default


def test_every_m_spaces_the_kept_frames(recording: tuple[Path, Path, Path], tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "flight"
    assert run_import(recording, out, "--sync-offset", str(SYNC_S), "--every-m", "0.12",
                      "--nest", "1,2") == 0
    report = json.loads(capsys.readouterr().out)
    flight = read_flight(out)
    assert flight.meta.nest_ned_m == (1.0, 2.0)
    steps = np.linalg.norm(np.diff([[p.north_m, p.east_m, p.down_m] for p in flight.poses],
                                   axis=0), axis=1)
    assert steps.min() >= 0.12
    # Frames 0.1 s apart move 0.05-0.06 m: every third is kept, the others are too close.
    assert steps.max() < 0.12 + 0.06
    assert report["frames"] == len(flight) and report["frames"] + report["too_close"] == 101


def test_a_wrong_sync_offset_is_refused_with_both_spans(
        recording: tuple[Path, Path, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "flight"
    assert run_import(recording, out, "--sync-offset", "500") == 2
    line = capsys.readouterr().err.strip()
    assert "no frame of" in line and "500.00..511.90 s" in line and "100.00..110.00 s" in line
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_frames_of_another_size_and_missing_options(
        recording: tuple[Path, Path, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    video, tlog, _ = recording
    other = tmp_path / "other.yaml"
    save_calibration(LENS.with_changes(image_width_px=200, center_x_px=99.5), other)
    assert run_import((video, tlog, other), tmp_path / "f", "--sync-offset", "99") == 2
    assert "v.mp4 frame 0 is 160 x 120 px but the calibration is for 200 x 120" in \
        capsys.readouterr().err
    assert run_import(recording, tmp_path / "f") == 2
    assert "--sync-offset S|auto is required" in capsys.readouterr().err
    assert train_main(["import", "--video", str(video), "--calib", str(other), "--out",
                       str(tmp_path / "f")]) == 2
    assert "--log missing" in capsys.readouterr().err
    assert train_main(["import", "--video", str(video), "--log", str(tlog), "--images",
                       str(tmp_path), "--calib", str(other), "--out", str(tmp_path / "f")]) == 2
    assert "give one source" in capsys.readouterr().err
    ulog = tmp_path / "flight.ulg"
    ulog.write_bytes(b"ULog")
    assert train_main(["import", "--video", str(video), "--log", str(ulog), "--sync-offset",
                       "0", "--calib", str(other), "--out", str(tmp_path / "f")]) == 2
    assert "flight.ulg: --log takes a telemetry log (.tlog) or an ArduPilot DataFlash log " \
        "(.bin), not .ulg" in capsys.readouterr().err
    assert run_import((tmp_path / "none.mp4", tlog, other), tmp_path / "f", "--sync-offset",
                      "99") == 2
    assert "none.mp4: no such video file (--video)" in capsys.readouterr().err
    assert not (tmp_path / "f").exists()


# --- --sync-offset auto ------------------------------------------------------------------------


def turning(t_s: float) -> tuple[float, float, float, float]:
    """truth's path with a yaw that turns unevenly (a steady turn could not be aligned)."""
    n, e, d, _ = truth(t_s)
    u = t_s - LOG_START_S
    return n, e, d, math.remainder(2.5 + 0.25 * u + 0.6 * math.sin(0.9 * u), 2 * math.pi)


def scene_frame(yaw_rad: float) -> np.ndarray:
    """The raw donut of a scene far away (a texture of world azimuth and elevation) seen at
    vehicle yaw `yaw_rad`: only the yaw changes what the camera sees."""
    ys, xs = np.mgrid[0:LENS.image_height_px, 0:LENS.image_width_px]
    az, el = LENS.ray_from_pixel(xs, ys)
    world = az + yaw_rad
    value = 120 + sum(40 / k * np.cos(k * world + 1.3 * k * k) for k in range(1, 12)) \
        + 30 * np.sin(3 * el + np.cos(5 * world))
    gray = np.nan_to_num(value, nan=0.0).clip(0, 255).astype(np.uint8)
    return cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)


@pytest.fixture(scope="module")
def turning_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("turn")
    (root / "flight.tlog").write_bytes(tlog_bytes(turning))
    writer = cv2.VideoWriter(str(root / "v.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), FPS,
                             (LENS.image_width_px, LENS.image_height_px))
    for i in range(FRAMES):
        writer.write(scene_frame(turning(i / FPS + SYNC_S)[3]))
    writer.release()
    save_calibration(LENS, root / "calib.yaml")
    return root / "v.mp4", root / "flight.tlog", root / "calib.yaml"


def test_auto_sync_finds_the_offset_from_the_turns_seen_in_both(
        turning_recording: tuple[Path, Path, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "flight"
    assert run_import(turning_recording, out, "--sync-offset", "auto", "--every-m", "0") == 0
    sync = json.loads(capsys.readouterr().out)["sync"]
    assert sync["method"] == "yaw" and sync["intervals"] >= 90
    assert sync["offset_s"] == pytest.approx(SYNC_S, abs=0.03)  # 1.5 cm at 0.5 m/s
    assert sync["residual_deg"] < 0.5   # per 0.1 s frame interval, turns of 1-8 deg
    flight = read_flight(out)
    assert flight.meta.camera["sync"] == sync
    assert flight.meta.camera["sync_offset_s"] == pytest.approx(sync["offset_s"], abs=1e-4)
    n, e, _, yaw = turning(flight.poses[0].t_s)
    assert math.hypot(flight.poses[0].north_m - n, flight.poses[0].east_m - e) < 1e-3


def test_auto_sync_refuses_a_steady_turn(recording: tuple[Path, Path, Path], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    video, _, calib = recording
    steady = tmp_path / "steady.tlog"
    steady.write_bytes(tlog_bytes())         # truth turns at 40 deg/s throughout
    writer = cv2.VideoWriter(str(tmp_path / "s.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), FPS,
                             (LENS.image_width_px, LENS.image_height_px))
    for i in range(40):
        writer.write(scene_frame(truth(i / FPS + SYNC_S)[3]))
    writer.release()
    assert run_import((tmp_path / "s.mp4", steady, calib), tmp_path / "f", "--sync-offset",
                      "auto") == 2
    assert "no offset stands out" in capsys.readouterr().err
    assert run_import((video, steady, calib), tmp_path / "f", "--sync-offset", "soon") == 2
    assert "--sync-offset (seconds or auto): value 'soon' is not a number" in \
        capsys.readouterr().err


def test_motion_alignment_without_turns() -> None:
    """A flight at one yaw: the image change per frame follows the distance flown."""
    times = np.arange(60) / 10.0
    speed = lambda t: 0.2 + 0.5 * np.abs(np.sin(0.8 * t))  # noqa: E731
    offset = 42.3
    pos_t = np.arange(0, 12, 0.05) + 40.0
    north = np.cumsum(speed(pos_t - 40.0)) * 0.05
    log = LogSeries(pos_t, np.stack([north, 0 * north, 0 * north], axis=1), pos_t,
                    np.zeros_like(pos_t))
    moved = log.displacements(times[:-1] + offset, times[1:] + offset)
    motion = VideoMotion(times, np.zeros(59), 0.05 + 3.0 * moved)
    sync = find_offset(motion, log)
    assert sync.method == "motion" and sync.offset_s == pytest.approx(offset, abs=0.03)
    assert sync.residual < 1e-3


# --- an ArduPilot DataFlash log (.bin) -------------------------------------------------------


def df_record(type_id: int, fmt: str, *values: object) -> bytes:
    return struct.pack("<BBB", 0xA3, 0x95, type_id) + struct.pack("<" + fmt, *values)


def df_format(type_id: int, name: str, fmt: str, columns: str, struct_fmt: str) -> bytes:
    length = 3 + struct.calcsize("<" + struct_fmt)
    return df_record(0x80, "BB4s16s64s", type_id, length, name.encode(), fmt.encode(),
                     columns.encode())


def bin_bytes() -> bytes:
    """A DataFlash log as ArduCopter writes one: FMT records, then XKF1 of two EKF cores at
    20 Hz (core 1 is off by 3 m: the importer must take core 0's) and ATT at 25 Hz, with
    roll/pitch/yaw in centidegrees (format c/C) and yaw in 0..360."""
    xkf1 = "<QBhhHfffffff"
    att = "<QhhhhHH"
    out = [df_format(0x80, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns", "BB4s16s64s"),
           df_format(160, "XKF1", "QBccCfffffff", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD",
                     xkf1[1:]),
           df_format(161, "ATT", "QccccCC", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw",
                     att[1:])]
    records = []
    for k in range(201):
        t = LOG_START_S + 0.05 * k
        n, e, d, yaw = truth(t)
        for core, bias in ((1, 3.0), (0, 0.0)):  # core 1 first: a repeat time is dropped
            records.append((t, df_record(160, xkf1[1:], round(t * 1e6), core, 0, 0, 0, 0.5, 0.0,
                                         0.0, 0.0, n + bias, e, d)))
    for k in range(276):
        t = 99.5 + 0.04 * k
        yaw_cd = round(math.degrees(truth(t)[3]) % 360.0 * 100) % 36000
        records.append((t, df_record(161, att[1:], round(t * 1e6), 0, 0, 0, 0, 0, yaw_cd)))
    records.sort(key=lambda r: r[0])
    return b"".join(out) + b"".join(r for _, r in records)


def test_a_dataflash_log_gives_the_same_poses(
        recording: tuple[Path, Path, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    video, _, calib = recording
    log = tmp_path / "00000042.BIN"
    log.write_bytes(bin_bytes())
    out = tmp_path / "flight"
    assert run_import((video, log, calib), out, "--sync-offset", str(SYNC_S), "--every-m",
                      "0") == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 101
    flight = read_flight(out)
    worst_m, worst_yaw = 0.0, 0.0
    for i, pose in enumerate(flight.poses):
        t = read_index(flight.frame(i)) / FPS + SYNC_S
        assert pose.t_s == pytest.approx(t, abs=1e-6) and pose.source == BIN_SOURCE
        n, e, d, yaw = truth(t)
        worst_m = max(worst_m, math.dist((pose.north_m, pose.east_m, pose.down_m), (n, e, d)))
        worst_yaw = max(worst_yaw, abs(math.remainder(pose.yaw_rad - yaw, 2 * math.pi)))
    assert worst_m < 1e-3                  # core 0's positions, not core 1's 3 m off
    assert worst_yaw < math.radians(0.02)  # centidegree yaw, wrapped from 0..360
    assert flight.meta.vehicle["log"] == str(log.resolve())


def test_a_dataflash_log_without_ekf_positions_or_not_a_log(tmp_path: Path) -> None:
    only_att = tmp_path / "att.bin"
    only_att.write_bytes(bin_bytes().replace(b"XKF1", b"XKQ1"))
    with pytest.raises(FlightImportError, match="att.bin: no XKF1 or NKF1"):
        read_log(only_att)
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x01\x02" * 40)
    with pytest.raises(FlightImportError, match=r"junk.bin: not a DataFlash log \(no 0xA3 0x95"):
        read_log(junk)


# --- the log parser (pure) ------------------------------------------------------------------


def test_pose_log_drops_repeats_and_refuses_a_reboot_or_missing_series() -> None:
    msgs = [LogMessage(POSITION, 1.0, (0.0, 0.0, 0.0)), LogMessage(ATTITUDE, 1.0, (0.1,)),
            LogMessage(POSITION, 1.0, (9.0, 9.0, 9.0)),            # the same time again
            LogMessage(POSITION, 1.1, (1.0, 0.0, 0.0)), LogMessage(ATTITUDE, 1.1, (0.2,)),
            LogMessage(POSITION, 0.5, (5.0, 0.0, 0.0)),            # late, within a second
            LogMessage(ATTITUDE, 1.2, (math.nan,))]
    log = pose_log(msgs, "x.tlog")
    assert [s.t_s for s in log.positions] == [1.0, 1.1] and log.dropped == 3
    pose = log.pose_at(1.05)
    assert pose is not None and (pose.north_m, pose.yaw_rad) == pytest.approx((0.5, 0.15))
    assert log.pose_at(1.2) is None and log.pose_at(0.9) is None
    with pytest.raises(FlightImportError, match=r"x.tlog: message 6 \(LOCAL_POSITION_NED\): the "
                                                r"autopilot's clock goes back from 1.100 s to "
                                                r"0.050 s"):
        pose_log(msgs[:5] + [LogMessage(POSITION, 0.05, (0.0, 0.0, 0.0))], "x.tlog")
    with pytest.raises(FlightImportError, match=r"x.tlog: 0 ATTITUDE message\(s\)"):
        pose_log([m for m in msgs if m.kind == POSITION], "x.tlog")


def test_frame_times_come_from_the_container_else_the_frame_rate() -> None:
    path = Path("v.mp4")
    assert frame_time_s(0.0, 0, 30.0, path) == 0.0
    assert frame_time_s(1234.5, 7, 30.0, path) == pytest.approx(1.2345)
    assert frame_time_s(0.0, 3, 30.0, path) == pytest.approx(0.1)
    with pytest.raises(FlightImportError, match="neither frame times nor a frame rate"):
        frame_time_s(0.0, 3, 0.0, path)
