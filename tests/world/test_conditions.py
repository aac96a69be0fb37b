"""Field conditions (sitl/conditions.py): presets, the parser, what each condition does to a
frame, determinism, and the --conditions options of every rendering command."""

from __future__ import annotations

import argparse
import importlib
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from homing.deploy.formats.cli import command_parser
from homing.sitl import _world_kernel as kernel
from homing.sitl.conditions import (
    PRESETS,
    Conditions,
    ConditionsError,
    SensorSpec,
    SkySpec,
    WindSpec,
    conditions_from_dict,
    load_conditions,
)
from homing.sitl.render import CameraEffects, CameraPose, Renderer, default_lens
from homing.sitl.world import World, build_world

SMALL = default_lens(256, output_rows=51, output_cols=450)


@pytest.fixture(scope="module")
def landmarks() -> World:
    return build_world("landmarks", seed=1)


def _sun_column(pano_rgb: np.ndarray, lens_cols: int) -> float:
    """Circular mean column of the saturated sky around the sun (all three channels 255)."""
    hot = np.all(pano_rgb >= 254, axis=2)
    cols = np.flatnonzero(hot.any(axis=0))
    assert cols.size, "no saturated sun region"
    ang = 2 * np.pi * cols / lens_cols
    mean = math.atan2(np.sin(ang).mean(), np.cos(ang).mean())
    return (mean % (2 * np.pi)) * lens_cols / (2 * np.pi)


# --- presets and the parser -----------------------------------------------------------------


def test_presets_load_and_clear_is_the_default() -> None:
    assert set(PRESETS) == {"clear", "overcast", "evening", "field"}
    clear = load_conditions("clear")
    assert clear == Conditions(name="clear")
    assert load_conditions("overcast").lighting.sun_glow == 0.0
    evening = load_conditions("evening")
    assert (evening.sun.azimuth_offset_deg, evening.sun.elevation_deg) == (45.0, 10.0)
    field = load_conditions("field")
    assert field.sun.azimuth_offset_deg == 30.0 and field.wind.sway_m > 0
    assert field.has_sensor_effects and field.sensor.decentre_px == (3.0, -2.0)


def test_sky_under_conditions_moves_the_sun_from_the_worlds(landmarks: World) -> None:
    sky = landmarks.sky  # azimuth 135, elevation 24
    assert load_conditions("clear").sky_for(sky) is sky
    evening = load_conditions("evening").sky_for(sky)
    assert (evening.sun_azimuth_deg, evening.sun_elevation_deg) == (180.0, 10.0)
    assert load_conditions("field").sky_for(sky).sun_azimuth_deg == 165.0
    assert load_conditions("overcast").sky_for(sky).cloud_cover == 1.0
    assert evening.seed == sky.seed  # the clouds stay the world's


def test_files_round_trip_as_json_and_toml(tmp_path: Path) -> None:
    field = load_conditions("field")
    path = tmp_path / "f.json"
    field.to_json(path)
    assert load_conditions(path) == field
    toml = tmp_path / "windy.toml"
    toml.write_text('format = "homing-conditions"\nversion = 1\nseed = 4\n'
                    '[wind]\nsway_m = 0.03\n[sensor]\nnoise_sigma = 2.5\n'
                    'decentre_px = [1, -1]\n', encoding="utf-8")
    c = load_conditions(toml)
    assert (c.name, c.seed, c.wind, c.sensor.noise_sigma) == ("windy", 4, WindSpec(sway_m=0.03),
                                                               2.5)
    assert c.sensor.decentre_px == (1.0, -1.0)


