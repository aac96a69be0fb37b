"""A video and the autopilot's telemetry log -> a learning-flight folder (`homing-train import
--video v.mp4 --log flight.tlog`).

Positions come from the log's LOCAL_POSITION_NED (local NED metres from the EKF origin), yaw
from ATTITUDE, both on the autopilot's boot clock (`time_boot_ms`), read with pymavlink's
mavutil reader. An ArduPilot DataFlash log (`.bin`, the autopilot's own SD-card log) gives the
same on the same clock (`TimeUS`): positions from the EKF's XKF1 of core 0 (EKF3; NKF1 of
EKF2 in older logs), fields PN, PE, PD in metres from the EKF origin, and yaw from ATT.Yaw
(degrees, 0-360). A video frame's time is its presentation time in the file (OpenCV's
CAP_PROP_POS_MSEC, or index / fps where the container gives none); `--sync-offset S` says where
the video starts on the boot clock:

    t_log = t_video + S      (seconds)

Each frame gets the pose interpolated at t_log as `homing-onboard record` does
(homing.deploy.pose_series: linear, yaw along the shorter arc, nothing across a telemetry gap
over 0.25 s), and is kept when it lies at least `--every-m` (3-D) from the last kept frame.
Frames outside the log, in a gap, or too close are counted and reported.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.formats.learning_flight import FlightMeta, FlightPose, FlightWriter
from homing.deploy.formats.progress import Progress
from homing.deploy.lens import LensModel
from homing.deploy.pose_series import MAX_GAP_S, Sample, far_enough, interpolate
from homing.deploy.unwarp import to_gray
from homing.train.import_sync import Sync, find_offset, log_series, video_motion
from homing.train.importer import FlightImportError, write_flight_atomically

POSITION: Final = "LOCAL_POSITION_NED"
ATTITUDE: Final = "ATTITUDE"
SOURCE: Final = "tlog-local-position"  # poses.csv's source: LOCAL_POSITION_NED + ATTITUDE
BIN_SOURCE: Final = "bin-ekf-position"  # a DataFlash log's XKF1/NKF1 + ATT
BIN_POSITIONS: Final = ("XKF1", "NKF1")  # EKF3, EKF2: PN, PE, PD from the EKF origin
BIN_ATTITUDE: Final = "ATT"
DF_HEADER: Final = b"\xa3\x95"  # every DataFlash record starts with it
REBOOT_JUMP_S: Final = 1.0  # the boot clock going back further than this: the autopilot rebooted


# --- the log --------------------------------------------------------------------------------


@dataclass(frozen=True)
class LogMessage:
    """What the importer needs of one log message: its type, boot-clock time and values."""

    kind: str            # POSITION: (north_m, east_m, down_m); ATTITUDE: (yaw_rad,)
    t_s: float
    values: tuple[float, ...]


@dataclass(frozen=True)
class PoseLog:
    """The position and yaw series of a log, each strictly increasing in time (and the times
    alone, so that a lookup is one bisection)."""

    name: str
    positions: tuple[Sample, ...]
    yaws: tuple[Sample, ...]
    dropped: int = 0     # repeated or out-of-order messages, and non-finite values
    source: str = SOURCE  # poses.csv's source column
    position_times: tuple[float, ...] = field(init=False, repr=False)
    yaw_times: tuple[float, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_times", tuple(s.t_s for s in self.positions))
        object.__setattr__(self, "yaw_times", tuple(s.t_s for s in self.yaws))

    def pose_at(self, t_s: float) -> FlightPose | None:
        """The interpolated pose at boot-clock time t_s, or None (outside the log, a gap)."""
        pos = interpolate(self.positions, t_s, MAX_GAP_S, times=self.position_times)
        yaw = interpolate(self.yaws, t_s, MAX_GAP_S, angle_index=0, times=self.yaw_times)
        if pos is None or yaw is None:
            return None
        return FlightPose(t_s, pos[0], pos[1], pos[2], yaw[0], self.source)

    def span_s(self) -> tuple[float, float]:
        return self.positions[0].t_s, self.positions[-1].t_s


def pose_log(messages: Iterable[LogMessage], name: str, source: str = SOURCE) -> PoseLog:
    """The series from messages in log order; refuses a log without positions or yaw, and one
    whose boot clock restarts (two flights or a reboot: split the log first)."""
    series: dict[str, list[Sample]] = {POSITION: [], ATTITUDE: []}
    dropped = 0
    for i, m in enumerate(messages):
        target = series[m.kind]
        if target and m.t_s < target[-1].t_s - REBOOT_JUMP_S:
            raise FlightImportError(
                f"{name}: message {i + 1} ({m.kind}): the autopilot's clock goes back from "
                f"{target[-1].t_s:.3f} s to {m.t_s:.3f} s (a reboot?); split the log")
        if (target and m.t_s <= target[-1].t_s) or not all(map(math.isfinite, m.values)):
            dropped += 1
            continue
        target.append(Sample(m.t_s, m.values))
    for kind, found in series.items():
        if len(found) < 2:
            raise FlightImportError(f"{name}: {len(found)} {kind} message(s); the import needs "
                                    f"positions (LOCAL_POSITION_NED) and yaw (ATTITUDE) over the "
                                    f"flight")
    return PoseLog(name, tuple(series[POSITION]), tuple(series[ATTITUDE]), dropped, source)


def tlog_messages(path: Path) -> Iterator[LogMessage]:
    """LOCAL_POSITION_NED and ATTITUDE of a tlog, via pymavlink's log reader."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    try:
        while (m := log.recv_match(type=[POSITION, ATTITUDE])) is not None:
            if m.get_type() == POSITION:
                yield LogMessage(POSITION, m.time_boot_ms / 1000.0, (m.x, m.y, m.z))
            else:
                yield LogMessage(ATTITUDE, m.time_boot_ms / 1000.0, (m.yaw,))
    finally:
        log.close()


