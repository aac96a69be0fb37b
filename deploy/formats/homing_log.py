"""`homing.jsonl`: the flight log of `homing-onboard`, one JSON object per line.

Every line has `event` and `t_s` (host monotonic seconds) and `wall_time` (Unix seconds):
    {"event": "start", ...options...}
    {"event": "phase", "phase": "homing", "reason": "..."}
    {"event": "step", "step": 3, "phase": "homing", "north_m": .., "east_m": .., "down_m": ..,
     "yaw_rad": .., "frame_yaw_rad": .., "gaze_yaw_rad": .., "predicted_rad": ..,
     "confidence": .., "bearing_rad": ..,
     "command": {"north_m": .., "east_m": .., "down_m": .., "yaw_rad": ..} | null,
     "frame_age_s": .., "frame_seq": .., "timings_ms": {...}, "refusal": null | "reason",
     "decision": "step" | "hold" | "arrived", "frame_file": "look-00003.png" (--save-frames),
     "step_from": "target" | "estimate", "step_from_ne": [n, e] (where a step from this look
     starts), "achieved_step_m": .. (the first look after a flown step: the distance between
     the estimates at the two looks)}
    {"event": "summary", "outcome": "arrived" | ..., "reason": "...", "steps": N, ...}

Each line is written whole, flushed and fsynced before the call returns, so a crash or a
SIGKILL loses at most the line being written; `read_log` skips a torn last line.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from homing.deploy.formats.jsonl import JsonlAppender, JsonlError, numbered_records


class HomingLogError(ValueError):
    """A flight log cannot be written or read; the message names the file and line."""


class HomingLog:
    """Append-only JSONL writer, each line fsynced; also a context manager."""

    def __init__(self, path: str | Path, clock: Any = time.monotonic) -> None:
        self.path = Path(path)
        self.clock = clock
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._out = JsonlAppender(self.path)
        except OSError as e:
            raise HomingLogError(f"{self.path}: cannot open the flight log ({e.strerror})"
                                 ) from None

    @property
    def lines(self) -> int:
        return self._out.lines

    def write(self, event: str, **fields: Any) -> dict[str, Any]:
        record = {"event": event, "t_s": round(self.clock(), 6),
                  "wall_time": round(time.time(), 3), **fields}
        self._out.append(record)
        return record

    def close(self) -> None:
        self._out.close()

    def __enter__(self) -> HomingLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_log(path: str | Path, *, missing_ok: bool = False) -> list[dict[str, Any]]:
    """All complete records; a torn last line (a crash mid-write, or the line being written
    while a mission tool reads along) is dropped, damage anywhere else is an error naming the
    line. `missing_ok`: a log not created yet holds no records."""
    try:
        numbered = numbered_records(path, missing_ok=missing_ok)
    except JsonlError as e:
        raise HomingLogError(str(e)) from None
    for line, record in numbered:
        if "event" not in record:
            raise HomingLogError(f"{path}:{line}: a record needs an 'event' field")
    return [record for _, record in numbered]


class FrameStore:
    """`--save-frames DIR`: the raw frame of each look as a lossless PNG, named in its log line.

    Each file is written to a temporary name, fsynced and renamed, so a crash leaves either
    the whole frame or none under its name; the log line naming it is written after it."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise HomingLogError(f"{self.folder}: cannot create the frames folder "
                                 f"({e.strerror})") from None
        self.saved = 0

    def save(self, image: Any, look: int) -> str:
        """Writes look `look`'s frame; returns its file name (relative to the folder)."""
        import cv2

        name = f"look-{look:05d}.png"
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise HomingLogError(f"{self.folder / name}: cannot encode the frame")
        tmp = self.folder / (name + ".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(buf.tobytes())
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, self.folder / name)
        self.saved += 1
        return name

    @staticmethod
    def load(folder: str | Path, name: str) -> Any:
        """The frame as saved (gray or BGR, uint8); HomingLogError naming a missing file."""
        import cv2

        # the name comes from a log line: it must not lead outside the folder the user named
        if (not isinstance(name, str) or not name or "\x00" in name or Path(name).is_absolute()
                or ".." in Path(name).parts):
            raise HomingLogError(f"frame name {name!r} is not a file name inside {folder}")
        path = Path(folder) / name
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise HomingLogError(f"{path}: frame missing or unreadable")
        return image