@pytest.mark.parametrize("body, message", [
    ({"sensor": {"noise_sigma": -1}}, "'sensor.noise_sigma' must be >= 0, got -1.0"),
    ({"sensor": {"jpeg_quality": 101}}, "'sensor.jpeg_quality' must be 0 (off) or 1..100"),
    ({"sensor": {"jpeg_quality": 80.5}}, "'sensor.jpeg_quality' must be an integer"),
    ({"sensor": {"decentre_px": [1]}}, "'sensor.decentre_px' must be [x, y]"),
    ({"sky": {"kind": "foggy"}}, "'sky.kind' must be one of clear, hazy, overcast"),
    ({"sun": {"elevation_deg": 95}}, "'sun.elevation_deg' must be in [-10, 90]"),
    ({"sun": {"azimuth": 10}}, "unknown key(s) sun.azimuth"),
    ({"wind": "strong"}, "'wind' must be a table/object"),
    ({"exposure": {"auto_gain": 1}}, "'exposure.auto_gain' must be true or false"),
    ({"seed": "x"}, "'seed' must be an integer"),
    ({"version": 2}, "'version' 2 is not supported"),
])
def test_parser_errors_name_the_file_and_the_field(tmp_path: Path, body: dict,
                                                   message: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"format": "homing-conditions", "version": 1, **body}))
    with pytest.raises(ConditionsError) as e:
        load_conditions(path)
    assert str(e.value).startswith(f"{path}: ") and message in str(e.value)


def test_missing_file_and_unknown_preset_say_so(tmp_path: Path) -> None:
    with pytest.raises(ConditionsError, match="no such conditions file"):
        load_conditions(tmp_path / "nope.json")
    with pytest.raises(ConditionsError, match="not a preset .*clear, overcast"):
        load_conditions("sunny")
    with pytest.raises(ConditionsError, match="'format' must be 'homing-conditions'"):
        conditions_from_dict({"version": 1}, "doc")


# --- what each condition does ------------------------------------------------------------------


def test_clear_is_todays_render_bit_for_bit(forest: World, forest_renderer: Renderer) -> None:
    clear = Renderer(forest, default_lens(1080), conditions=load_conditions("clear"),
                     scene=None)
    for east, north, yaw in ((538.0, 573.0, 0.0), (541.0, 569.0, 1.1), (498.0, 573.0, 2.0)):
        pose = CameraPose(east, north, yaw)
        assert np.array_equal(clear.raw(pose, frame_index=3, time_s=2.0),
                              forest_renderer.raw(pose))
        assert np.array_equal(clear.panorama_rgb(pose), forest_renderer.panorama_rgb(pose))
    # the scene itself is today's: the sky vector's new entries are the identity
    assert np.array_equal(clear.scene.sky[:10], forest_renderer.scene.sky[:10])
    assert np.array_equal(clear.scene.textures.macro, forest_renderer.scene.textures.macro)


def test_overcast_has_no_sun_disc(landmarks: World) -> None:
    lens = default_lens(256)
    pose = CameraPose(*landmarks.nest_enu_m, 0.0)
    clear = Renderer(landmarks, lens).panorama_rgb(pose)
    over = Renderer(landmarks, lens, conditions=load_conditions("overcast")).panorama_rgb(pose)
    sky = Renderer(landmarks, lens).layers(pose).surface == kernel.SKY
    # clear: the sun's disc and glow saturate; overcast: nothing does
    assert np.all(clear[sky] == 255, axis=1).sum() > 5
    assert not np.any(np.all(over[sky] == 255, axis=1))
    # the sky near the sun (azimuth 135, elevation 24) against the sky opposite it, same rows:
    # far brighter under a clear sky, the same under an overcast one
    el = np.degrees(lens.panorama_elevations_rad())
    az = np.degrees(lens.panorama_azimuths_rad()) % 360  # gaze north: absolute azimuth
    rows = np.abs(el - 24.0) < 4.0

    def near(img: np.ndarray, centre: float) -> float:
        cols = np.abs((az - centre + 180) % 360 - 180) < 4.0
        patch = img[rows][:, cols].astype(float).mean(axis=2)
        return float(patch[sky[rows][:, cols]].mean())

    assert near(clear, 135) - near(clear, 315) > 40
    assert abs(near(over, 135) - near(over, 315)) < 8
    # ... and the overcast sky is gray, not blue: its channels nearly agree
    spread = over[sky].astype(int).max(axis=1) - over[sky].astype(int).min(axis=1)
    assert np.median(spread) < 12
    # no direct light, no shadows: a crown's shadow on the ground (NW of the tree at +2.4 E
    # +6.6 N, away from the sun at azimuth 135, elevation 24) against the sunlit ground SE of it
    def shadow_contrast(renderer: Renderer) -> float:
        green = renderer.scene.textures.macro[..., 1].astype(float)  # [north, east], 1 m
        tree_e, tree_n = 538.0 + 2.4, 573.0 + 6.6
        shade = green[int(tree_n + 9.9), int(tree_e - 9.9)]
        lit = green[int(tree_n - 9.9), int(tree_e + 9.9)]
        return shade / lit

    over_r = Renderer(landmarks, lens, conditions=load_conditions("overcast"))
    assert shadow_contrast(Renderer(landmarks, lens)) < 0.75 * shadow_contrast(over_r)


