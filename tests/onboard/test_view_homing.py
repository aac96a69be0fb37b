"""Homing by view (issue 16): the RIDF, the view memory file, the arrival test and the descent
near home, on panoramas of the SITL forest (seed 1) rendered at known places."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest

from homing.deploy import conventions as cv
from homing.deploy.decisions import ARRIVED, HOLD, STEP, LookHistory, decide_look
from homing.deploy.formats.cli import UsageError
from homing.deploy.formats.view_memory import (
    ViewMemory,
    ViewMemoryError,
    load_view_memory,
    save_view_memory,
)
from homing.deploy.options import METHODS, homing_method
from homing.deploy.pipeline import Look
from homing.deploy.refine import RefineConfig, ViewHoming, calibrate, decide_by_view, localise
from homing.deploy.ridf import best_turn, ridf, view_code
from homing.deploy.view_memory import best_match, nest_difference
from homing.sitl.mission import METHODS as SITL_METHODS
from homing.sitl.patterns import spiral_offsets
from homing.sitl.render import CameraPose, Renderer, default_lens
from homing.sitl.world import build_world

LENS = default_lens(480)


@pytest.fixture(scope="module")
def forest() -> tuple[Renderer, np.ndarray]:
    world = build_world("forest", 1)
    return Renderer(world, LENS), np.asarray(world.nest_enu_m, dtype=np.float64)


def render(forest: tuple[Renderer, np.ndarray], offset_ne: tuple[float, float], yaw: float
           ) -> np.ndarray:
    renderer, nest = forest
    east, north = nest + np.asarray(cv.enu_from_ned(offset_ne))
    return renderer.panorama(CameraPose(float(east), float(north), yaw))


@pytest.fixture(scope="module")
def memory(forest: tuple[Renderer, np.ndarray]) -> ViewMemory:
    """The spiral's first 32 views (out to 2 m), at northward yaw, as a learning flight has."""
    offsets = spiral_offsets()[:32]
    codes = np.stack([view_code(render(forest, tuple(o), 0.0)) for o in offsets])
    return ViewMemory(codes, offsets.astype(np.float64), np.zeros(len(offsets)), "test-hash")


# --- the RIDF and its sign convention ----------------------------------------------------------


def test_ridf_finds_the_turn_of_a_rolled_view(forest: tuple[Renderer, np.ndarray]) -> None:
    pano = render(forest, (0.0, 0.0), 0.0)
    ref = view_code(pano)
    # the same place with the gaze turned 30 degrees clockwise: turning it back (-30) matches
    turned = view_code(cv.roll_gaze(pano, 30))
    turn, diff = best_turn(ridf(turned, ref))
    assert turn[0] == pytest.approx(-30.0, abs=0.3)
    assert diff[0] < 0.05
    # a view of the same place seen with the vehicle yawed 45 deg clockwise: gaze = ref - turn
    yawed = view_code(render(forest, (0.0, 0.0), math.radians(45)))
    turn, _ = best_turn(ridf(yawed, ref))
    assert turn[0] == pytest.approx(-45.0, abs=2.0)


def test_ridf_matches_a_direct_roll_computation() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(2, 8, 360)).astype(np.float32)
    direct = [np.sqrt(np.mean((np.roll(a, -d, axis=1) - b) ** 2)) for d in range(360)]
    np.testing.assert_allclose(ridf(a, b)[0], direct, rtol=1e-4, atol=1e-5)


def test_view_code_is_blind_to_exposure(forest: tuple[Renderer, np.ndarray]) -> None:
    pano = render(forest, (1.0, 0.0), 0.0)
    dark = (pano.astype(np.float32) * 0.6).astype(np.uint8)
    assert float(best_turn(ridf(view_code(dark), view_code(pano)))[1][0]) < 0.03


# --- the memory file ------------------------------------------------------------------------------


def test_memory_file_round_trip_and_errors(memory: ViewMemory, tmp_path: Path) -> None:
    path = save_view_memory(memory, tmp_path / "memory.npz")
    back = load_view_memory(path)
    np.testing.assert_allclose(back.codes, memory.codes, atol=2e-3)   # stored as float16
    np.testing.assert_array_equal(back.offsets_ne_m, memory.offsets_ne_m)
    assert back.calibration_hash == "test-hash" and back.nest_index() == 0
    np.savez(tmp_path / "bad.npz", codes=memory.codes)
    with pytest.raises(ViewMemoryError, match="bad.npz: field 'offsets_ne_m' missing"):
        load_view_memory(tmp_path / "bad.npz")
    with pytest.raises(ViewMemoryError, match="no such view memory"):
        load_view_memory(tmp_path / "absent.npz")


