"""`homing-calibrate --verify FLIGHT/`: SITL flights whose calibration is known. The flight's
own calibration passes; the same flight with a mirrored calibration, or a forward offset 30 deg
off, fails by name; a flight that cannot tell (a grid at one yaw) is inconclusive, not failed;
homing-train warns about a mirrored calibration."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from homing.deploy.calib_verify import verify
from homing.deploy.calibrate import main as calibrate_main
from homing.deploy.formats.calib import save_calibration
from homing.deploy.formats.learning_flight import read_flight
from homing.sitl.cli import main as sitl_main


def flight(root: Path, name: str, *args: str) -> Path:
    out = root / name
    assert sitl_main(["learning-flight", "--world", "forest", "--seed", "3", "--size", "160",
                      "--mount-yaw-deg", "25", "--out", str(out), "--quiet", *args]) == 0
    return out


@pytest.fixture(scope="module")
def spiral(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The spiral flown at one yaw: its directions of travel go all the way round."""
    return flight(tmp_path_factory.mktemp("verify"), "spiral", "--pattern", "spiral",
                  "--yaw", "-70")


def test_the_flights_own_calibration_passes(spiral: Path, capsys) -> None:
    assert calibrate_main(["--verify", str(spiral)]) == 0
    result = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert result["verdict"] == "ok" and result["translation_pairs"] == 99
    assert result["resultant_as_calibrated"] > 0.9 > 0.2 > result["resultant_mirrored"]
    assert abs(result["offset_error_deg"]) < 5.0


def test_a_mirrored_calibration_fails(spiral: Path, tmp_path: Path, capsys) -> None:
    lens = read_flight(spiral).meta.lens
    mirrored = tmp_path / "mirrored.yaml"
    save_calibration(lens.with_changes(flip=not lens.flip), mirrored)
    assert calibrate_main(["--verify", str(spiral), "--calib", str(mirrored)]) == 1
    captured = capsys.readouterr()
    assert json.loads(captured.out.splitlines()[-1])["verdict"] == "mirrored"
    assert captured.err.strip() == (f"homing-calibrate: {mirrored}: the motion fits the other "
                                    f"handedness: flip the calibration (--flip/--no-flip)")


def test_a_wrong_forward_offset_is_measured(spiral: Path) -> None:
    f = read_flight(spiral)
    result = verify(f, f.meta.lens.with_changes(yaw_offset_deg=55.0))
    assert result.verdict == "offset"
    assert result.offset_error_deg == pytest.approx(30.0, abs=4.0)
    assert "yaw_offset_deg should be about 2" in result.reason  # 25 +- 4


def test_turns_decide_the_handedness_without_straight_moves(tmp_path: Path) -> None:
    path_yaw = flight(tmp_path, "turning", "--pattern", "spiral", "--yaw", "path")
    f = read_flight(path_yaw)
    ok, flipped = verify(f), verify(f, f.meta.lens.with_changes(flip=not f.meta.lens.flip))
    assert ok.turn_pairs >= 90 and ok.turn_agreement == 1.0 and ok.verdict == "ok"
    assert "forward offset is not checked" in ok.reason
    assert flipped.turn_agreement == 0.0 and flipped.verdict == "mirrored"


def test_a_flight_that_cannot_tell_is_inconclusive(tmp_path: Path, capsys) -> None:
    grid = flight(tmp_path, "grid", "--pattern", "grid", "--grid-size", "2", "--spacing",
                  "0.5", "--yaw", "40")
    assert calibrate_main(["--verify", str(grid)]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out.splitlines()[-1])["verdict"] == "inconclusive"
    assert "fly a spiral, or turn" in captured.err
    assert calibrate_main(["--verify", str(grid), "--out", str(tmp_path / "c.yaml")]) == 1
    assert "--verify FLIGHT takes no frames, --out or --check" in capsys.readouterr().err
    assert calibrate_main(["--verify", str(tmp_path / "none")]) == 1
    assert "no such flight folder" in capsys.readouterr().err


def test_homing_train_warns_of_a_mirrored_calibration(spiral: Path, tmp_path: Path,
                                                      capsys) -> None:
    import shutil

    from homing.train.cli import train_main

    copy = tmp_path / "mirrored-flight"
    shutil.copytree(spiral, copy)
    meta = json.loads((copy / "meta.json").read_text())
    meta["calibration"]["flip"] = not meta["calibration"]["flip"]
    (copy / "meta.json").write_text(json.dumps(meta))
    assert train_main([str(copy), "--out", str(tmp_path / "run"), "--preset", "fast",
                       "--epochs", "0.01", "--quiet"]) == 0
    assert "calibration: the motion fits the other handedness" in capsys.readouterr().err
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["calibration_verify"]["verdict"] == "mirrored"