def test_a_hazy_sky_lies_between_clear_and_overcast(landmarks: World) -> None:
    lens = default_lens(256)
    pose = CameraPose(*landmarks.nest_enu_m, 0.0)
    hazy = Conditions(name="h", sky=SkySpec(kind="hazy"))
    sky = Renderer(landmarks, lens).layers(pose).surface == kernel.SKY

    def saturation(conditions: Conditions | None) -> float:
        """Blue over red of the sky, mean (a clear sky is blue, an overcast one gray)."""
        img = Renderer(landmarks, lens, conditions=conditions).panorama_rgb(pose).astype(float)
        return float((img[..., 0] - img[..., 2])[sky].mean())

    clear, over = saturation(None), saturation(load_conditions("overcast"))
    assert over < saturation(hazy) < clear


def test_evening_moves_the_suns_column_by_45_degrees(landmarks: World) -> None:
    lens = default_lens(256, output_rows=101, output_cols=900)  # 0.4 degree columns
    landmarks = landmarks.with_changes(sky=replace(landmarks.sky, cloud_cover=0.0))
    # gaze east: column 450 looks east; the sun is at azimuth 135 (clear) / 180 (evening)
    pose = CameraPose(*landmarks.nest_enu_m, math.pi / 2)
    col_clear = _sun_column(Renderer(landmarks, lens).panorama_rgb(pose), 900)
    evening = Renderer(landmarks, lens, conditions=load_conditions("evening"))
    col_evening = _sun_column(evening.panorama_rgb(pose), 900)
    per_deg = 900 / 360
    assert col_clear == pytest.approx(450 + 45 * per_deg, abs=1.5)
    assert col_evening - col_clear == pytest.approx(45 * per_deg, abs=1.5)
    # and the sun is lower: its rows move down by 14 degrees of elevation
    el = lens.panorama_elevations_rad()
    hot = np.all(evening.panorama_rgb(pose) >= 254, axis=2)
    rows = np.flatnonzero(hot.any(axis=1))
    assert math.degrees(el[int(round(rows.mean()))]) == pytest.approx(10.0, abs=2.0)


def _with_sensor(**sensor: object) -> Conditions:
    return Conditions(name="test", seed=5, sensor=SensorSpec(**sensor))


def test_noise_is_seeded_and_has_the_given_sigma(forest: World,
                                                 forest_renderer: Renderer) -> None:
    r = Renderer(forest, default_lens(1080), conditions=_with_sensor(noise_sigma=4.0),
                 scene=forest_renderer.scene)
    pose = CameraPose(538.0, 573.0, 0.0)
    clean = forest_renderer.raw(pose).astype(np.float64)
    a = r.raw(pose, frame_index=7)
    assert np.array_equal(a, r.raw(pose, frame_index=7))       # same frame, same noise
    assert not np.array_equal(a, r.raw(pose, frame_index=8))   # the next frame differs
    mid = clean[200:880, 200:880]  # away from clipping at 0 and 255
    unclipped = (mid > 20) & (mid < 235)
    assert np.std((a[200:880, 200:880] - mid)[unclipped]) == pytest.approx(4.0, rel=0.08)