# --- what the views say ---------------------------------------------------------------------------


def test_perfect_memory_points_home_from_a_metre_out(forest: tuple[Renderer, np.ndarray],
                                                     memory: ViewMemory) -> None:
    yaw = math.radians(70)
    for offset in ((1.2, 0.4), (-0.3, 1.3)):
        match = best_match(view_code(render(forest, offset, yaw)), memory)
        true_rel = cv.wrap_angle(cv.bearing_rad(offset, (0.0, 0.0)) - yaw)
        assert abs(math.degrees(cv.wrap_angle(match.relative_rad - true_rel))) < 25
        assert match.distance_m == pytest.approx(math.hypot(*offset), abs=0.5)


def test_arrival_by_view_at_the_nest_and_none_at_two_metres(
        forest: tuple[Renderer, np.ndarray], memory: ViewMemory) -> None:
    cal = calibrate(memory)
    cfg = RefineConfig()
    ratios = {}
    for d in (0.0, 0.5, 2.0):
        ratios[d] = [nest_difference(view_code(render(forest, (d * math.cos(a), d * math.sin(a)),
                                                      a + 1.0)), memory) / cal.d1
                     for a in np.radians(np.arange(0, 360, 90))]
    assert max(ratios[0.0]) <= cfg.arrive_ratio          # home at the nest, any yaw
    assert min(ratios[0.5]) > cfg.arrive_ratio            # not at half a metre
    assert min(ratios[2.0]) > cfg.near_ratio              # nor near home at 2 m
    view = ViewHoming.from_memory(memory)
    at_two = decide_by_view(view, render(forest, (2.0, 0.0), 0.0), (2.0, 0.0), 0.0, math.pi,
                            0.25)
    assert not at_two.arrived and at_two.mode == "network"
    # the adaptive step: half the best match's distance (about 2 m), at least --step-m
    assert math.dist(at_two.target_ne, (2.0, 0.0)) == pytest.approx(
        0.5 * at_two.evidence["match_distance_m"], abs=1e-3)   # evidence is rounded
    assert 0.6 < math.dist(at_two.target_ne, (2.0, 0.0)) <= 0.9


def test_a_look_near_home_localises_and_steps_to_the_nest(
        forest: tuple[Renderer, np.ndarray], memory: ViewMemory) -> None:
    view = ViewHoming.from_memory(memory)
    for offset, yaw in (((0.25, -0.15), 2.0), ((-0.2, 0.2), -1.0), ((0.05, 0.3), 0.3)):
        code = view_code(render(forest, offset, yaw))
        loc = localise(code, memory, view.anchors, view.profile)
        assert math.dist(loc.offset_ne, offset) < 0.15
        assert loc.factor == pytest.approx(1.0, abs=0.03)     # the learning flight's light
        # odometry says (5, 5); the step heads for the nest from there, the gaze turned round
        d = decide_by_view(view, render(forest, offset, yaw), (5.0, 5.0), yaw, 0.0, 0.25)
        assert d.mode == "localised" and not d.arrived and d.fix is not None
        to_nest = math.atan2(-offset[1], -offset[0])
        heading = math.atan2(d.target_ne[1] - 5.0, d.target_ne[0] - 5.0)
        assert abs(cv.wrap_angle(heading - to_nest)) < math.radians(25)
        assert math.dist(d.target_ne, (5.0, 5.0)) == pytest.approx(math.hypot(*offset),
                                                                   abs=0.15)
        assert d.yaw_rad == pytest.approx(float(cv.wrap_angle(yaw + math.pi)))
        assert math.dist(d.fix.nest_ne, (5.0 - offset[0], 5.0 - offset[1])) < 0.15


def _look(relative_rad: float, confidence: float, pano: np.ndarray) -> Look:
    return Look(relative_rad, confidence, (confidence * math.cos(relative_rad),
                                           confidence * math.sin(relative_rad)),
                0.0, 0.0, relative_rad, {}, pano)


class _Rules:
    min_confidence = 0.3
    step_m = 0.25
    arrival = None


