"""The learning-flight folder: what a vehicle (or the simulator) records and `homing-train` reads.

    flight/
      meta.json        schema version, calibration, camera, vehicle, nest (local NED), sitl block
      world.json       simulated flights only: the world document (`homing.sitl.world`)
      frames/          raw frames as PNG, one file per pose (written before its poses.csv row)
      poses.csv        frame,t_s,north_m,east_m,down_m,yaw_rad,source   (append-only)

Crash safety: each frame is written to a temporary name, fsynced and renamed before its row is
appended; each row is flushed and fsynced. A flight cut off mid-way (power loss, kill -9) is
therefore readable up to its last complete record: `read_flight` drops a truncated last line and
trailing rows whose frame file never landed, with a logged warning. Damage anywhere else (a bad
number, times going backwards, a frame missing in the middle) is a `FlightError` that names the
file and line.

Positions are local NED metres from the EKF origin; yaw is NED yaw in radians (0 north,
clockwise +) of the vehicle body; the camera's gaze adds the calibration's mounting offset.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy.formats.calib import CalibrationError, dict_from_lens, lens_from_dict
from homing.deploy.formats.text import read_text
from homing.deploy.lens import LensModel

SCHEMA_VERSION: Final = 1
META_FILE: Final = "meta.json"
WORLD_FILE: Final = "world.json"  # a simulated flight's world document (a few MB for a forest)
POSES_FILE: Final = "poses.csv"
FRAMES_DIR: Final = "frames"
COLUMNS: Final = ("frame", "t_s", "north_m", "east_m", "down_m", "yaw_rad", "source")
_NUMERIC: Final = COLUMNS[1:6]

log = logging.getLogger(__name__)


class FlightError(ValueError):
    """A learning-flight folder is unreadable or a record is wrong; names the file and line."""


@dataclass(frozen=True)
class FlightPose:
    """Where a frame was taken: local NED metres from the EKF origin, NED yaw of the body."""

    t_s: float
    north_m: float
    east_m: float
    down_m: float
    yaw_rad: float
    source: str  # where the pose came from, e.g. "ekf" on a vehicle, "sitl-truth" in SITL


@dataclass(frozen=True)
class FlightMeta:
    """meta.json. `origin_enu_m` (east, north) places the EKF origin in a simulated world and
    `world` is that world's document (`World.to_dict()`, stored as world.json); both are None on
    a real flight."""

    lens: LensModel
    nest_ned_m: tuple[float, float]
    camera: dict[str, Any] = field(default_factory=dict)
    vehicle: dict[str, Any] = field(default_factory=dict)
    origin_enu_m: tuple[float, float] | None = None
    world: dict[str, Any] | None = None
    notes: str = ""


# --- meta.json ------------------------------------------------------------------------------


def _meta_doc(meta: FlightMeta) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "calibration": dict_from_lens(meta.lens),
        "camera": dict(meta.camera),
        "vehicle": dict(meta.vehicle),
        "nest_ned_m": [float(meta.nest_ned_m[0]), float(meta.nest_ned_m[1])],
    }
    if meta.origin_enu_m is not None or meta.world is not None:
        world = meta.world or {}
        doc["sitl"] = {
            "origin_enu_m": None if meta.origin_enu_m is None
            else [float(meta.origin_enu_m[0]), float(meta.origin_enu_m[1])],
            "world_file": WORLD_FILE if meta.world is not None else None,
            "world_kind": world.get("kind"),
            "world_seed": world.get("seed"),
        }
    if meta.notes:
        doc["notes"] = meta.notes
    return doc


def _finite_pair(value: Any, where: str) -> tuple[float, float]:
    ok = (isinstance(value, list) and len(value) == 2
          and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value))
    if not ok or not all(math.isfinite(v) for v in value):
        raise FlightError(f"{where} must be a list of two finite numbers, got {value!r}")
    return float(value[0]), float(value[1])


def _dict_field(doc: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    value = doc.get(key, {})
    if not isinstance(value, dict):
        raise FlightError(f"{where}: '{key}' must be an object, got {value!r}")
    return value


def _read_json(path: Path, what: str) -> Any:
    text = read_text(path, FlightError, f"missing; {what}")
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise FlightError(f"{path}: not valid JSON (line {e.lineno}: {e.msg})") from None


def meta_from_doc(doc: Any, where: str, folder: Path | None = None) -> FlightMeta:
    """Parse a meta.json document (world.json is read from `folder`); errors name `where` and
    the field."""
    if not isinstance(doc, dict):
        raise FlightError(f"{where}: expected a JSON object, got {type(doc).__name__}")
    for key in ("schema_version", "calibration", "nest_ned_m"):
        if key not in doc:
            raise FlightError(f"{where}: missing required field '{key}'")
    if doc["schema_version"] != SCHEMA_VERSION:
        raise FlightError(f"{where}: schema_version {doc['schema_version']!r} is not supported "
                          f"(this homing reads {SCHEMA_VERSION})")
    try:
        lens = lens_from_dict(doc["calibration"], where=f"{where}: calibration")
    except CalibrationError as e:
        raise FlightError(str(e)) from None
    origin, world = None, None
    if "sitl" in doc:
        sitl = _dict_field(doc, "sitl", where)
        if sitl.get("origin_enu_m") is not None:
            origin = _finite_pair(sitl["origin_enu_m"], f"{where}: sitl.origin_enu_m")
        world_file = sitl.get("world_file")
        if world_file is not None:
            if world_file != WORLD_FILE or folder is None:
                raise FlightError(f"{where}: sitl.world_file must be {WORLD_FILE!r}, got "
                                  f"{world_file!r}")
            world = _read_json(folder / WORLD_FILE, f"{where} names it in sitl.world_file")
            if not isinstance(world, dict):
                raise FlightError(f"{folder / WORLD_FILE}: expected a JSON object")
    notes = doc.get("notes", "")
    if not isinstance(notes, str):
        raise FlightError(f"{where}: 'notes' must be a string, got {notes!r}")
    return FlightMeta(
        lens=lens,
        nest_ned_m=_finite_pair(doc["nest_ned_m"], f"{where}: nest_ned_m"),
        camera=_dict_field(doc, "camera", where),
        vehicle=_dict_field(doc, "vehicle", where),
        origin_enu_m=origin,
        world=world,
        notes=notes,
    )


# --- writing --------------------------------------------------------------------------------


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_durably(path: Path, data: bytes) -> None:
    """temp file + fsync + rename + directory fsync: the file is whole or absent."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _csv_line(values: list[str]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(values)
    return buf.getvalue()