def test_vignetting_darkens_the_rim_as_predicted(forest: World,
                                                 forest_renderer: Renderer) -> None:
    r = Renderer(forest, default_lens(1080), conditions=_with_sensor(vignetting=0.4),
                 scene=forest_renderer.scene)
    lens = forest_renderer.lens
    pose = CameraPose(538.0, 573.0, 0.0)
    clean = forest_renderer.raw(pose).astype(np.float64)
    vig = r.raw(pose).astype(np.float64)
    c = int(lens.center_x_px)
    for frac in (0.5, 0.9):
        x = int(round(lens.center_x_px + frac * lens.radius_outer_px))
        expected = clean[c, x] * (1 - 0.4 * frac ** 4)
        assert vig[c, x] == pytest.approx(expected, abs=1.0)


def test_decentre_moves_the_rim_by_the_offset(forest: World,
                                              forest_renderer: Renderer) -> None:
    # (10, -6) px at 1080: the lens sits 10 px right and 6 px up of its calibrated centre
    r = Renderer(forest, default_lens(1080), conditions=_with_sensor(decentre_px=(10.0, -6.0)),
                 scene=forest_renderer.scene)
    pose = CameraPose(538.0, 573.0, 0.0)
    clean, moved = forest_renderer.raw(pose).astype(int), r.raw(pose).astype(int)
    # the whole picture shifts: moved[y - 6, x + 10] == clean[y, x] (to interpolation)
    shifted = moved[100 - 6:980 - 6, 100 + 10:980 + 10]
    assert np.mean(np.abs(shifted - clean[100:980, 100:980])) < 1.0
    assert np.mean(np.abs(moved[100:980, 100:980] - clean[100:980, 100:980])) > 8.0
    # the outer rim (dark ring at r_out) along the centre row moves right by 10 px
    lens = forest_renderer.lens
    row = int(round(lens.center_y_px))
    edge = int(round(lens.center_x_px + lens.radius_outer_px))

    def rim(img: np.ndarray, y: int) -> int:
        gray = img[y, edge - 15:edge + 25].mean(axis=1)
        return edge - 15 + int(np.argmin(gray))

    assert rim(moved, row - 6) - rim(clean, row) == 10


def test_decentre_is_scaled_with_the_frame_and_checked(forest: World) -> None:
    c = _with_sensor(decentre_px=(3.0, -2.0))
    assert c.decentre_for(540) == (1.5, -1.0)
    with pytest.raises(ConditionsError, match="sensor.decentre_px"):
        Renderer(forest, default_lens(64), conditions=_with_sensor(decentre_px=(20.0, 0.0)))


def test_wind_sways_crowns_not_trunks_and_is_a_function_of_time(
        landmarks: World) -> None:
    windy = Conditions(name="w", seed=2, wind=WindSpec(sway_m=0.3, period_s=2.0))
    r = Renderer(landmarks, SMALL, conditions=windy)
    still = Renderer(landmarks, SMALL)
    pose = CameraPose(*landmarks.nest_enu_m, 0.0)
    a, b = r.layers(pose, time_s=0.0), r.layers(pose, time_s=0.7)
    assert np.array_equal(a.bgr, r.layers(pose, time_s=0.0).bgr)   # deterministic in time
    assert np.any(a.surface != b.surface)  # the crowns' outlines moved
    # trunks stay: where neither the windy nor the still frame sees a crown, the trunks match
    s = still.layers(pose).surface
    leafy = (kernel.FOLIAGE, kernel.FOLIAGE_BACK)
    open_ = ~np.isin(b.surface, leafy) & ~np.isin(s, leafy)
    assert np.array_equal(b.surface[open_], s[open_]) and np.any(s[open_] == kernel.TRUNK)
    # sway stays within the amplitude: the offsets' range
    along, across = r._wind.offsets_m(0.7)
    assert np.all(np.abs(along) <= 0.3 + 1e-9) and np.all(np.abs(across) <= 0.075 + 1e-9)
    # the same conditions in a new renderer give the same frame (seeded, no global state)
    np.random.seed(123)  # noqa: NPY002 (the global state, disturbed on purpose)
    again = Renderer(landmarks, SMALL, conditions=windy)
    assert np.array_equal(again.layers(pose, time_s=0.7).bgr, b.bgr)


