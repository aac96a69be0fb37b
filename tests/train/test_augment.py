"""homing-train's augmentations: the spec parser, each alteration's predicted effect, the
augmented dataset, and a run that records what it used."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from homing.deploy import conventions as cv
from homing.deploy.dataset import PanoramaDataset
from homing.deploy.lens import LensModel
from homing.train.augment import (
    Augment,
    AugmentError,
    augment_panorama,
    augmented_dataset,
    parse_augment,
    tilt_rows,
)
from homing.train.cli import train_main

# a Kogeto-style lens: the panorama grid (201 rows from el_max to el_min) is what counts
LENS = LensModel(image_width_px=96, image_height_px=96, center_x_px=48.0, center_y_px=48.0,
                 radius_inner_px=16.0, radius_outer_px=44.0)


def test_parse_named_and_keyed_specs() -> None:
    assert parse_augment("light") == Augment(brightness=0.3, contrast=0.25, gamma=0.25)
    assert parse_augment("field").tilt == 5.0 and parse_augment("field").noise == 0.02
    assert parse_augment("tilt=3, copies=2") == Augment(tilt=3.0, copies=2)


@pytest.mark.parametrize("spec, words", [
    ("tilt", "is not key=value"), ("hue=0.1", "is not key=value"), ("noise=x", "noise='x'"),
    ("noise=0.1,noise=0.2", "noise given twice"), ("copies=1", "copies must be >= 2"),
    ("gamma=-1", "gamma must be a number >= 0"), ("tilt=20", "more than 15"),
    (" , ", "sets nothing"), ("copies=2.5", "copies='2.5'"),
])
def test_bad_specs_name_the_field(spec: str, words: str) -> None:
    with pytest.raises(AugmentError, match="--augment: .*" + words.replace("(", r"\(")):
        parse_augment(spec)


def test_tilt_moves_rows_by_the_horizon_sinusoid() -> None:
    el_deg = np.degrees(LENS.panorama_elevations_rad())
    rows_per_deg = (cv.PANO_ROWS - 1) / (el_deg[0] - el_deg[-1])
    shift = tilt_rows(LENS, 4.0, math.radians(30.0))
    az = np.degrees(LENS.panorama_azimuths_rad())
    facing = int(np.argmin(np.abs(az - 30.0)))
    across = int(np.argmin(np.abs(az - 120.0)))
    assert shift[facing] == pytest.approx(4.0 * rows_per_deg, rel=1e-4)
    assert abs(shift[across]) < 0.01 * rows_per_deg
    assert shift[int(np.argmin(np.abs(az + 150.0)))] == pytest.approx(-4.0 * rows_per_deg,
                                                                      rel=1e-4)


def test_a_tilted_copy_moves_a_horizon_edge_by_the_predicted_rows() -> None:
    pano = np.full((cv.PANO_ROWS, cv.PANO_COLS), 200, np.uint8)
    pano[100:] = 40  # sky above row 100, ground below
    aug = Augment(tilt=6.0, copies=2)
    rng = np.random.default_rng(4)
    out = augment_panorama(pano, aug, LENS, rng)
    # the same draws again give the shift the copy used
    r2 = np.random.default_rng(4)
    shift = tilt_rows(LENS, float(r2.uniform(0, 6.0)), float(r2.uniform(0, 2 * math.pi)))
    edge = (out > 120).sum(axis=0)  # rows of sky per column
    assert np.abs(edge - (100 - shift)).max() <= 1.0
    assert np.ptp(edge) > 10  # it really tilted (6 deg is ~20 rows peak to peak)


def test_photometric_draws_and_noise() -> None:
    pano = np.tile(np.linspace(20, 220, cv.PANO_COLS).astype(np.uint8), (cv.PANO_ROWS, 1))
    rng = np.random.default_rng(1)
    gain = math.exp(np.random.default_rng(1).normal(0, 0.2))
    bright = augment_panorama(pano, Augment(brightness=0.2, copies=2), LENS, rng)
    expect = np.clip(np.rint(pano / 255.0 * gain * 255.0), 0, 255)
    assert np.abs(bright.astype(int) - expect).max() <= 1
    noisy = augment_panorama(np.full_like(pano, 128), Augment(noise=0.05, copies=2), LENS,
                             np.random.default_rng(2))
    assert (noisy.astype(float) / 255).std() == pytest.approx(0.05, rel=0.03)
    a = augment_panorama(pano, parse_augment("field"), LENS, np.random.default_rng(9))
    b = augment_panorama(pano, parse_augment("field"), LENS, np.random.default_rng(9))
    assert np.array_equal(a, b)


def test_the_augmented_dataset_keeps_the_recorded_views_first() -> None:
    rng = np.random.default_rng(0)
    panos = rng.integers(0, 256, (3, cv.PANO_ROWS, cv.PANO_COLS), dtype=np.uint8)
    data = PanoramaDataset(panos, [[1, 0], [0, 2], [-1, -1]], [0.1, 0.2, 0.3], (0, 0),
                           mount_offset_rad=0.2)
    big = augmented_dataset(data, Augment(gamma=0.3, copies=3), LENS, seed=5)
    assert big.num_locations == 9 and len(big) == 3 * len(data)
    assert np.array_equal(big.panoramas[:3], data.panoramas)
    assert not np.array_equal(big.panoramas[3:6], data.panoramas)
    assert np.array_equal(big.labels.reshape(3, -1), np.tile(data.labels.ravel(), (3, 1)))
    again = augmented_dataset(data, Augment(gamma=0.3, copies=3), LENS, seed=5)
    assert np.array_equal(again.panoramas, big.panoramas)


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    from homing.sitl.cli import main as sitl_main

    out = tmp_path_factory.mktemp("aug") / "flight"
    assert sitl_main(["learning-flight", "--world", "forest", "--seed", "1", "--pattern", "grid",
                      "--grid-size", "2", "--spacing", "1", "--size", "160", "--out", str(out),
                      "--quiet"]) == 0
    return out


def test_an_augmented_run_takes_the_presets_steps_and_says_so(flight: Path, tmp_path: Path,
                                                               capsys) -> None:
    run = tmp_path / "run"
    assert train_main([str(flight), "--out", str(run), "--preset", "fast", "--epochs", "1",
                       "--augment", "tilt=4,noise=0.01,copies=2", "--quiet"]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["augment"] == Augment(tilt=4.0, noise=0.01, copies=2).to_dict()
    assert summary["epochs"] == 1.0 and summary["samples"] == 3 * 360  # as without --augment
    assert summary["locations"] == 3  # the training error is the recorded views'
    assert train_main([str(flight), "--out", str(tmp_path / "r2"), "--augment", "hue=1",
                       "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("homing-train: --augment: 'hue=1' is not key=value")
