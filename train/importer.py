"""Outside data -> a learning-flight folder that `homing-train` reads unchanged.

An image folder and a positions CSV (as the paper's authors published their grid and spiral):

    file,north_m,east_m[,yaw_deg][,down_m][,t_s]
    img_000.png,-5.0,-5.0,0
    ...

`file` is relative to the image folder (or absolute); north_m / east_m are local NED metres
(the nest given as --nest in the same frame); yaw_deg is the body's NED yaw in degrees (0 north,
clockwise positive; default 0); down_m is NED down (default 0: unknown); t_s the time of the
frame in seconds (default: the row number, so the poses keep the CSV's order). Any image
format cv2 reads; frames are stored as 8-bit PNG (gray stays gray). Every problem is refused
with the file and line before the flight is complete, and the folder appears only when it is
(it is written beside `out` under a temporary name and renamed), so a refused import leaves
nothing behind.

The parsing is small pure functions (`parse_header`, `parse_row`, `parse_positions`); the
writing goes through homing.deploy.formats.learning_flight's FlightWriter.
"""

from __future__ import annotations

import csv
import os
import shutil
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.formats.learning_flight import (
    FlightMeta,
    FlightPose,
    FlightWriter,
    finite_number,
)
from homing.deploy.formats.progress import Progress
from homing.deploy.formats.text import read_text
from homing.deploy.lens import LensModel

REQUIRED: Final = ("file", "north_m", "east_m")
OPTIONAL: Final = ("yaw_deg", "down_m", "t_s")
SOURCE: Final = "import-csv"  # poses.csv's source column: the pose came from the user's CSV


class FlightImportError(ValueError):
    """Outside data that cannot become a flight; names the file and line (and the value)."""


@dataclass(frozen=True)
class PositionRow:
    """One CSV row: an image and where it was taken (local NED metres, NED yaw)."""

    line: int           # 1-based line in the CSV, for messages
    file: str
    north_m: float
    east_m: float
    yaw_rad: float
    down_m: float
    t_s: float


# --- the CSV (pure) -------------------------------------------------------------------------


def parse_header(fields: Sequence[str], where: str) -> dict[str, int]:
    """Column name -> index. Names are stripped; required ones must be present, none twice,
    none unknown (a `yaw` or `yaw_rad` column would otherwise be silently ignored)."""
    names = [f.strip() for f in fields]
    seen: dict[str, int] = {}
    for i, name in enumerate(names):
        if not name:
            raise FlightImportError(f"{where}: column {i + 1} of the header has no name")
        if name in seen:
            raise FlightImportError(f"{where}: column {name!r} appears twice (columns "
                                    f"{seen[name] + 1} and {i + 1})")
        seen[name] = i
    unknown = [n for n in names if n not in REQUIRED + OPTIONAL]
    if unknown:
        raise FlightImportError(f"{where}: unknown column(s) {', '.join(map(repr, unknown))}; the "
                                f"columns are {','.join(REQUIRED)} and optionally "
                                f"{','.join(OPTIONAL)}")
    missing = [n for n in REQUIRED if n not in seen]
    if missing:
        raise FlightImportError(f"{where}: missing column(s) {', '.join(map(repr, missing))} "
                                f"(header: {','.join(names)})")
    return seen


def parse_row(fields: Sequence[str], columns: dict[str, int], line: int, where: str
              ) -> PositionRow:
    """One data row; `where` names the file and line in messages."""
    if len(fields) != len(columns):
        raise FlightImportError(f"{where}: expected {len(columns)} fields (as the header), got "
                                f"{len(fields)}")
    value = {name: fields[i].strip() for name, i in columns.items()}
    if not value["file"]:
        raise FlightImportError(f"{where}: file is empty")
    numbers = {name: finite_number(value[name], name, where, FlightImportError)
               for name in REQUIRED[1:] + OPTIONAL if name in value}
    return PositionRow(line=line, file=value["file"], north_m=numbers["north_m"],
                       east_m=numbers["east_m"],
                       yaw_rad=float(cv.wrap_angle(cv.rad_from_deg(numbers.get("yaw_deg", 0.0)))),
                       down_m=numbers.get("down_m", 0.0), t_s=numbers.get("t_s", float(line)))


def _records(text: str) -> Iterator[tuple[int, list[str]]]:
    """(line number, fields) of each non-blank CSV line."""
    for lineno, line in enumerate(text.splitlines(), start=1):
        if line.strip():
            yield lineno, next(csv.reader([line]))