class FlightWriter:
    """Records a learning flight: `append(frame, pose)` per frame; `close()` (or a `with`)."""

    def __init__(self, folder: str | Path, meta: FlightMeta) -> None:
        self.folder = Path(folder)
        self.meta = meta
        if (self.folder / POSES_FILE).exists() or (self.folder / META_FILE).exists():
            raise FlightError(f"{self.folder}: already holds a flight; choose an empty folder")
        (self.folder / FRAMES_DIR).mkdir(parents=True, exist_ok=True)
        if meta.world is not None:
            _write_durably(self.folder / WORLD_FILE,
                           (json.dumps(meta.world, separators=(",", ":")) + "\n").encode())
        _write_durably(self.folder / META_FILE,
                       (json.dumps(_meta_doc(meta), indent=1) + "\n").encode())
        self._poses = open(self.folder / POSES_FILE, "a", encoding="utf-8", newline="")
        self._write_row(list(COLUMNS))
        _fsync_dir(self.folder)
        self._count = 0
        self._last_t_s = -math.inf
        self._expected_shape = (meta.lens.image_height_px, meta.lens.image_width_px)

    def __len__(self) -> int:
        return self._count

    def _write_row(self, values: list[str]) -> None:
        self._poses.write(_csv_line(values))
        self._poses.flush()
        os.fsync(self._poses.fileno())

    def _check(self, frame: NDArray, pose: FlightPose) -> None:
        if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
            raise FlightError(f"{self.folder}: frame {self._count} must be a uint8 numpy image")
        if frame.ndim not in (2, 3) or (frame.ndim == 3 and frame.shape[2] not in (1, 3)):
            raise FlightError(f"{self.folder}: frame {self._count} has shape {frame.shape}; "
                              f"expected H x W gray or H x W x 3 BGR")
        if frame.shape[:2] != self._expected_shape:
            h, w = self._expected_shape
            raise FlightError(f"{self.folder}: frame {self._count} is {frame.shape[1]} x "
                              f"{frame.shape[0]} px but the calibration is for {w} x {h}")
        values = [getattr(pose, name) for name in _NUMERIC]
        if not all(math.isfinite(v) for v in values):
            raise FlightError(f"{self.folder}: pose {self._count} is not finite: {pose}")
        if pose.t_s < self._last_t_s:
            raise FlightError(f"{self.folder}: pose {self._count} t_s {pose.t_s} is before the "
                              f"previous pose's {self._last_t_s}")
        if not pose.source or any(c in pose.source for c in "\r\n"):
            raise FlightError(f"{self.folder}: pose {self._count} needs a one-line source")

    def append(self, frame: NDArray, pose: FlightPose) -> str:
        """Write the frame, then its row; returns the frame's file name (under frames/)."""
        if self._poses.closed:
            raise FlightError(f"{self.folder}: the writer is closed")
        self._check(frame, pose)
        ok, png = cv2.imencode(".png", frame)
        if not ok:
            raise FlightError(f"{self.folder}: could not encode frame {self._count} as PNG")
        name = f"{FRAMES_DIR}/{self._count:06d}.png"
        _write_durably(self.folder / name, png.tobytes())
        self._write_row([name, *(repr(float(getattr(pose, n))) for n in _NUMERIC), pose.source])
        self._count += 1
        self._last_t_s = pose.t_s
        return name

    def close(self) -> None:
        if not self._poses.closed:
            self._poses.close()

    def __enter__(self) -> FlightWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- reading --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Flight:
    """A learning flight read back: meta, poses and lazily loaded frames."""

    folder: Path
    meta: FlightMeta
    poses: tuple[FlightPose, ...]
    frame_names: tuple[str, ...]
    warnings: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.poses)

    def frame(self, i: int) -> NDArray[np.uint8]:
        """Raw frame i as stored (gray, or BGR)."""
        path = self.folder / self.frame_names[i]
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None or image.dtype != np.uint8:
            raise FlightError(f"{path}: not a readable 8-bit PNG frame")
        return image

    def positions_ned_m(self) -> NDArray[np.float64]:
        """(N, 2) (north, east) of every pose."""
        return np.array([[p.north_m, p.east_m] for p in self.poses], dtype=np.float64
                        ).reshape(-1, 2)

    def yaws_rad(self) -> NDArray[np.float64]:
        return np.array([p.yaw_rad for p in self.poses], dtype=np.float64)