def test_decide_look_by_view(forest: tuple[Renderer, np.ndarray], memory: ViewMemory) -> None:
    view = ViewHoming.from_memory(memory)
    home = decide_look(_look(0.5, 0.1, render(forest, (0.02, 0.0), 0.0)), 0.0, 0.0,
                       LookHistory(), _Rules(), None, view)
    assert home.decision == ARRIVED and home.view and home.view["mode"] == "arrived"
    far = render(forest, (0.0, 2.0), 0.0)
    # the network unsure 2 m out (its answer points the wrong way): the best-matching stored
    # view's home direction (west) stands in, instead of holding for ever
    unsure = decide_look(_look(math.pi / 2, 0.1, far), 0.0, 2.0, LookHistory(), _Rules(), None,
                         view)
    assert unsure.decision == STEP and unsure.view and unsure.view["mode"] == "memory"
    assert unsure.plan is not None
    assert abs(cv.wrap_angle(unsure.plan.yaw_rad + math.pi / 2)) < math.radians(25)
    broken = decide_look(_look(float("nan"), 0.9, far), 0.0, 2.0, LookHistory(), _Rules(), None,
                         view)
    assert broken.decision == HOLD and "non-finite" in (broken.refusal or "")
    step = decide_look(_look(-math.pi / 2, 0.9, far), 0.0, 2.0, LookHistory(), _Rules(), None,
                       view)
    assert step.decision == STEP and step.plan is not None
    assert step.plan.yaw_rad == pytest.approx(-math.pi / 2)
    assert step.plan.east_m < 2.0 - 0.25                    # a longer step than --step-m


# --- the options ----------------------------------------------------------------------------------


def _args(**kw: object) -> argparse.Namespace:
    base = {"method": None, "memory": None, "gazes": 1, "step_m": None, "calib": "calib.yaml"}
    return argparse.Namespace(**{**base, **kw})


def test_method_options(memory: ViewMemory, tmp_path: Path) -> None:
    assert homing_method(_args(), LENS).name == "network"
    with pytest.raises(UsageError, match="--method view needs --memory"):
        homing_method(_args(method="view"), LENS)
    with pytest.raises(UsageError, match="--method paper: one gaze"):
        homing_method(_args(method="paper", gazes=9), LENS)
    path = save_view_memory(memory, tmp_path / "m.npz")
    with pytest.raises(UsageError, match="made with calibration test-hash"):
        homing_method(_args(memory=path), LENS)
    assert SITL_METHODS == METHODS


def test_memory_command_errors_name_the_input(tmp_path: Path, capsys) -> None:
    from homing.deploy.onboard import main

    assert main(["memory", str(tmp_path / "absent"), "--out", str(tmp_path / "m.npz")]) == 2
    assert "absent: no such flight folder" in capsys.readouterr().err
    assert main(["memory", str(tmp_path), "--out", str(tmp_path / "m.npz"),
                 "--radius", "-1"]) == 2
    assert "--radius must be > 0" in capsys.readouterr().err


def test_a_coarse_grid_scales_by_its_difference_profile() -> None:
    """No view 0.7-1.3 m from the nest (a 1.5 m grid): D1 is the pairs' profile at 1 m."""
    rng = np.random.default_rng(5)
    axis = np.arange(-2, 3) * 1.5
    offsets = np.array([(n, e) for n in axis for e in axis], dtype=np.float64)
    base = rng.normal(size=(40, 360)).astype(np.float32)
    # codes that drift away from the nest's with distance (a smooth field of views)
    codes = np.stack([base + 0.3 * float(np.hypot(*o)) * rng.normal(size=(40, 360))
                      for o in offsets]).astype(np.float32)
    memory = ViewMemory(codes, offsets, np.zeros(len(offsets)), "h")
    with pytest.raises(ViewMemoryError, match="no view 0.7-1.3 m from the nest"):
        calibrate(memory)
    view = ViewHoming.from_memory(memory)
    assert view.calibration.views == 0
    assert view.calibration.d1 == pytest.approx(float(view.profile.at(np.asarray(1.0))))
    assert view.calibration.d1 > 0