def parse_positions(text: str, name: str) -> list[PositionRow]:
    """The whole CSV (its text; `name` for messages): rows in order, each checked; times must
    not go backwards and no image may appear twice."""
    records = _records(text.removeprefix("\ufeff"))  # a BOM from spreadsheet exports
    first = next(records, None)
    if first is None:
        raise FlightImportError(f"{name}: empty (expected a header {','.join(REQUIRED)},...)")
    columns = parse_header(first[1], f"{name} line {first[0]}")
    rows: list[PositionRow] = []
    used: dict[str, int] = {}
    for lineno, fields in records:
        where = f"{name} line {lineno}"
        row = parse_row(fields, columns, lineno, where)
        if row.file in used:
            raise FlightImportError(f"{where}: file {row.file!r} is already used by line "
                                    f"{used[row.file]}")
        if rows and row.t_s < rows[-1].t_s:
            raise FlightImportError(f"{where}: t_s {row.t_s:g} is before the previous row's "
                                    f"{rows[-1].t_s:g} (rows must be in time order)")
        used[row.file] = lineno
        rows.append(row)
    if not rows:
        raise FlightImportError(f"{name}: no rows after the header")
    return rows


# --- images ---------------------------------------------------------------------------------


def image_path(images: Path, row: PositionRow) -> Path:
    path = Path(row.file)
    return path if path.is_absolute() else images / path


def check_files(images: Path, rows: Sequence[PositionRow], name: str) -> None:
    """Every image exists (before anything is read or written)."""
    for row in rows:
        path = image_path(images, row)
        if not path.is_file():
            raise FlightImportError(f"{name} line {row.line}: image {row.file!r} not found "
                                    f"({path} is {'a folder' if path.is_dir() else 'missing'})")


def read_frame(path: Path, lens: LensModel, where: str) -> NDArray[np.uint8]:
    """The image as 8-bit gray or BGR, of the calibration's size."""
    frame = cv2.imread(str(path), cv2.IMREAD_ANYCOLOR)
    if frame is None:
        raise FlightImportError(f"{where}: {path} is not an image that OpenCV can read")
    h, w = frame.shape[:2]
    if (w, h) != (lens.image_width_px, lens.image_height_px):
        raise FlightImportError(f"{where}: {path} is {w} x {h} px but the calibration is for "
                                f"{lens.image_width_px} x {lens.image_height_px}")
    return frame


# --- the flight folder ----------------------------------------------------------------------


def write_flight_atomically(out: Path, meta: FlightMeta,
                            fill: Callable[[FlightWriter], None]) -> None:
    """FlightWriter into a temporary folder beside `out`, renamed to `out` when `fill` is
    done; removed if it fails. `out` must not exist, or be an empty folder."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FlightImportError(f"{out}: exists and is not an empty folder; choose a new one")
    if not out.parent.is_dir():
        raise FlightImportError(f"{out}: cannot write the flight: {out.parent} does not exist")
    tmp = out.parent / f".{out.name}.importing"
    if tmp.exists():
        shutil.rmtree(tmp)  # left by an import that was killed: ours, by its name
    try:
        with FlightWriter(tmp, meta) as writer:
            fill(writer)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def import_images(images: Path, positions: Path, lens: LensModel, nest_ned_m: tuple[float, float],
                  out: Path, *, progress: bool = False) -> int:
    """The image-folder source: returns the number of frames written."""
    if not images.is_dir():
        raise FlightImportError(f"{images}: no such image folder (--images)")
    text = read_text(positions, FlightImportError, "no such positions file (--positions)")
    rows = parse_positions(text, str(positions))
    check_files(images, rows, str(positions))
    meta = FlightMeta(lens=lens, nest_ned_m=nest_ned_m,
                      camera={"source": "imported images", "images": str(images.resolve())},
                      vehicle={"type": "imported", "positions": str(positions.resolve())},
                      notes=f"imported by homing-train import from {positions.name}")

    def fill(writer: FlightWriter) -> None:
        with Progress(len(rows), "homing-train import", unit="frames", enabled=progress) as bar:
            for row in rows:
                frame = read_frame(image_path(images, row), lens, f"{positions} line {row.line}")
                writer.append(frame, FlightPose(row.t_s, row.north_m, row.east_m, row.down_m,
                                                row.yaw_rad, SOURCE))
                bar.update()

    write_flight_atomically(out, meta, fill)
    return len(rows)