def _read_meta(folder: Path) -> FlightMeta:
    path = folder / META_FILE
    doc = _read_json(path, f"{folder} is not a learning-flight folder")
    return meta_from_doc(doc, str(path), folder)


def finite_number(text: str, name: str, where: str,
                  error: type[ValueError] = FlightError) -> float:
    """A CSV field as a finite float; `error` names `where` (file and line) and the field."""
    try:
        value = float(text)
    except ValueError:
        raise error(f"{where}: {name} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise error(f"{where}: {name} {text!r} is not finite")
    return value


def _parse_row(fields: list[str], where: str) -> tuple[str, FlightPose]:
    if len(fields) != len(COLUMNS):
        raise FlightError(f"{where}: expected {len(COLUMNS)} fields, got {len(fields)}")
    values = {name: finite_number(text, name, where)
              for name, text in zip(_NUMERIC, fields[1:6], strict=True)}
    frame, source = fields[0], fields[6]
    if not frame or Path(frame).is_absolute() or ".." in Path(frame).parts:
        raise FlightError(f"{where}: frame {frame!r} must be a path inside the flight folder")
    if not source:
        raise FlightError(f"{where}: source is empty")
    return frame, FlightPose(source=source, **values)


def read_flight(folder: str | Path) -> Flight:
    """Read a flight folder up to its last complete record; see the module docstring."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FlightError(f"{folder}: no such flight folder")
    meta = _read_meta(folder)
    path = folder / POSES_FILE
    text = read_text(path, FlightError, f"missing; {folder} is not a learning-flight folder")
    warnings: list[str] = []
    lines = text.split("\n")
    if lines[-1]:  # no newline at the end: the last record was cut off while being written
        warnings.append(f"{path} line {len(lines)}: truncated last record dropped")
    lines = lines[:-1]
    if not lines:
        raise FlightError(f"{path}: empty (no header)")
    header = next(csv.reader([lines[0]]))
    if tuple(header) != COLUMNS:
        raise FlightError(f"{path} line 1: header {','.join(header)!r} is not "
                          f"{','.join(COLUMNS)!r}")
    names: list[str] = []
    poses: list[FlightPose] = []
    missing_from: int | None = None  # first line whose frame file is absent
    seen: dict[str, int] = {}
    for lineno, line in enumerate(lines[1:], start=2):
        where = f"{path} line {lineno}"
        name, pose = _parse_row(next(csv.reader([line])), where)
        if poses and pose.t_s < poses[-1].t_s:
            raise FlightError(f"{where}: t_s {pose.t_s} is before the previous row's "
                              f"{poses[-1].t_s} (rows must be in time order)")
        if name in seen:
            raise FlightError(f"{where}: frame {name!r} already used by line {seen[name]}")
        seen[name] = lineno
        if not (folder / name).is_file():
            missing_from = lineno if missing_from is None else missing_from
        elif missing_from is not None:
            raise FlightError(f"{path} line {missing_from}: frame "
                              f"{names[missing_from - 2]!r} is missing but later frames exist")
        names.append(name)
        poses.append(pose)
    if missing_from is not None:
        dropped = len(names) - (missing_from - 2)
        warnings.append(f"{path} line {missing_from}: {dropped} trailing row(s) whose frame is "
                        f"missing dropped")
        names, poses = names[: missing_from - 2], poses[: missing_from - 2]
    for w in warnings:
        log.warning(w)
    return Flight(folder=folder, meta=meta, poses=tuple(poses), frame_names=tuple(names),
                  warnings=tuple(warnings))