def test_memory_command_on_a_coarse_grid_flight(tmp_path: Path, capsys) -> None:
    """A 1.5 m grid (the soak's small flight) has no view about 1 m out: the memory is still
    made, scaled by its difference profile."""
    import json

    from homing.deploy.onboard import main
    from homing.sitl.learning_flight import fly
    from homing.sitl.patterns import grid_offsets

    fly(build_world("landmarks", 1), tmp_path / "f", grid_offsets(4.5, 1.5), size_px=160)
    assert main(["memory", str(tmp_path / "f"), "--out", str(tmp_path / "m.npz")]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["views"] == 9 and out["d1"] > 0


def test_a_memory_without_a_view_at_the_nest_is_refused(memory: ViewMemory) -> None:
    """A flown learning flight whose recording began once the vehicle moved has no view at the
    nest: the nest ratio would have nothing to compare with, so homing by view refuses it."""
    far = ViewMemory(memory.codes[5:], memory.offsets_ne_m[5:], memory.gaze_yaw_rad[5:], "h")
    with pytest.raises(ViewMemoryError, match="view nearest the nest is 0.3. m from it"):
        ViewHoming.from_memory(far)


# --- under other light (issue 17) and perfect memory (issue 19) ----------------------------------


def _noisy(pano: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    """The panorama with noise at the view code's resolution (40 x 360, upsampled): it lowers
    the look's correlation with every stored view by one factor, as a changed light does."""
    import cv2

    noise = np.random.default_rng(seed).normal(0.0, sigma, size=(40, 360)).astype(np.float32)
    big = cv2.resize(noise, (pano.shape[1], pano.shape[0]), interpolation=cv2.INTER_NEAREST)
    return pano.astype(np.float32) + big


def test_localisation_fits_a_light_factor_on_constructed_differences() -> None:
    """Differences made from the profile at a known point, through a light factor, and with a
    uniform offset added to them all: the fit finds the point and the factor."""
    from homing.deploy.refine import DifferenceProfile, correlation, fit_position

    profile = DifferenceProfile(np.arange(1, 16) * 0.1, np.linspace(0.15, 1.1, 15))
    rng = np.random.default_rng(2)
    anchors = rng.uniform(-1.2, 1.2, size=(24, 2))
    truth = np.array([0.23, -0.11])
    clean = profile.at(np.hypot(*(anchors - truth).T))
    # a light factor 0.83 (field and evening on forest seed 1)
    lit = np.sqrt(2.0 * (1.0 - 0.83 * correlation(clean)))
    fit = fit_position(lit, anchors, profile)
    assert math.dist(fit.offset_ne, truth) < 0.03
    assert fit.factor == pytest.approx(0.83, abs=0.005)
    # a uniform offset on every difference (raises the nest's from 0.3 to 0.6 x D1)
    fit = fit_position(clean + 0.2, anchors, profile)
    assert math.dist(fit.offset_ne, truth) < 0.1
    assert fit.factor < 0.95


def test_arrival_when_a_changed_light_raises_every_difference(
        forest: tuple[Renderer, np.ndarray], memory: ViewMemory) -> None:
    """At the nest with every difference raised (the nest ratio above near_ratio, so the rule
    before issue 17 stepped on by the network for ever): near home by the light-corrected
    ratio, and home once two pairs of looks running (opposite gazes) place the nest where the
    vehicle is."""
    view = ViewHoming.from_memory(memory)
    first_pano = _noisy(render(forest, (0.03, 0.02), 0.4), 40.0, 1)
    first = decide_by_view(view, first_pano, (3.0, 4.0), 0.4, 0.0, 0.25)
    assert first.nest_ratio > view.config.near_ratio          # the absolute test fails
    assert first.evidence["light_factor"] < 0.9
    assert first.evidence["nest_ratio_light"] < view.config.arrive_ratio
    assert first.mode == "localised" and not first.arrived and first.fix is not None
    assert first.yaw_rad == pytest.approx(0.4 - math.pi)       # turned round for the pair
    assert math.dist(first.target_ne, (3.0, 4.0)) < 0.1
    second_pano = _noisy(render(forest, (0.03, 0.02), 0.4 - math.pi), 40.0, 2)
    second = decide_by_view(view, second_pano, (3.0, 4.0), 0.4 - math.pi, 0.0, 0.25,
                            last_fix=first.fix)
    # the first pair at the nest: not yet home, it looks once more (gaze turned round again)
    assert not second.arrived and second.mode == "localised"
    assert second.evidence["paired"] == 1.0 and second.fix is not None and second.fix.home
    assert second.yaw_rad == pytest.approx(float(cv.wrap_angle(0.4 - 2 * math.pi)))
    third_pano = _noisy(render(forest, (0.03, 0.02), 0.4), 40.0, 3)
    third = decide_by_view(view, third_pano, (3.0, 4.0), 0.4, 0.0, 0.25, last_fix=second.fix)
    assert third.arrived and third.mode == "arrived" and third.evidence["paired"] == 1.0
    # through decide_look: the near step settles its turned yaw, the pair is kept in history
    history = LookHistory()
    gaze = 0.4
    step = decide_look(Look(0.0, 0.1, (0.1, 0.0), gaze, gaze, gaze, {}, first_pano), 3.0, 4.0,
                       history, _Rules(), None, view)
    assert step.decision == STEP and step.plan is not None and step.plan.settle_yaw
    assert history.nest_fix is not None and history.nest_fix.gaze_yaw_rad == gaze
    gaze = 0.4 - math.pi
    again = decide_look(Look(0.0, 0.1, (0.1, 0.0), gaze, gaze, gaze, {}, second_pano), 3.0,
                        4.0, history, _Rules(), None, view)
    assert again.decision == STEP and history.nest_fix is not None and history.nest_fix.home
    gaze = 0.4
    home = decide_look(Look(0.0, 0.1, (0.1, 0.0), gaze, gaze, gaze, {}, third_pano), 3.0,
                       4.0, history, _Rules(), None, view)
    assert home.decision == ARRIVED
    assert home.arrival == "home by view: localised at the nest, twice"
    # the same look without its pair: no arrival on one look
    alone = decide_by_view(view, second_pano, (3.0, 4.0), 0.4 - math.pi, 0.0, 0.25)
    assert not alone.arrived and alone.mode == "localised"


def test_a_body_frame_shift_cancels_in_a_pair_and_a_pair_off_the_nest_is_not_home(
        memory: ViewMemory) -> None:
    """A decentred camera shifts every localised position by one vector in the body frame:
    the two looks of a pair (opposite gazes) average it out; 0.3 m out they say so."""
    from homing.deploy.refine import Localised, NestFix, ViewDecision, near_home

    view = ViewHoming.from_memory(memory)
    shift = np.array([-0.1, 0.13])           # forward, right: 0.16 m (the `field` preset's)

    def look(truth: tuple[float, float], gaze: float, last: NestFix | None = None
             ) -> ViewDecision:
        c, s = math.cos(gaze), math.sin(gaze)
        seen = np.asarray(truth) + np.array([c * shift[0] - s * shift[1],
                                             s * shift[0] + c * shift[1]])
        return near_home(view, Localised(seen, 0.01, 0.83), np.asarray(truth),
                         np.asarray(truth), gaze, 0.9, {}, last)

    one = look((0.02, 0.0), 1.0)
    assert not one.arrived and one.fix is not None     # one look: a step, gaze turned round
    assert math.dist(one.fix.nest_ne, (0.0, 0.0)) == pytest.approx(0.164, abs=0.001)
    two = look((0.02, 0.0), 1.0 - math.pi, one.fix)
    assert not two.arrived and two.evidence["paired"] == 1.0 and two.fix.home
    assert math.hypot(two.evidence["nest_offset_n_m"], two.evidence["nest_offset_e_m"]) < 0.03
    three = look((0.02, 0.0), 1.0, two.fix)      # the second pair running: home
    assert three.arrived and three.evidence["paired"] == 1.0
    # 0.3 m from the nest, the pair places the nest 0.3 m away: a step, not home
    far_one = look((0.3, 0.0), 1.0)
    far_two = look((0.3, 0.0), 1.0 - math.pi, far_one.fix)
    assert not far_two.arrived and far_two.evidence["paired"] == 1.0
    assert math.dist(far_two.target_ne, (0.0, 0.0)) < 0.03
    # the same gaze twice does not pair (the shift does not cancel)
    again = look((0.02, 0.0), 1.0, one.fix)
    assert not again.arrived and again.evidence["paired"] == 0.0
    # a pair at the nest, then one 0.3 m off (the vehicle was not there): not home
    moved = look((0.3, 0.0), 1.0, two.fix)
    assert not moved.arrived and moved.evidence["paired"] == 1.0 and not moved.fix.home
    assert not look((0.02, 0.0), 1.0 - math.pi, two.fix).arrived   # same gaze: no pair


@pytest.mark.parametrize("conditions", ["evening", "field"])
def test_no_arrival_two_metres_out_under_other_light(memory: ViewMemory,
                                                     conditions: str) -> None:
    from homing.sitl.conditions import load_conditions

    world = build_world("forest", 1)
    renderer = Renderer(world, LENS, conditions=load_conditions(conditions))
    lit = (renderer, np.asarray(world.nest_enu_m, dtype=np.float64))
    view = ViewHoming.from_memory(memory)
    last = None
    for k, (offset, gaze) in enumerate((((2.0, 0.0), 0.3), ((2.0, 0.0), 0.3 - math.pi),
                                        ((0.0, -2.0), 2.0), ((0.0, -2.0), 2.0 - math.pi))):
        d = decide_by_view(view, render(lit, offset, gaze), offset, gaze, 0.0, 0.25,
                           last_fix=last if k % 2 else None)
        assert not d.arrived and d.mode in ("network", "memory"), (offset, gaze, d.evidence)
        assert d.nest_ratio > 1.2
        last = d.fix


def test_perfect_memory_options_and_decision(forest: tuple[Renderer, np.ndarray],
                                             memory: ViewMemory, tmp_path: Path) -> None:
    from homing.deploy.formats.calib import calibration_hash
    from homing.deploy.options import PERFECT_MEMORY, view_homing

    assert PERFECT_MEMORY == "perfect-memory" and PERFECT_MEMORY in METHODS
    with pytest.raises(UsageError, match="--method perfect-memory needs --memory"):
        homing_method(_args(method="perfect-memory"), LENS)
    with pytest.raises(UsageError, match="--memory is for --method view or perfect-memory"):
        homing_method(_args(method="network", memory=tmp_path / "m.npz"), LENS)
    ours = ViewMemory(memory.codes, memory.offsets_ne_m, memory.gaze_yaw_rad,
                      calibration_hash(LENS))
    path = save_view_memory(ours, tmp_path / "m.npz")
    chosen = homing_method(_args(method="perfect-memory", memory=path), LENS)
    assert chosen.name == "perfect-memory" and chosen.view is not None
    assert chosen.view.far_by_memory and chosen.view.adaptive_step
    plain = homing_method(_args(memory=path), LENS)
    assert plain.name == "view" and plain.view is not None and not plain.view.far_by_memory
    with pytest.raises(ValueError, match="--method network does not home"):
        view_homing(memory, "network")
    # 2 m east of the nest, a confident network pointing north-east: perfect memory goes west
    far = render(forest, (0.0, 2.0), 0.0)
    d = decide_look(_look(math.pi / 4, 0.9, far), 0.0, 2.0, LookHistory(), _Rules(), None,
                    chosen.view)
    assert d.decision == STEP and d.view and d.view["mode"] == "memory" and d.plan is not None
    assert abs(cv.wrap_angle(d.plan.yaw_rad + math.pi / 2)) < math.radians(25)
    assert not d.plan.settle_yaw                  # far out: the position settles, as before
    assert math.dist((d.plan.north_m, d.plan.east_m), (0.0, 2.0)) == pytest.approx(
        0.5 * d.view["match_distance_m"], abs=1e-3)           # the adaptive step, as view's
    assert d.view["match_distance_m"] > 1.0
    # view: the network's bearing within 45 deg of the best match's; beyond, the memory veto
    vetoed = decide_look(_look(math.pi / 4, 0.9, far), 0.0, 2.0, LookHistory(), _Rules(),
                         None, plain.view)
    assert vetoed.view and vetoed.view["mode"] == "memory" and vetoed.plan is not None
    assert vetoed.plan.yaw_rad == pytest.approx(d.plan.yaw_rad)
    by_network = decide_look(_look(-math.pi / 2 + 0.5, 0.9, far), 0.0, 2.0, LookHistory(),
                             _Rules(), None, plain.view)
    assert by_network.view and by_network.view["mode"] == "network"
    assert by_network.plan is not None
    assert by_network.plan.yaw_rad == pytest.approx(-math.pi / 2 + 0.5)
    no_veto = view_homing(memory, "view", config=RefineConfig(veto_deg=None))
    trusted = decide_look(_look(math.pi / 4, 0.9, far), 0.0, 2.0, LookHistory(), _Rules(), None,
                          no_veto)
    assert trusted.view and trusted.view["mode"] == "network"


def test_the_sitl_passes_perfect_memory_its_memory(tmp_path: Path) -> None:
    from homing.sitl.mission import method_args

    memory = tmp_path / "memory.npz"
    assert method_args("perfect-memory", memory) == ["--method", "perfect-memory", "--memory",
                                                     str(memory)]
    assert method_args("paper", None) == ["--method", "paper"]
    with pytest.raises(ValueError, match="--method perfect-memory needs the learning flight"):
        method_args("perfect-memory", None)