def test_field_frames_are_deterministic(landmarks: World) -> None:
    field = load_conditions("field")
    pose = CameraPose(landmarks.nest_enu_m[0] + 1.0, landmarks.nest_enu_m[1], 0.4)
    one = Renderer(landmarks, default_lens(256), conditions=field)
    np.random.seed(1)  # noqa: NPY002 (the global state, disturbed on purpose)
    a = one.raw(pose, frame_index=4, time_s=1.3, yaw_rate_rad_s=0.6)
    np.random.seed(2)  # noqa: NPY002 (the global state, disturbed on purpose)
    two = Renderer(landmarks, default_lens(256), conditions=field)
    assert np.array_equal(a, two.raw(pose, frame_index=4, time_s=1.3, yaw_rate_rad_s=0.6))
    assert not np.array_equal(a, two.raw(pose, frame_index=5, time_s=1.3,
                                         yaw_rate_rad_s=0.6))


def test_motion_blur_smears_along_the_yaw(landmarks: World) -> None:
    c = Conditions(name="b", sensor=SensorSpec(shutter_s=0.02))
    r = Renderer(landmarks, default_lens(256), conditions=c)
    pose = CameraPose(*landmarks.nest_enu_m, 0.0)
    sharp = r.raw(pose).astype(float)
    assert np.array_equal(sharp, r.raw(pose, yaw_rate_rad_s=0.0))
    blurred = r.raw(pose, yaw_rate_rad_s=5.0).astype(float)  # 5.7 degrees in 20 ms
    # less tangential detail: the difference between neighbouring pixels drops in the annulus
    def detail(img: np.ndarray) -> float:
        ring = img[6:50, 100:156]  # the top of the annulus: tangential = horizontal
        return float(np.abs(np.diff(ring, axis=1)).mean())
    assert detail(blurred) < 0.7 * detail(sharp)
    # ... but hardly any radial blur: vertical neighbours there change little
    assert np.abs(np.diff(blurred[6:50, 100:156], axis=0)).mean() > 0.6 * np.abs(
        np.diff(sharp[6:50, 100:156], axis=0)).mean()


def test_auto_gain_brings_the_mirror_to_the_target(landmarks: World) -> None:
    pose = CameraPose(*landmarks.nest_enu_m, 0.0)
    lens = default_lens(256)
    dim = landmarks.with_changes(sky=landmarks.sky.__class__(
        landmarks.sky.sun_azimuth_deg, landmarks.sky.sun_elevation_deg, 0.5,
        landmarks.sky.cloud_cover, landmarks.sky.seed))
    effects = CameraEffects(auto_gain=True, target_gray=70.0)
    yy, xx = np.mgrid[0:256, 0:256]
    r = np.hypot(xx - lens.center_x_px, yy - lens.center_y_px)
    mirror = (r >= lens.radius_inner_px) & (r <= lens.radius_outer_px)
    for world in (landmarks, dim):
        frame = Renderer(world, lens).raw(pose, effects)
        assert frame[mirror].mean() == pytest.approx(70.0, abs=3.0)


# --- command lines --------------------------------------------------------------------------

COMMANDS = {
    "render": ("homing.sitl.render_cli", ["--out", "x.png"]),
    "learning-flight": ("homing.sitl.learning_flight", ["--pattern", "grid", "--out", "f"]),
    "run": ("homing.sitl.run", []),
    "camera": ("homing.sitl.camera_follow", ["--follow", "udpin:127.0.0.1:1"]),
    "mission": ("homing.sitl.mission", ["--out", "m"]),
    "campaign": ("homing.sitl.campaign", ["--out", "c"]),
    "homing-eval": ("homing.train.eval_cli", ["run", "--out", "e"]),
}


def _parser(name: str) -> argparse.ArgumentParser:
    module, _ = COMMANDS[name]
    return command_parser(name, importlib.import_module(module), config=True)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_rendering_command_takes_conditions(name: str, tmp_path: Path) -> None:
    parser = _parser(name)
    base = COMMANDS[name][1]
    assert parser.parse_args(base).conditions == "clear"
    assert parser.parse_args([*base, "--conditions", "field"]).conditions == "field"
    f = tmp_path / "c.json"
    load_conditions("evening").to_json(f)
    assert parser.parse_args([*base, "--conditions", str(f)]).conditions == str(f.resolve())
    with pytest.raises(SystemExit):
        parser.parse_args([*base, "--conditions", "sunny"])


