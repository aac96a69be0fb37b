"""`homing-train import --images DIR --positions poses.csv`: the CSV parser (good rows, optional
columns, bad rows named by file and line), the image checks (missing, unreadable, wrong size),
and end to end: synthetic frames in three formats -> a flight folder that read_flight and the
training dataset load unchanged, with the calibration in meta.json."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from homing.deploy.dataset import GAZES_PER_LOCATION, PanoramaDataset
from homing.deploy.formats.calib import save_calibration
from homing.deploy.formats.learning_flight import read_flight
from homing.deploy.lens import LensModel
from homing.train.cli import train_main
from homing.train.importer import (
    SOURCE,
    FlightImportError,
    check_files,
    parse_header,
    parse_positions,
    read_frame,
)

GOOD = """file,north_m,east_m,yaw_deg,down_m
a.png,1.0,2.0,90,-1.5

b.jpg,-3.25,0,270,-1.5
c.bmp,0.0,-4,0,-2
"""


# --- the parser (pure) ----------------------------------------------------------------------


def test_good_rows_with_optional_columns() -> None:
    rows = parse_positions(GOOD, "poses.csv")
    assert [r.file for r in rows] == ["a.png", "b.jpg", "c.bmp"]
    assert [r.line for r in rows] == [2, 4, 5]                 # the blank line 3 is skipped
    assert [(r.north_m, r.east_m, r.down_m) for r in rows] == [(1.0, 2.0, -1.5),
                                                               (-3.25, 0.0, -1.5),
                                                               (0.0, -4.0, -2.0)]
    # NED yaw, clockwise from north, in degrees -> radians wrapped to (-pi, pi]
    assert [r.yaw_rad for r in rows] == pytest.approx([math.pi / 2, -math.pi / 2, 0.0])
    assert [r.t_s for r in rows] == [2.0, 4.0, 5.0]            # no t_s column: the line


def test_only_the_required_columns_in_any_order_with_spaces_and_a_bom() -> None:
    rows = parse_positions("\ufeff east_m , file ,north_m\n 2.5, x.png ,-1\n", "p.csv")
    (row,) = rows
    assert (row.file, row.north_m, row.east_m, row.yaw_rad, row.down_m) == ("x.png", -1.0, 2.5,
                                                                          0.0, 0.0)


def test_t_s_column_sets_the_times_and_must_not_go_backwards() -> None:
    rows = parse_positions("file,north_m,east_m,t_s\na.png,0,0,10.5\nb.png,1,0,11\n", "p.csv")
    assert [r.t_s for r in rows] == [10.5, 11.0]
    with pytest.raises(FlightImportError, match=r"p.csv line 3: t_s 9 is before .* 10.5"):
        parse_positions("file,north_m,east_m,t_s\na.png,0,0,10.5\nb.png,1,0,9\n", "p.csv")


@pytest.mark.parametrize(("text", "message"), [
    ("file,north_m,east_m\na.png,1,2\nb.png,x1,2\n", r"poses.csv line 3: north_m 'x1' is not a "
                                                      r"number"),
    ("file,north_m,east_m,yaw_deg\na.png,1,2,nan\n", r"poses.csv line 2: yaw_deg 'nan' is not "
                                                     r"finite"),
    ("file,north_m,east_m\na.png,1\n", r"poses.csv line 2: expected 3 fields .*got 2"),
    ("file,north_m,east_m\n,1,2\n", r"poses.csv line 2: file is empty"),
    ("file,north_m\na.png,1\n", r"poses.csv line 1: missing column\(s\) 'east_m'"),
    ("file,north_m,east_m,north_m\na.png,1,2,3\n",
     r"poses.csv line 1: column 'north_m' appears twice \(columns 2 and 4\)"),
    ("file,north_m,east_m,yaw_rad\na.png,1,2,3\n", r"poses.csv line 1: unknown column\(s\) "
                                                   r"'yaw_rad'"),
    ("file,north_m,,east_m\na.png,1,2,3\n", r"poses.csv line 1: column 3 of the header has no "
                                            r"name"),
    ("file,north_m,east_m\na.png,1,2\na.png,3,4\n",
     r"poses.csv line 3: file 'a.png' is already used by line 2"),
    ("file,north_m,east_m\n", r"poses.csv: no rows after the header"),
    ("\n\n", r"poses.csv: empty"),
])
def test_bad_csv_is_refused_with_the_line(text: str, message: str) -> None:
    with pytest.raises(FlightImportError, match=message):
        parse_positions(text, "poses.csv")


def test_header_indices() -> None:
    assert parse_header(["north_m", "file", "east_m", "down_m"], "h") == {
        "north_m": 0, "file": 1, "east_m": 2, "down_m": 3}


# --- the images -----------------------------------------------------------------------------

LENS = LensModel(image_width_px=120, image_height_px=100, center_x_px=59.5, center_y_px=49.5,
                 radius_inner_px=18.0, radius_outer_px=46.0, flip=False, yaw_offset_deg=12.0)


def frame_of(seed: int, color: bool) -> np.ndarray:
    shape = (LENS.image_height_px, LENS.image_width_px) + ((3,) if color else ())
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def test_missing_image_names_the_csv_line(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "a.png"), frame_of(0, True))
    rows = parse_positions("file,north_m,east_m\na.png,0,0\nsub/b.png,1,1\n", "poses.csv")
    with pytest.raises(FlightImportError, match=r"poses.csv line 3: image 'sub/b.png' not "
                                                r"found .*missing"):
        check_files(tmp_path, rows, "poses.csv")


def test_wrong_size_and_unreadable_images(tmp_path: Path) -> None:
    big = tmp_path / "big.png"
    cv2.imwrite(str(big), np.zeros((101, 120), np.uint8))
    with pytest.raises(FlightImportError, match=r"p.csv line 7: .*big.png is 120 x 101 px but "
                                                r"the calibration is for 120 x 100"):
        read_frame(big, LENS, "p.csv line 7")
    junk = tmp_path / "junk.png"
    junk.write_text("not an image")
    with pytest.raises(FlightImportError, match=r"p.csv line 2: .*junk.png is not an image"):
        read_frame(junk, LENS, "p.csv line 2")
    gray16 = tmp_path / "gray16.png"      # 16-bit: read as 8-bit, gray stays gray
    cv2.imwrite(str(gray16), (frame_of(1, False).astype(np.uint16) * 256))
    frame = read_frame(gray16, LENS, "x")
    assert frame.dtype == np.uint8 and frame.ndim == 2
    np.testing.assert_array_equal(frame, frame_of(1, False))


# --- end to end through homing-train import -------------------------------------------------


@pytest.fixture
def outside_data(tmp_path: Path) -> tuple[Path, Path, Path, dict[str, np.ndarray]]:
    """Frames in three formats (PNG colour, BMP gray, lossy JPEG colour), a CSV, calib.yaml."""
    images = tmp_path / "images"
    images.mkdir()
    frames = {"a.png": frame_of(1, True), "c.bmp": frame_of(3, False), "b.jpg": frame_of(2, True)}
    for name, frame in frames.items():
        assert cv2.imwrite(str(images / name), frame)
    # What the importer must store: the pixels as cv2 decodes each file (JPEG is lossy).
    decoded = {name: cv2.imread(str(images / name), cv2.IMREAD_ANYCOLOR) for name in frames}
    calib = tmp_path / "calib.yaml"
    save_calibration(LENS, calib)
    csv_path = tmp_path / "poses.csv"
    csv_path.write_text(GOOD)
    return images, csv_path, calib, decoded


def import_args(images: Path, csv_path: Path, calib: Path, out: Path) -> list[str]:
    return ["import", "--images", str(images), "--positions", str(csv_path), "--calib",
            str(calib), "--nest", "0.5,-0.5", "--out", str(out), "--quiet"]


def test_import_writes_a_flight_that_read_flight_and_the_dataset_load(
        outside_data: tuple[Path, Path, Path, dict[str, np.ndarray]], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    images, csv_path, calib, decoded = outside_data
    out = tmp_path / "flight"
    assert train_main(import_args(images, csv_path, calib, out)) == 0
    assert json.loads(capsys.readouterr().out) == {"out": str(out), "frames": 3}

    flight = read_flight(out)
    assert flight.warnings == ()
    assert flight.meta.lens == LENS                      # the calibration is in meta.json
    assert flight.meta.nest_ned_m == (0.5, -0.5)
    assert json.loads((out / "meta.json").read_text())["calibration"]["yaw_offset_deg"] == 12.0
    assert [(p.north_m, p.east_m, p.down_m, p.source) for p in flight.poses] == [
        (1.0, 2.0, -1.5, SOURCE), (-3.25, 0.0, -1.5, SOURCE), (0.0, -4.0, -2.0, SOURCE)]
    assert flight.yaws_rad() == pytest.approx([math.pi / 2, -math.pi / 2, 0.0])
    for i, name in enumerate(["a.png", "b.jpg", "c.bmp"]):
        np.testing.assert_array_equal(flight.frame(i), decoded[name])
    assert flight.frame(2).ndim == 2                     # gray stays gray

    dataset = PanoramaDataset.from_flight(flight)
    assert dataset.num_locations == 3 and len(dataset) == 3 * GAZES_PER_LOCATION
    assert dataset.mount_offset_rad == pytest.approx(math.radians(12.0))
    # Location a.png at (1, 2) sees the nest (0.5, -0.5) at bearing atan2(-2.5, -0.5) (NED);
    # its gaze is yaw 90 deg + the 12 deg mount, so roll 0's label is the angle between them.
    bearing = math.atan2(-2.5, -0.5)
    expected = math.remainder(bearing - math.radians(90 + 12), 2 * math.pi)
    label = dataset.label(0)
    assert math.atan2(label[1], label[0]) == pytest.approx(expected, abs=1e-6)


def test_import_refuses_and_leaves_nothing_behind(
        outside_data: tuple[Path, Path, Path, dict[str, np.ndarray]], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    images, csv_path, calib, _ = outside_data
    cv2.imwrite(str(images / "c.bmp"), np.zeros((50, 60), np.uint8))  # the third is too small
    out = tmp_path / "flight"
    assert train_main(import_args(images, csv_path, calib, out)) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("homing-train import: ")
    assert f"{csv_path} line 5:" in line and "60 x 50 px" in line and "120 x 100" in line
    assert not out.exists() and list(tmp_path.glob(".flight*")) == []

    (images / "b.jpg").unlink()
    assert train_main(import_args(images, csv_path, calib, out)) == 2
    assert f"{csv_path} line 4: image 'b.jpg' not found" in capsys.readouterr().err


@pytest.mark.parametrize(("change", "words"), [
    ({"--nest": "1;2"}, "--nest: expected two numbers N,E"),
    ({"--calib": "nope.yaml"}, "nope.yaml: no such calibration file"),
    ({"--positions": "nope.csv"}, "nope.csv: no such positions file"),
    ({"--images": "nope"}, "nope: no such image folder"),
])
def test_import_bad_arguments(outside_data: tuple[Path, Path, Path, dict[str, np.ndarray]],
                              tmp_path: Path, capsys: pytest.CaptureFixture[str],
                              change: dict[str, str], words: str) -> None:
    args = import_args(*outside_data[:3], tmp_path / "flight")
    for flag, value in change.items():
        args[args.index(flag) + 1] = value if flag == "--nest" else str(tmp_path / value)
    assert train_main(args) == 2
    assert words in capsys.readouterr().err
    assert not (tmp_path / "flight").exists()


def test_import_refuses_an_existing_flight(
        outside_data: tuple[Path, Path, Path, dict[str, np.ndarray]], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "flight"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert train_main(import_args(*outside_data[:3], out)) == 2
    assert "exists and is not an empty folder" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "mine"