def bin_messages(path: Path) -> Iterator[LogMessage]:
    """XKF1 (or NKF1) of EKF core 0 and ATT of a DataFlash log, via pymavlink's DFReader. One
    position series only: a log holding both EKF3's XKF1 and EKF2's NKF1 gives XKF1."""
    from pymavlink import DFReader

    with path.open("rb") as f:  # DFReader would print a line per byte of a file that is not
        if f.read(2) != DF_HEADER:
            raise FlightImportError(f"{path}: not a DataFlash log (no 0xA3 0x95 record header "
                                    f"at its start)")
    log = DFReader.DFReader_binary(str(path), zero_time_base=False)
    try:
        kinds = set(log.name_to_id)
        position = next((k for k in BIN_POSITIONS if k in kinds), None)
        if position is None:
            raise FlightImportError(f"{path}: no XKF1 or NKF1 (EKF position) messages in the "
                                    f"log's formats")
        while (m := log.recv_match(type=[position, BIN_ATTITUDE])) is not None:
            t_s = m.TimeUS / 1e6
            if m.get_type() == BIN_ATTITUDE:
                yield LogMessage(ATTITUDE, t_s, (float(cv.wrap_angle(math.radians(m.Yaw))),))
            elif getattr(m, "C", 0) == 0:  # the primary core's solution (older logs: no C)
                yield LogMessage(POSITION, t_s, (m.PN, m.PE, m.PD))
    finally:
        log.close()


def read_log(path: Path) -> PoseLog:
    """A telemetry log (.tlog) or a DataFlash log (.bin)."""
    if not path.is_file():
        raise FlightImportError(f"{path}: no such log file (--log)")
    suffix = path.suffix.lower()
    if suffix == ".tlog":
        return pose_log(tlog_messages(path), str(path))
    if suffix == ".bin":
        return pose_log(bin_messages(path), str(path), BIN_SOURCE)
    raise FlightImportError(f"{path}: --log takes a telemetry log (.tlog) or an ArduPilot "
                            f"DataFlash log (.bin), not {suffix or 'a file without a suffix'}")


# --- the video ------------------------------------------------------------------------------


def video_frame_count(path: Path) -> int:
    """The container's frame count (for the progress bar; 0 where it does not say)."""
    cap = cv2.VideoCapture(str(path))
    try:
        return max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0) if cap.isOpened() else 0
    finally:
        cap.release()


def video_frames(path: Path) -> Iterator[tuple[int, float, NDArray[np.uint8]]]:
    """(index, time in the video (s), frame) of every frame."""
    if not path.is_file():
        raise FlightImportError(f"{path}: no such video file (--video)")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise FlightImportError(f"{path}: not a video that OpenCV can read")
        fps = cap.get(cv2.CAP_PROP_FPS)
        index = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            yield index, frame_time_s(cap.get(cv2.CAP_PROP_POS_MSEC), index, fps, path), frame
            index += 1
        if index == 0:
            raise FlightImportError(f"{path}: no frame could be decoded")
    finally:
        cap.release()


