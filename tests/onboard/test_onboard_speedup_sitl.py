"""Acceptance (issue 16, item 5): `homing-onboard` homes the same way against the SITL vehicle
at `--speedup 4` as at 1: the same looks and decisions, the same step directions and the same
true path, because every duration the vehicle determines is read from the link (the link clock:
settling, frame ages and capture times, telemetry ages), not from the wall.

The network is the onboard SITL tests' small trained model (conftest.small_model: an untrained
one answers chaotically to the hover's millimetres); the arrival test is off (a window longer
than the flight), so that each flight is its full number of steps. Each look waits for the
turn too (--settle-yaw): a look taken while the vehicle still turns sees it at an instant set
by the onboard process's reaction time, which no speedup-independent (or load-independent)
test can pin. Nothing is asserted on wall-clock time: the flights are bounded by their step
count and a generous timeout. The two flights are not bit-identical: the stub's seeded settle
errors and hover wobble are drawn on simulated time, and the onboard process's setpoints and
looks reach it at other simulated instants at 4x (its reaction time is wall time). Measured:
two flights at 1x differ by up to 1.8 deg per step direction; 1x against 4x by up to 5.8 deg
(three pairs), the final true positions by 2-3 cm. Hence 10 deg and 10 cm.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from onboard_sitl_support import SITL_SEED, SITL_SIZE, SITL_WORLD, full_steps_flight

from homing.deploy.formats.homing_log import read_log
from homing.sitl.process import SitlProcess
from homing.sitl.world import build_world

pytestmark = pytest.mark.slow

WORLD, SEED, SIZE = SITL_WORLD, SITL_SEED, SITL_SIZE   # small_model's calibration
ALT_M, STEP_M, STEPS = 1.89, 0.25, 6
NEST_ENU = tuple(build_world(WORLD, seed=SEED).nest_enu_m)


def fly(speedup: float, tmp: Path, model: Path) -> tuple[list[dict], dict, dict]:
    """One homing flight of STEPS steps on a fresh SITL vehicle at `speedup`: the log's step
    lines, its summary and the last true pose."""
    start = (NEST_ENU[0] - 2.0, NEST_ENU[1] - 1.5)
    with SitlProcess("--speedup", f"{speedup:g}", world=WORLD, seed=SEED, start=start,
                     camera_size=SIZE, peers=2) as sitl:
        calib = tmp / "calib.yaml"
        calib.write_bytes(sitl.calib_path.read_bytes())
        log = tmp / f"homing-x{speedup:g}.jsonl"
        result = full_steps_flight(sitl, model, calib, log, alt_m=ALT_M, step_m=STEP_M,
                                   steps=STEPS, extra=("--settle-yaw", "2"))
        last = json.loads(sitl.truth_path.read_text().splitlines()[-1])
    assert result.returncode == 3, result.stderr[-2000:]      # max_steps: all steps flown
    records = read_log(log)
    summary = next(r for r in records if r["event"] == "summary")
    return [r for r in records if r["event"] == "step"], summary, last


@pytest.fixture(scope="module")
def flights(tmp_path_factory: pytest.TempPathFactory, small_model: Path
            ) -> dict[float, tuple]:
    tmp = tmp_path_factory.mktemp("speedup")
    return {n: fly(n, tmp, small_model) for n in (1.0, 4.0)}


def test_speedup_4_homes_as_speedup_1(flights) -> None:
    (steps1, summary1, last1), (steps4, summary4, last4) = flights[1.0], flights[4.0]
    for n, steps in ((1, steps1), (4, steps4)):
        print(f"x{n}: " + " ".join(f"{math.degrees(s['command']['yaw_rad']):.1f}"
                                   for s in steps)
              + f" deg; frame ages {[round(s['frame_age_s'], 3) for s in steps]} s")
    assert summary1["outcome"] == summary4["outcome"] == "max_steps"
    assert summary1["steps"] == summary4["steps"] == STEPS
    assert [s["decision"] for s in steps1] == [s["decision"] for s in steps4]
    assert all(s["settled"] for s in steps1 + steps4)     # each look waited for the vehicle
    for a, b in zip(steps1, steps4, strict=True):   # the step directions
        turn = math.remainder(a["command"]["yaw_rad"] - b["command"]["yaw_rad"], math.tau)
        assert abs(math.degrees(turn)) < 10.0
        assert math.dist(a["step_from_ne"], b["step_from_ne"]) < 0.1
    # frames on the link clock: as fresh, in the vehicle's seconds, at 4x as at 1x
    assert max(s["frame_age_s"] for s in steps4) < 0.5
    gap = math.hypot(last1["east_m"] - last4["east_m"], last1["north_m"] - last4["north_m"])
    print(f"final true positions {gap:.3f} m apart")
    assert gap < 0.1