@pytest.mark.parametrize("name", ["mission", "campaign"])
def test_mission_and_campaign_take_learning_and_homing_conditions_apart(name: str) -> None:
    from homing.sitl.mission import conditions_pair

    parser = _parser(name)
    base = COMMANDS[name][1]
    assert conditions_pair(parser.parse_args(base)) == ("clear", "clear")
    args = parser.parse_args([*base, "--homing-conditions", "field"])
    assert conditions_pair(args) == ("clear", "field")
    args = parser.parse_args([*base, "--conditions", "overcast", "--learning-conditions",
                              "evening"])
    assert conditions_pair(args) == ("evening", "overcast")


def test_campaign_config_passes_the_homing_conditions_to_its_runs(tmp_path: Path) -> None:
    from homing.sitl.campaign import CampaignConfig

    cfg = CampaignConfig(out=tmp_path, learning_conditions="clear", homing_conditions="field")
    mission = cfg.mission(tmp_path / "run")
    assert (mission.learning_conditions, mission.homing_conditions) == ("clear", "field")


def test_render_command_writes_a_field_frame(tmp_path: Path) -> None:
    from homing.sitl import render_cli

    parser = _parser("render")
    out = tmp_path / "f.png"
    args = parser.parse_args(["--world", "landmarks", "--size", "128", "--conditions", "field",
                              "--at", "538,569", "--out", str(out)])
    assert render_cli.run(args) == 0 and out.exists()


# --- the camera's attitude ------------------------------------------------------------------


def test_a_tilted_camera_moves_the_horizon_by_the_predicted_amount(landmarks: World) -> None:
    from homing.deploy.unwarp import Unwarper, to_gray  # the onboard unwarp (level calib)

    lens = default_lens(540)
    r = Renderer(landmarks, lens)
    unwarp = Unwarper(lens)
    yaw = math.pi / 2  # gaze east
    step_deg = (lens.elevation_max_deg - lens.elevation_min_deg) / (lens.output_rows - 1)
    rel_az = lens.panorama_azimuths_rad()
    level = unwarp(to_gray(r.raw(CameraPose(*landmarks.nest_enu_m, yaw)))).astype(float)
    pitch, roll = 4.0, 3.0
    tilted = unwarp(to_gray(r.raw(CameraPose(*landmarks.nest_enu_m, yaw,
                                             roll_rad=math.radians(roll),
                                             pitch_rad=math.radians(pitch))))).astype(float)
    band = slice(50, 151)  # +15..-15 degrees around the horizon

    def shift_rows(col: int) -> int:
        """How many rows the column's content around the horizon moved down (best match)."""
        ref = level[band, col]
        costs = [np.abs(tilted[band.start + k:band.stop + k, col] - ref).mean()
                 for k in range(-30, 31)]
        return int(np.argmin(costs)) - 30

    cols = np.arange(0, lens.output_cols, 25)
    measured_deg = np.array([-shift_rows(int(c)) * step_deg for c in cols])
    # nose up: the horizon ahead drops by the pitch; right wing down: on the right it rises
    predicted_deg = -pitch * np.cos(rel_az[cols]) + roll * np.sin(rel_az[cols])
    err = np.abs(measured_deg - predicted_deg)
    assert np.median(err) <= 0.35 and np.quantile(err, 0.9) <= 0.7
    for col, want in ((900, -pitch), (0, pitch), (1350, roll), (450, -roll)):
        i = int(np.argmin(np.abs(cols - col)))
        assert measured_deg[i] == pytest.approx(want, abs=0.7)


def test_a_level_pose_takes_the_level_path(landmarks: World) -> None:
    r = Renderer(landmarks, default_lens(256))
    pose = CameraPose(*landmarks.nest_enu_m, 0.3)
    assert np.array_equal(r.raw(pose), r.raw(CameraPose(*landmarks.nest_enu_m, 0.3, 1.89,
                                                        0.0, 0.0)))
    assert not r._raw_tilted  # no tilted maps were built


