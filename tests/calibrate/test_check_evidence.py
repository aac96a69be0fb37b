"""`--check` needs evidence of rims at the calibration's circles (issue 19): the real Kogeto frame
and SITL donuts pass; a rim-less full-disc render (as the paper authors' published frames are),
noise and a uniform frame fail, and the CLI says which evidence is missing.

The full-disc frames are rendered by the simulator through a lens whose annulus fills the frame
(inner radius 3 px, elevations -70..85 deg) and checked against a calibration at 0.2 / 0.4 of
the frame, as bearingNet rectifies radii 200..400 px of a 1024 px image: there is scene, and no
rim, at both circles. On such frames the spoke search alone found "rims" on 45-49% of the spokes.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from homing.deploy.annulus import (
    MIN_RIM_CONTRAST,
    AnnulusNotFound,
    check_annulus,
    fit_annulus,
)
from homing.deploy.formats.calib import save_calibration
from homing.deploy.lens import LensModel
from homing.sitl.render import CameraPose, Renderer, default_lens
from homing.sitl.world import build_world

SIZE = 480
FULL_DISC = LensModel(SIZE, SIZE, (SIZE - 1) / 2, (SIZE - 1) / 2, 3.0, 0.499 * SIZE, -70.0, 85.0)
# The calibration a user would write for such frames (bearingNet's 200..400 of 1024 px).
RIMLESS_CALIB = FULL_DISC.with_changes(radius_inner_px=0.2 * SIZE, radius_outer_px=0.4 * SIZE,
                                       elevation_min_deg=-30.0, elevation_max_deg=30.0)


def circles(lens: LensModel) -> tuple[float, float, float, float]:
    return lens.center_x_px, lens.center_y_px, lens.radius_inner_px, lens.radius_outer_px


@pytest.fixture(scope="module")
def forest_pose() -> tuple[object, CameraPose]:
    world = build_world("forest", seed=1)
    return world, CameraPose(*world.nest_enu_m, 0.3)


@pytest.fixture(scope="module")
def sitl_donut(forest_pose: tuple[object, CameraPose]) -> np.ndarray:
    world, pose = forest_pose
    return Renderer(world, default_lens(SIZE)).raw(pose)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def full_disc(forest_pose: tuple[object, CameraPose]) -> np.ndarray:
    world, pose = forest_pose
    return Renderer(world, FULL_DISC).raw(pose)  # type: ignore[arg-type]


def test_real_kogeto_frame_passes(kogeto_frame_path: Path) -> None:
    frame = cv2.imread(str(kogeto_frame_path))
    fit = fit_annulus(frame)
    check = check_annulus(frame, fit.center_x_px, fit.center_y_px, fit.radius_inner_px,
                          fit.radius_outer_px)
    assert check.problems() == []
    # Measured 1.97 and 3.80: the inner rim (the camera's collar) is the weak one.
    assert check.rim_contrast_inner > 1.2 * MIN_RIM_CONTRAST
    assert check.rim_contrast_outer > 2.0 * MIN_RIM_CONTRAST


def test_real_kogeto_frame_checked_inside_its_band_fails(kogeto_frame_path: Path) -> None:
    """Circles at 20% and 80% of the real band: scene there, no rims."""
    frame = cv2.imread(str(kogeto_frame_path))
    fit = fit_annulus(frame)
    width = fit.radius_outer_px - fit.radius_inner_px
    check = check_annulus(frame, fit.center_x_px, fit.center_y_px,
                          fit.radius_inner_px + 0.2 * width, fit.radius_outer_px - 0.2 * width)
    assert any("no inner rim" in p for p in check.problems()), check.problems()


def test_sitl_donut_passes(sitl_donut: np.ndarray) -> None:
    check = check_annulus(sitl_donut, *circles(default_lens(SIZE)))
    assert check.problems() == []
    assert min(check.rim_contrast_inner, check.rim_contrast_outer) > 3 * MIN_RIM_CONTRAST
    assert check.center_offset_px < 0.5


def test_rimless_full_disc_fails_although_the_spokes_find_chance_edges(
        full_disc: np.ndarray) -> None:
    check = check_annulus(full_disc, *circles(RIMLESS_CALIB))
    problems = check.problems()
    assert any("no inner rim" in p for p in problems), problems
    assert any("no outer rim" in p for p in problems), problems
    assert max(check.rim_contrast_inner, check.rim_contrast_outer) < 1.3
    # What used to pass: the spoke search's inliers alone are at chance level, not zero.
    assert min(check.inlier_fraction_inner, check.inlier_fraction_outer) > 0.35


def test_noise_fails_and_a_uniform_frame_has_no_annulus() -> None:
    noise = np.random.default_rng(0).integers(0, 256, (SIZE, SIZE), dtype=np.uint8)
    problems = check_annulus(noise, *circles(RIMLESS_CALIB)).problems()
    assert any("no inner rim" in p for p in problems) and any("no outer rim" in p
                                                                for p in problems)
    with pytest.raises(AnnulusNotFound, match="dark or flat"):
        check_annulus(np.full((SIZE, SIZE), 120, np.uint8), *circles(RIMLESS_CALIB))


def test_a_calibration_off_the_rims_is_a_mismatch(sitl_donut: np.ndarray) -> None:
    lens = default_lens(SIZE)
    check = check_annulus(sitl_donut, lens.center_x_px + 4.0, lens.center_y_px,
                          lens.radius_inner_px, lens.radius_outer_px)
    assert any("centre is" in p and "from the calibration's" in p for p in check.problems())


def run_check(calib: Path, *frames: Path) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "homing.deploy.calibrate", "--check", str(calib),
           *map(str, frames)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)


def test_cli_check_fails_on_rimless_frames_and_passes_on_donuts(
        tmp_path: Path, full_disc: np.ndarray, sitl_donut: np.ndarray) -> None:
    rimless_yaml, donut_yaml = tmp_path / "rimless.yaml", tmp_path / "donut.yaml"
    save_calibration(RIMLESS_CALIB, rimless_yaml)
    save_calibration(default_lens(SIZE), donut_yaml)
    disc_png, donut_png, flat_png = (tmp_path / n for n in ("disc.png", "donut.png", "flat.png"))
    cv2.imwrite(str(disc_png), full_disc)
    cv2.imwrite(str(donut_png), sitl_donut)
    cv2.imwrite(str(flat_png), np.full((SIZE, SIZE), 120, np.uint8))

    done = run_check(rimless_yaml, disc_png)
    assert done.returncode == 1
    assert "Traceback" not in done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert "disc.png" in line and "no inner rim" in line and "rim contrast" in line
    assert "FAIL" in done.stdout

    flat = run_check(rimless_yaml, flat_png)
    assert flat.returncode == 1 and "dark or flat" in flat.stderr

    good = run_check(donut_yaml, donut_png)
    assert good.returncode == 0, good.stderr
    assert good.stdout.rstrip().endswith(" ok")