def frame_time_s(pos_msec: float, index: int, fps: float, path: Path) -> float:
    """The presentation time of the frame just read (OpenCV's FFmpeg backend reports it after
    read()), else index / fps where the container gives none."""
    if pos_msec > 0 or index == 0:
        return pos_msec / 1000.0
    if not fps > 0:
        raise FlightImportError(f"{path}: the video gives neither frame times nor a frame rate")
    return index / fps


# --- the import -----------------------------------------------------------------------------


@dataclass
class VideoImport:
    """What happened to the video's frames."""

    video_frames: int = 0
    kept: int = 0
    without_pose: int = 0      # outside the log's span, or in a telemetry gap
    too_close: int = 0         # nearer than --every-m to the last kept frame
    video_span_s: tuple[float, float] = (0.0, 0.0)
    sync: Sync | None = None   # --sync-offset auto: what the alignment found

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "frames": self.kept, "video_frames": self.video_frames,
            "without_pose": self.without_pose, "too_close": self.too_close,
            "video_span_s": [round(t, 3) for t in self.video_span_s]}
        if self.sync is not None:
            out["sync"] = self.sync.as_dict()
        return out


def default_nest(log: PoseLog, sync_offset_s: float) -> tuple[float, float]:
    """Where the vehicle was when the video started (or at the log's first position after)."""
    pose = log.pose_at(sync_offset_s)
    if pose is not None:
        return pose.north_m, pose.east_m
    after = [s for s in log.positions if s.t_s >= sync_offset_s] or log.positions[-1:]
    return after[0].value[0], after[0].value[1]


def check_frame(frame: NDArray[np.uint8], lens: LensModel, where: str) -> None:
    h, w = frame.shape[:2]
    if (w, h) != (lens.image_width_px, lens.image_height_px):
        raise FlightImportError(f"{where} is {w} x {h} px but the calibration is for "
                                f"{lens.image_width_px} x {lens.image_height_px}")


def import_video(video: Path, log_path: Path, lens: LensModel, out: Path, *,
                 sync_offset_s: float | None, every_m: float,
                 nest_ned_m: tuple[float, float] | None, color: bool = False,
                 progress: bool = False) -> VideoImport:
    """The video + log source; returns what happened to the frames. `sync_offset_s` None:
    found from the motion seen in both (train/import_sync.py)."""
    if not every_m >= 0:
        raise FlightImportError(f"--every-m must be >= 0, got {every_m}")
    if sync_offset_s is not None and not math.isfinite(sync_offset_s):
        raise FlightImportError(f"--sync-offset must be a finite number, got {sync_offset_s}")
    if not video.is_file():  # before reading a long log
        raise FlightImportError(f"{video}: no such video file (--video)")
    log = read_log(log_path)
    result = VideoImport()
    if sync_offset_s is None:
        result.sync = find_offset(video_motion(lambda: video_frames(video), lens),
                                  log_series(log.positions, log.yaws))
        sync_offset_s = result.sync.offset_s
    nest = nest_ned_m if nest_ned_m is not None else default_nest(log, sync_offset_s)
    meta = FlightMeta(lens=lens, nest_ned_m=nest,
                      camera={"source": "imported video", "video": str(video.resolve()),
                              "gray": not color, "sync_offset_s": sync_offset_s,
                              **({} if result.sync is None else {"sync": result.sync.as_dict()})},
                      vehicle={"type": "imported", "log": str(log_path.resolve())},
                      notes=f"imported by homing-train import from {video.name} and "
                            f"{log_path.name}")

    def fill(writer: FlightWriter) -> None:
        last: FlightPose | None = None
        first_t = None
        with Progress(video_frame_count(video), "homing-train import", unit="frames",
                      enabled=progress) as bar:
            for index, t_video, frame in video_frames(video):
                check_frame(frame, lens, f"{video} frame {index}")
                first_t = t_video if first_t is None else first_t
                result.video_frames += 1
                result.video_span_s = (first_t, t_video)
                bar.update()
                pose = log.pose_at(t_video + sync_offset_s)
                if pose is None:
                    result.without_pose += 1
                elif not far_enough(pose, last, every_m):
                    result.too_close += 1
                else:
                    writer.append(frame if color else to_gray(frame), pose)
                    last = pose
                    result.kept += 1
        if result.kept == 0:
            lo, hi = log.span_s()
            v0, v1 = result.video_span_s
            raise FlightImportError(
                f"no frame of {video} has a pose: the video spans {v0 + sync_offset_s:.2f}.."
                f"{v1 + sync_offset_s:.2f} s on the autopilot's clock (--sync-offset "
                f"{sync_offset_s:g}), the log's positions {lo:.2f}..{hi:.2f} s")

    write_flight_atomically(out, meta, fill)
    return result
