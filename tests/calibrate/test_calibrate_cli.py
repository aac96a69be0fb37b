"""`homing-calibrate` end to end in subprocesses: images and a video in, calib.yaml + preview out,
`--check`, and bad input (one line on stderr, exit status non-zero, no traceback)."""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from homing.deploy.formats.calib import load_calibration
from homing.deploy.lens import LensModel

LENS = LensModel(640, 480, 318.6, 244.2, 100.0, 200.0)


def calibrate(*args: str | Path, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "homing.deploy.calibrate", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory: pytest.TempPathFactory,
               donut: Callable[..., np.ndarray]) -> Path:
    folder = tmp_path_factory.mktemp("frames")
    cv2.imwrite(str(folder / "a.png"), cv2.cvtColor(donut(LENS, seed=4), cv2.COLOR_GRAY2BGR))
    writer = cv2.VideoWriter(str(folder / "clip.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10,
                             (LENS.image_width_px, LENS.image_height_px))
    assert writer.isOpened()
    for seed, options in ((5, {}), (6, {"dark": True}), (7, {"noise_sigma": 6.0})):
        writer.write(cv2.cvtColor(donut(LENS, seed=seed, **options), cv2.COLOR_GRAY2BGR))
    writer.release()
    return folder


@pytest.mark.slow
def test_calibrates_images_and_a_video_and_writes_a_preview(frames_dir: Path,
                                                           tmp_path: Path) -> None:
    out, preview = tmp_path / "calib.yaml", tmp_path / "preview.png"
    done = calibrate(frames_dir / "a.png", frames_dir / "clip.avi", "--out", out,
                     "--preview", preview, "--no-flip", "--yaw-offset-deg", "12.5",
                     "--elevation-deg", "-20", "35")
    assert done.returncode == 0, done.stderr
    lens = load_calibration(out)
    assert math.hypot(lens.center_x_px - LENS.center_x_px,
                      lens.center_y_px - LENS.center_y_px) < 1.0
    assert lens.radius_inner_px == pytest.approx(LENS.radius_inner_px, rel=0.01)
    assert lens.radius_outer_px == pytest.approx(LENS.radius_outer_px, rel=0.01)
    assert (lens.flip, lens.yaw_offset_deg) == (False, 12.5)
    assert (lens.elevation_min_deg, lens.elevation_max_deg) == (-20.0, 35.0)
    doc = yaml.safe_load(out.read_text())
    assert doc["residuals"]["frames_used"] == 3            # the image + two video frames
    assert doc["residuals"]["frames_rejected"] == 1        # the dark video frame
    assert "dark" in doc["residuals"]["rejected_frames"]["2"]
    assert doc["residuals"]["rms_outer_px"] < 0.5
    image = cv2.imread(str(preview))
    assert image is not None and image.shape[1] == 1800
    # The panorama sits at the bottom (201 rows + a label strip), the raw frame above it.
    assert image.shape[0] == 900 + 201 + 28

    check = calibrate("--check", out, frames_dir / "a.png")
    assert check.returncode == 0, check.stderr
    assert check.stdout.rstrip().endswith(" ok"), check.stdout
    fields = dict(kv.split("=") for kv in check.stdout.split(":", 1)[1].split() if "=" in kv)
    assert float(fields["center_offset_px"]) < 0.5
    assert float(fields["rms_outer_px"]) < 0.5


def one_line_failure(done: subprocess.CompletedProcess[str]) -> str:
    assert done.returncode != 0
    assert "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    return lines[0]


def test_missing_file(tmp_path: Path) -> None:
    line = one_line_failure(calibrate(tmp_path / "nope.png", "--out", tmp_path / "c.yaml"))
    assert "nope.png" in line and "no such file" in line


def test_not_an_image(tmp_path: Path) -> None:
    bogus = tmp_path / "notes.png"
    bogus.write_text("this is not an image\n")
    line = one_line_failure(calibrate(bogus, "--out", tmp_path / "c.yaml"))
    assert "notes.png" in line and "not an image" in line


def test_no_annulus_found(tmp_path: Path) -> None:
    flat = tmp_path / "flat.png"
    cv2.imwrite(str(flat), np.full((480, 640), 90, np.uint8))
    line = one_line_failure(calibrate(flat, "--out", tmp_path / "c.yaml"))
    assert "no annulus found" in line
    assert not (tmp_path / "c.yaml").exists()


def test_unwritable_output(frames_dir: Path, tmp_path: Path) -> None:
    target = tmp_path / "missing-dir" / "calib.yaml"
    line = one_line_failure(calibrate(frames_dir / "a.png", "--out", target))
    assert "missing-dir" in line and "does not exist" in line


def test_usage_errors_are_one_line(tmp_path: Path) -> None:
    line = one_line_failure(calibrate("--out", tmp_path / "c.yaml"))
    assert "FRAME" in line


# --- a known geometry (issue 19: the paper authors' full-disc frames have no rims to fit) -------


def test_known_geometry_is_written_as_given_and_previewed(frames_dir: Path, tmp_path: Path
                                                          ) -> None:
    out, preview = tmp_path / "calib.yaml", tmp_path / "preview.png"
    done = calibrate("--center", "318.6,244.2", "--radii", "100,200", "--image-size", "640,480",
                     "--no-flip", "--yaw-offset", "7.5", "--out", out, "--preview", preview,
                     frames_dir / "a.png")
    assert done.returncode == 0, done.stderr
    lens = load_calibration(out)
    assert lens == LENS.with_changes(flip=False, yaw_offset_deg=7.5)
    doc = yaml.safe_load(out.read_text())
    assert "residuals" not in doc and "known geometry" in doc["source"]
    image = cv2.imread(str(preview))
    assert image is not None and image.shape == (900 + 201 + 28, 1800, 3)


def test_known_geometry_needs_no_frame(tmp_path: Path) -> None:
    out = tmp_path / "calib.yaml"
    done = calibrate("--center", "511.5,511.5", "--radii", "200,400", "--image-size",
                     "1024,1024", "--out", out)
    assert done.returncode == 0, done.stderr
    lens = load_calibration(out)
    assert (lens.image_width_px, lens.center_x_px, lens.radius_outer_px) == (1024, 511.5, 400.0)
    assert lens.flip is True and lens.yaw_offset_deg == 0.0


@pytest.mark.parametrize(("center", "radii", "size", "flag", "words"), [
    ("320,240", "200,100", "640,480", "--radii", "0 < RIN < ROUT"),
    ("320,240", "0,100", "640,480", "--radii", "0 < RIN < ROUT"),
    ("700,240", "50,100", "640,480", "--center", "outside the 640 x 480 image"),
    ("320,-3", "50,100", "640,480", "--center", "outside"),
    ("320,240", "100,300", "640,480", "--radii", "leaves the 640 x 480 image"),
    ("320;240", "100,200", "640,480", "--center", "two numbers"),
    ("320,240", "100,nan", "640,480", "--radii", "two numbers"),
    ("320,240", "100,200", "640.5,480", "--image-size", "whole positive pixels"),
])
def test_known_geometry_refuses_bad_values_naming_the_flag(
        tmp_path: Path, center: str, radii: str, size: str, flag: str, words: str) -> None:
    out = tmp_path / "calib.yaml"
    line = one_line_failure(calibrate(f"--center={center}", f"--radii={radii}",
                                      f"--image-size={size}", "--out", out))
    assert flag in line and words in line, line
    assert not out.exists()


def test_known_geometry_refuses_frames_of_another_size_and_partial_flags(
        frames_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "calib.yaml"
    line = one_line_failure(calibrate("--center", "511.5,511.5", "--radii", "200,400",
                                      "--image-size", "1024,1024", "--out", out,
                                      frames_dir / "a.png"))
    assert "--image-size" in line and "640 x 480" in line
    line = one_line_failure(calibrate("--center", "511.5,511.5", "--out", out))
    assert "--radii" in line and "--image-size" in line
    assert not out.exists()