def test_learning_flight_renders_and_records_its_conditions(tmp_path: Path) -> None:
    from homing.deploy.formats.learning_flight import read_flight
    from homing.sitl import learning_flight

    parser = _parser("learning-flight")
    frames = {}
    for name in ("clear", "field"):
        out = tmp_path / name
        args = parser.parse_args(["--world", "landmarks", "--pattern", "grid", "--grid-size",
                                  "1", "--size", "96", "--out", str(out), "--quiet",
                                  "--conditions", name])
        assert learning_flight.run(args) == 0
        flight = read_flight(out)
        frames[name] = flight.frame(0)
        recorded = flight.meta.camera.get("conditions")
        assert (recorded is None) if name == "clear" else (
            conditions_from_dict(recorded) == load_conditions("field"))
    assert np.abs(frames["clear"].astype(int) - frames["field"].astype(int)).mean() > 3


def test_eval_views_render_under_the_conditions_and_key_the_cache_by_them(
        landmarks: World) -> None:
    from homing.train.eval_views import view_renderer, views_cache_key

    lens = default_lens(128, output_rows=51, output_cols=450)
    origin = landmarks.nest_enu_m
    clear = view_renderer(landmarks, lens, origin, "panorama", 1.89)(0.0, 0.0)
    evening = view_renderer(landmarks, lens, origin, "panorama", 1.89, "evening")(0.0, 0.0)
    assert clear.shape == evening.shape and np.abs(clear.astype(int) - evening).mean() > 2
    pos = np.zeros((1, 2))
    key = views_cache_key(landmarks, lens, origin, 1.89, "panorama", pos)
    assert key == views_cache_key(landmarks, lens, origin, 1.89, "panorama", pos, "clear")
    assert key != views_cache_key(landmarks, lens, origin, 1.89, "panorama", pos, "evening")


@pytest.mark.parametrize("roll_deg, pitch_deg", [(3.0, -4.0), (-9.0, 8.0)])
def test_tilted_maps_match_the_exact_rotation(landmarks: World, roll_deg: float,
                                              pitch_deg: float) -> None:
    """The remap's shifts come from a coarse grid, upsampled: against every mirror pixel's
    ray turned exactly, within a small fraction of a panorama column or row."""
    from homing.deploy.conventions import level_from_camera

    lens = default_lens(540).with_changes(yaw_offset_deg=20.0)
    r = Renderer(landmarks, lens)
    pose = CameraPose(*landmarks.nest_enu_m, 0.0, roll_rad=math.radians(roll_deg),
                      pitch_rad=math.radians(pitch_deg))
    maps = r._tilted_maps(pose)
    mount = math.radians(20.0)
    map_x, map_y = maps.maps_for(pose.roll_rad, pose.pitch_rad, mount)
    yy, xx = np.mgrid[0:540, 0:540].astype(np.float64)
    az, el = lens.ray_from_pixel(xx, yy)
    inside = np.isfinite(el)
    a, e = az[inside], el[inside]
    turn = level_from_camera(pose.roll_rad, pose.pitch_rad, mount)
    d = turn @ np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), -np.sin(e)])
    cols = maps.pano_shape[1]
    el_max = math.atan(maps.rays.tan_el[0])
    row_step = el_max - math.atan(maps.rays.tan_el[1])
    u = np.mod((np.arctan2(d[1], d[0]) - maps.rays.rel_az[0]) / (2 * math.pi / cols), cols)
    v = (el_max - np.arcsin(-d[2])) / row_step
    du = np.abs(map_x[inside] - u)
    du = np.minimum(du, cols - du)
    dv = np.abs(map_y[inside] - v)
    assert np.median(du) < 0.05 and np.quantile(du, 0.999) < 0.3 and du.max() < 0.6
    assert np.median(dv) < 0.05 and dv.max() < 0.2
    # and the lens background (inner disc, housing) stays where the level frame has it
    assert np.array_equal(map_x[~inside], maps.base_x[~inside])
