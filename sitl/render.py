"""Rendering a world through the Kogeto-style lens: panoramas and raw donut frames.

    renderer = Renderer(world, lens)       # builds the scene caches once
    renderer.panorama(pose)                # uint8 (lens.output_rows, lens.output_cols) gray
    renderer.panorama_rgb(pose)            # uint8 (rows, cols, 3) BGR
    renderer.raw(pose)                     # uint8 (image_height, image_width, 3) BGR donut
    renderer.layers(pose)                  # BGR + depth (m) + surface kind, for tests/analysis

The camera is level (the paper's views at hover). Panorama column j looks along the absolute
NED azimuth gaze + lens.panorama_azimuths_rad()[j], where gaze =
conventions.gaze_yaw_rad(pose.yaw_rad, radians(lens.yaw_offset_deg)); row i looks at
lens.panorama_elevations_rad()[i]. A raw frame is an oversampled panorama remapped through
the lens (`LensModel.ray_from_pixel`), with the camera's own reflection inside the inner rim
and the housing outside the outer rim, so the onboard unwarp is tested against its inverse.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import lru_cache
from typing import Final

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy.conventions import PANO_COLS, PANO_ROWS, gaze_yaw_rad, level_from_camera
from homing.deploy.lens import LensError, LensModel
from homing.sitl import _world_kernel as kernel
from homing.sitl.conditions import Conditions, ConditionsError, Lighting, WindSpec
from homing.sitl.textures import SceneTextures, build_textures
from homing.sitl.world import World

DEFAULT_HEIGHT_M: Final = 1.89  # the paper's camera height above the terrain
SURFACE_NAMES: Final = {kernel.SKY: "sky", kernel.GROUND: "ground", kernel.TRUNK: "trunk",
                        kernel.FOLIAGE: "foliage", kernel.FOLIAGE_BACK: "foliage (inside)"}
GRID_CELL_M: Final = 4.0
# A tilted raw frame is sampled from a panorama this much taller than the lens's range at
# both ends: tilts up to it are exact; beyond, the outermost rows repeat.
TILT_MARGIN_DEG: Final = 15.0
TILT_STEP_DEG: Final = 5.0
SKY_AZIMUTHS: Final = 4096  # the sky is a lookup over this many absolute azimuths
# Colours (display RGB, 0..1) of bark and foliage per species: broadleaf, conifer, bush.
_BARK_RGB: Final = ((0.34, 0.29, 0.23), (0.30, 0.21, 0.15), (0.30, 0.25, 0.18))
_LEAF_RGB: Final = ((0.20, 0.34, 0.09), (0.08, 0.19, 0.10), (0.22, 0.33, 0.12))
_HOLES: Final = (0.30, 0.14, 0.22)  # fraction of a crown's surface that is a gap


def default_lens(size_px: int = 1080, output_rows: int = PANO_ROWS,
                 output_cols: int = PANO_COLS) -> LensModel:
    """A Kogeto-Dot-like lens on a square sensor: outer rim at 0.49 of the frame, inner/outer
    radius ratio 0.47 (the range seen in the wild is 0.45-0.53), linear profile, +-30 deg."""
    centre = (size_px - 1) / 2.0
    r_out = 0.49 * size_px
    return LensModel(size_px, size_px, centre, centre, 0.47 * r_out, r_out,
                     output_rows=output_rows, output_cols=output_cols)


@dataclass(frozen=True)
class CameraPose:
    """Where the camera is: world ENU metres, NED yaw of the vehicle (0 north, clockwise +),
    and the vehicle's roll (right wing down +) and pitch (nose up +), which only raw() follows
    (panoramas are the level view)."""

    east_m: float
    north_m: float
    yaw_rad: float
    height_above_terrain_m: float = DEFAULT_HEIGHT_M
    roll_rad: float = 0.0
    pitch_rad: float = 0.0


@dataclass(frozen=True)
class PanoramaLayers:
    bgr: NDArray[np.uint8]          # (rows, cols, 3)
    depth_m: NDArray[np.float32]    # horizontal distance to what each pixel sees; inf = sky
    surface: NDArray[np.uint8]      # SKY=0, GROUND=1, TRUNK=2, FOLIAGE=3, FOLIAGE_BACK=4


@dataclass(frozen=True)
class CameraEffects:
    """Optional degradations of raw frames for robustness experiments (all off by default).

    noise_sigma: Gaussian sensor noise, gray levels (std); vignetting: fraction of light lost
    at the outer rim (cos^4-like falloff from the centre); exposure: gain on the whole frame;
    flare: strength of a glare blob at the sun and a ghost mirrored through the centre;
    auto_gain: scale the frame so that the mirror's mean gray is target_gray (within
    1/max_gain..max_gain), as a camera's auto-exposure; jpeg_quality: one JPEG round trip
    (0 = none). Applied in a camera's order: optics, gain, noise, quantisation, compression.
    """

    noise_sigma: float = 0.0
    vignetting: float = 0.0
    exposure: float = 1.0
    flare: float = 0.0
    seed: int = 0
    auto_gain: bool = False
    target_gray: float = 60.0
    max_gain: float = 4.0
    jpeg_quality: int = 0

    def __post_init__(self) -> None:
        if self.noise_sigma < 0 or not 0 <= self.vignetting < 1 or self.exposure <= 0 \
                or self.flare < 0 or not 0 <= self.jpeg_quality <= 100 or self.max_gain < 1:
            raise ValueError(f"CameraEffects out of range: {self}")

    @property
    def is_identity(self) -> bool:
        return (self.noise_sigma == 0 and self.vignetting == 0 and self.exposure == 1
                and self.flare == 0 and not self.auto_gain and self.jpeg_quality == 0)

    @classmethod
    def of(cls, conditions: Conditions) -> CameraEffects:
        """The sensor part of `conditions` (exposure.gain is in the scene's light already)."""
        s, e = conditions.sensor, conditions.exposure
        return cls(noise_sigma=s.noise_sigma, vignetting=s.vignetting, seed=conditions.seed,
                   auto_gain=e.auto_gain, target_gray=e.target_gray, max_gain=e.max_gain,
                   jpeg_quality=s.jpeg_quality)


@lru_cache(maxsize=8)
def _radius_map(h: int, w: int, cx: float, cy: float, r_out: float) -> NDArray[np.float32]:
    """Each pixel's distance from the lens centre over the outer radius (read-only)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r = np.hypot(xx - np.float32(cx), yy - np.float32(cy)) / np.float32(r_out)
    r.flags.writeable = False
    return r


@lru_cache(maxsize=8)
def _gain_map(h: int, w: int, cx: float, cy: float, r_out: float, exposure: float,
              vignetting: float) -> NDArray[np.float32]:
    """(h, w) exposure times the vignetting falloff (read-only)."""
    r = _radius_map(h, w, cx, cy, r_out)
    g = np.float32(exposure) * (1.0 - np.float32(vignetting) * np.clip(r, 0, 1.2) ** 4)
    g = np.ascontiguousarray(g, dtype=np.float32)
    g.flags.writeable = False
    return g


NOISE_BANK_PAD: Final = 64  # a frame's noise is a window of a bank this much larger


@lru_cache(maxsize=4)
def _noise_bank(h: int, w3: int, seed: int) -> NDArray[np.float32]:
    """Unit Gaussian noise, (h + pad, w3 + pad), drawn once per (size, seed): each frame reads
    a window at a seeded offset (cheap, unlike ~4 M fresh normals a frame; within a frame the
    noise is independent per pixel and channel)."""
    rng = np.random.default_rng([seed, 0x0153])
    bank = rng.standard_normal((h + NOISE_BANK_PAD, w3 + NOISE_BANK_PAD), dtype=np.float32)
    bank.flags.writeable = False
    return bank


def apply_effects(frame: NDArray[np.uint8], lens: LensModel, effects: CameraEffects,
                  frame_index: int, sun_px: tuple[float, float] | None
                  ) -> NDArray[np.uint8]:
    """The frame with `effects`; deterministic in (effects.seed, frame_index)."""
    h, w = frame.shape[:2]
    geometry = (h, w, float(lens.center_x_px), float(lens.center_y_px),
                float(lens.radius_outer_px))
    gain = _gain_map(*geometry, float(effects.exposure), float(effects.vignetting))
    flare = np.zeros((0, 0, 3), np.float32)
    if effects.flare > 0 and sun_px is not None:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        sx, sy = sun_px
        gx, gy = 2 * lens.center_x_px - sx, 2 * lens.center_y_px - sy  # the ghost
        scale = 0.06 * lens.radius_outer_px
        glow = np.exp(-((xx - sx) ** 2 + (yy - sy) ** 2) / (2 * scale**2))
        ghost = 0.35 * np.exp(-((xx - gx) ** 2 + (yy - gy) ** 2) / (2 * (1.8 * scale) ** 2))
        flare = np.ascontiguousarray((effects.flare * 255.0 * (glow + ghost))[..., None]
                                     * np.float32([0.85, 0.95, 1.0]), dtype=np.float32)
    gain_k = 1.0
    if effects.auto_gain:
        # the mirror's mean on every 4th pixel: the annulus, not the housing or the reflection
        r = _radius_map(*geometry)[::4, ::4]
        mirror = (r >= lens.radius_inner_px / lens.radius_outer_px) & (r <= 1.0)
        sample = frame[::4, ::4].astype(np.float32) * gain[::4, ::4, None]
        if flare.size:
            sample += flare[::4, ::4]
        mean = float(sample[mirror].mean()) if mirror.any() else effects.target_gray
        gain_k = min(max(effects.target_gray / max(mean, 1e-3), 1.0 / effects.max_gain),
                     effects.max_gain)
    noise = np.zeros((0, 0), np.float32)
    if effects.noise_sigma > 0:
        bank = _noise_bank(h, 3 * w, effects.seed)
        dy, dx = np.random.default_rng([effects.seed, frame_index]).integers(
            0, NOISE_BANK_PAD + 1, 2)
        noise = bank[dy:dy + h, dx:dx + 3 * w]
    out = np.empty_like(frame)
    kernel.sensor_pass(np.ascontiguousarray(frame), gain, flare, float(gain_k), noise,
                       float(effects.noise_sigma), out)
    if effects.jpeg_quality > 0:
        ok, data = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, effects.jpeg_quality])
        out = cv2.imdecode(data, cv2.IMREAD_COLOR)
    return out


def motion_blur(pano: NDArray[np.uint8], columns: float) -> NDArray[np.uint8]:
    """A panorama smeared over `columns` columns (a yaw during the exposure), wrapping at
    360 degrees."""
    k = int(round(abs(columns)))
    if k < 2:
        return pano
    pad = k // 2 + 1
    wide = np.concatenate([pano[:, -pad:], pano, pano[:, :pad]], axis=1)
    return cv2.blur(wide, (k, 1), borderType=cv2.BORDER_REPLICATE)[:, pad:-pad]


# --- the scene: primitives, grid, textures ---------------------------------------------------


def _hash01(seed: NDArray, salt: int) -> NDArray[np.float64]:
    """SplitMix64 of (seed, salt) -> uniform [0, 1): per-tree shape numbers without an RNG."""
    with np.errstate(over="ignore"):
        z = seed.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(salt * 7919 + 1)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) / float(1 << 53)


@dataclass(frozen=True)
class Scene:
    """Everything the kernel reads, built once per world."""

    prims: NDArray[np.float64]     # (P, kernel.P_COLUMNS), see kernel.P_*
    prim_rgb: NDArray[np.float64]  # (P, 3)
    cell_start: NDArray[np.int64]
    cell_items: NDArray[np.int64]
    grid: NDArray[np.float64]      # origin_e, origin_n, cell_m, nx, ny
    textures: SceneTextures
    sky: NDArray[np.float64]       # kernel.S_* vector


def tree_primitives(world: World) -> tuple[NDArray, NDArray]:
    """Trunks (cylinders), crown lobes (spheroids) and conifer crowns (cones) of all trees."""
    trees = world.trees
    if not trees:
        return np.zeros((0, kernel.P_COLUMNS)), np.zeros((0, 3))
    species_index = {"broadleaf": 0, "conifer": 1, "bush": 2}
    e = np.array([t.east_m for t in trees])
    n = np.array([t.north_m for t in trees])
    sp = np.array([species_index[t.species] for t in trees])
    h = np.array([t.height_m for t in trees])
    tr = np.array([t.trunk_radius_m for t in trees])
    cr = np.array([t.crown_radius_m for t in trees])
    cb = np.array([t.crown_base_m for t in trees])
    tint = np.array([t.tint for t in trees])
    seed = np.array([t.shape_seed for t in trees], dtype=np.int64)
    heading = np.radians([t.heading_deg for t in trees])
    z0 = np.asarray(world.terrain_height_m(e, n), dtype=np.float64).reshape(-1)
    blocks: list[tuple[NDArray, NDArray]] = []

    def add(mask: NDArray, kind: int, pe: NDArray, pn: NDArray, zlo: NDArray, zhi: NDArray,
            rad: NDArray, holes: NDArray, rgb: NDArray, salt: int, detail: bool = False
            ) -> None:
        if not mask.any():
            return
        p = np.zeros((int(mask.sum()), kernel.P_COLUMNS))
        p[:, kernel.P_DETAIL] = float(detail)
        p[:, kernel.P_COS], p[:, kernel.P_SIN] = np.cos(heading[mask]), np.sin(heading[mask])
        p[:, kernel.P_TYPE] = kind
        p[:, kernel.P_E], p[:, kernel.P_N] = pe[mask], pn[mask]
        p[:, kernel.P_ZLO], p[:, kernel.P_ZHI] = zlo[mask], zhi[mask]
        p[:, kernel.P_RADIUS] = rad[mask]
        p[:, kernel.P_HOLES] = holes[mask]
        p[:, kernel.P_NOISE] = 32.0 * _hash01(seed[mask], salt)
        blocks.append((p, rgb[mask]))

    bark = np.array(_BARK_RGB)[sp] * (1.0 + 0.12 * tint)[:, None]
    leaf = np.array(_LEAF_RGB)[sp] * (1.0 + np.stack([0.25 * tint, 0.12 * tint, -0.1 * tint], 1))
    holes = np.array(_HOLES)[sp]
    no_holes = np.zeros_like(holes)
    has_crown = cr > 0
    # Trunks reach into the crown (to the top for bare trunks) and sink 0.3 m into the soil
    # so that they never float on a slope.
    trunk_top = np.select([~has_crown, sp == 0, sp == 1], [h, cb + 0.55 * (h - cb), 0.9 * h], h)
    add(tr > 0, kernel.CYLINDER, e, n, z0 - 0.3, z0 + trunk_top, tr, no_holes, bark, 1)
    # Conifers: a cone and a narrower upper tier for a layered silhouette.
    conifer = has_crown & (sp == 1)
    add(conifer, kernel.CONE, e, n, z0 + cb, z0 + h, cr, holes, leaf, 2)
    add(conifer, kernel.CONE, e, n, z0 + cb + 0.45 * (h - cb), z0 + h, 0.7 * cr, holes,
        leaf * 1.08, 3, detail=True)
    # Broadleaf trees and bushes: a main spheroid and three lobes placed by shape_seed.
    round_crown = has_crown & (sp != 1)
    zc = z0 + 0.5 * (cb + h)
    b = 0.5 * (h - cb)
    add(round_crown, kernel.SPHEROID, e, n, zc - b, zc + b, cr, holes, leaf, 4)
    for lobe in range(3):
        # lobe bearing (clockwise from north) in the tree's frame, turned with its heading
        ang = 2.0 * math.pi * (_hash01(seed, 10 + lobe) + lobe / 3.0) - heading
        dist = cr * (0.35 + 0.25 * _hash01(seed, 20 + lobe))
        rad = cr * (0.5 + 0.2 * _hash01(seed, 30 + lobe))
        dz = b * (0.5 * _hash01(seed, 40 + lobe) - 0.15)
        bl = b * (0.55 + 0.2 * _hash01(seed, 50 + lobe))
        shade = 0.9 + 0.2 * _hash01(seed, 60 + lobe)
        # a lobe hangs at most 15% of the crown's depth below the crown (bushes: the soil)
        floor = np.where(sp == 2, z0 - 0.2, z0 + cb - 0.15 * (h - cb))
        add(round_crown, kernel.SPHEROID, e + dist * np.sin(ang), n + dist * np.cos(ang),
            np.maximum(zc + dz - bl, floor), np.minimum(zc + dz + bl, z0 + h), rad, holes,
            leaf * shade[:, None], 70 + lobe, detail=True)
    prims = np.concatenate([p for p, _ in blocks])
    rgb = np.concatenate([c for _, c in blocks])
    return prims, rgb


def primitive_grid(prims: NDArray, cell_m: float = GRID_CELL_M
                   ) -> tuple[NDArray, NDArray, NDArray]:
    """Uniform grid over the primitives' footprints: CSR (cell_start, cell_items) + params."""
    if prims.shape[0] == 0:
        return np.zeros(2, np.int64), np.zeros(0, np.int64), np.array([0, 0, cell_m, 1, 1.0])
    e, n, r = prims[:, kernel.P_E], prims[:, kernel.P_N], prims[:, kernel.P_RADIUS]
    origin_e = math.floor(float((e - r).min())) - cell_m
    origin_n = math.floor(float((n - r).min())) - cell_m
    nx = int(math.ceil((float((e + r).max()) - origin_e) / cell_m)) + 1
    ny = int(math.ceil((float((n + r).max()) - origin_n) / cell_m)) + 1
    ix0 = np.floor((e - r - origin_e) / cell_m).astype(np.int64)
    ix1 = np.floor((e + r - origin_e) / cell_m).astype(np.int64)
    iy0 = np.floor((n - r - origin_n) / cell_m).astype(np.int64)
    iy1 = np.floor((n + r - origin_n) / cell_m).astype(np.int64)
    wx, wy = ix1 - ix0 + 1, iy1 - iy0 + 1
    counts = wx * wy
    owner = np.repeat(np.arange(prims.shape[0]), counts)
    local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    cx = ix0[owner] + local % wx[owner]
    cy = iy0[owner] + local // wx[owner]
    cell = cy * nx + cx
    order = np.argsort(cell, kind="stable")
    items = owner[order].astype(np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    np.cumsum(np.bincount(cell, minlength=nx * ny), out=start[1:])
    return start, items, np.array([origin_e, origin_n, cell_m, nx, ny], dtype=np.float64)


def sky_vector(world: World, lighting: Lighting | None = None) -> NDArray[np.float64]:
    s = world.sky
    light = lighting if lighting is not None else Lighting()
    az, el = math.radians(s.sun_azimuth_deg), math.radians(s.sun_elevation_deg)
    v = np.zeros(kernel.S_LENGTH)
    v[kernel.S_SUN_E] = math.sin(az) * math.cos(el)
    v[kernel.S_SUN_N] = math.cos(az) * math.cos(el)
    v[kernel.S_SUN_U] = math.sin(el)
    v[kernel.S_SUN_AZ], v[kernel.S_SUN_EL] = az, el
    v[kernel.S_EXPOSURE] = s.exposure
    v[kernel.S_COVER] = s.cloud_cover
    v[kernel.S_HAZE_M] = light.haze_m
    v[kernel.S_CLOUD_H_M] = 1500.0
    v[kernel.S_CLOUD_TILE_M] = 9000.0
    v[kernel.S_DIRECT], v[kernel.S_AMBIENT] = light.direct, light.ambient
    v[kernel.S_GLOW], v[kernel.S_GRAY] = light.sun_glow, light.sky_gray
    return v


def _spatial_order(prims: NDArray, cell_m: float = 16.0) -> NDArray[np.int64]:
    """Primitives sorted along a Z-order curve of 16 m blocks: neighbours in the world are
    neighbours in memory, so a column's walk stays in cache."""
    if prims.shape[0] == 0:
        return np.zeros(0, np.int64)
    ix = np.floor((prims[:, kernel.P_E] - prims[:, kernel.P_E].min()) / cell_m).astype(np.uint64)
    iy = np.floor((prims[:, kernel.P_N] - prims[:, kernel.P_N].min()) / cell_m).astype(np.uint64)
    code = np.zeros(prims.shape[0], np.uint64)
    for bit in range(16):
        code |= ((ix >> np.uint64(bit)) & np.uint64(1)) << np.uint64(2 * bit)
        code |= ((iy >> np.uint64(bit)) & np.uint64(1)) << np.uint64(2 * bit + 1)
    return np.argsort(code, kind="stable")


def build_scene(world: World, lighting: Lighting | None = None) -> Scene:
    """The scene of `world` (its sky already under the conditions) lit as `lighting` says."""
    prims, rgb = tree_primitives(world)
    order = _spatial_order(prims)
    prims, rgb = prims[order], rgb[order]
    start, items, grid = primitive_grid(prims)
    return Scene(prims=np.ascontiguousarray(prims), prim_rgb=np.ascontiguousarray(rgb),
                 cell_start=start, cell_items=items, grid=grid,
                 textures=build_textures(world, prims, lighting),
                 sky=sky_vector(world, lighting))


class _Wind:
    """Crowns swaying: per frame, the crown primitives' (east, north) moved by a gust wave
    that travels with the wind plus a smaller flutter across it; trunks stay. Seeded by the
    conditions' seed, a function of time only."""

    def __init__(self, scene: Scene, wind: WindSpec, seed: int) -> None:
        prims = scene.prims
        self.crowns = np.nonzero(prims[:, kernel.P_TYPE] != kernel.CYLINDER)[0]
        self.base_e = prims[self.crowns, kernel.P_E].copy()
        self.base_n = prims[self.crowns, kernel.P_N].copy()
        towards = math.radians(wind.towards_deg)
        self.along = (math.sin(towards), math.cos(towards))  # (east, north)
        rng = np.random.default_rng([seed, 0x57D])
        phase0 = rng.uniform(0.0, 2.0 * math.pi)
        # the gust front: one phase per position along the wind (lobes of a tree move together)
        self.gust_phase = phase0 - 2.0 * math.pi * (
            self.base_e * self.along[0] + self.base_n * self.along[1]) / wind.gust_wavelength_m
        self.flutter_phase = rng.uniform(0.0, 2.0 * math.pi, len(self.crowns))
        self.omega = 2.0 * math.pi / wind.period_s
        self.sway_m = wind.sway_m
        self.prims = prims.copy()
        self.cull = kernel.cull_table(self.prims)
        # the grid registers each primitive over its footprint padded by the largest sway
        padded = prims.copy()
        padded[:, kernel.P_RADIUS] += self.max_offset_m
        self.cell_start, self.cell_items, self.grid = primitive_grid(padded)

    @property
    def max_offset_m(self) -> float:
        return 1.3 * self.sway_m

    def offsets_m(self, time_s: float) -> tuple[NDArray, NDArray]:
        """(along, across) sway of each crown primitive at time_s, metres."""
        along = self.sway_m * (0.55 + 0.45 * np.sin(self.omega * time_s + self.gust_phase))
        across = 0.25 * self.sway_m * np.sin(1.7 * self.omega * time_s + self.flutter_phase)
        return along, across

    def at(self, time_s: float) -> tuple[NDArray, NDArray]:
        """The primitive and cull tables at time_s (updated in place: call under the lock)."""
        along, across = self.offsets_m(time_s)
        ue, un = self.along
        de = along * ue + across * un
        dn = along * un - across * ue
        self.prims[self.crowns, kernel.P_E] = self.base_e + de
        self.prims[self.crowns, kernel.P_N] = self.base_n + dn
        self.cull[self.crowns, kernel.C_E] = self.prims[self.crowns, kernel.P_E]
        self.cull[self.crowns, kernel.C_N] = self.prims[self.crowns, kernel.P_N]
        return self.prims, self.cull


# --- the renderer ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Rays:
    """Row and column directions of one panorama grid."""

    tan_el: NDArray[np.float64]
    sin_el: NDArray[np.float64]
    cos_el: NDArray[np.float64]
    rel_az: NDArray[np.float64]
    pixel_rad: float

    @classmethod
    def of(cls, lens: LensModel) -> _Rays:
        el = lens.panorama_elevations_rad()
        rel = lens.panorama_azimuths_rad()
        row_step = abs(float(el[0] - el[-1])) / max(len(el) - 1, 1)
        col_step = 2.0 * math.pi / len(rel)
        return cls(np.tan(el), np.sin(el), np.cos(el), rel, math.sqrt(row_step * col_step))

    def absolute_azimuths(self, gaze_rad: float) -> NDArray[np.float64]:
        """NED azimuth of each column. Columns that fall on the global grid of this width (to a
        millionth of a column) are snapped onto it, so turning by whole columns re-renders
        exactly the same columns: yaw 90 == the yaw-0 panorama rolled."""
        cols = len(self.rel_az)
        step = 2.0 * math.pi / cols
        u = (gaze_rad + self.rel_az) / step
        snapped = np.round(u)
        u = np.where(np.abs(u - snapped) < 1e-6, snapped, u)
        return np.mod(u, cols) * step


class Renderer:
    """Renders one world through one lens under one set of conditions; build once, call per
    pose (thread-safe). `conditions` (default: `clear`, the world as it is) set the sun, sky
    and exposure of the scene, the wind, and the sensor effects and lens decentre of raw()."""

    def __init__(self, world: World, lens: LensModel, *, raw_oversample: float = 0.65,
                 max_terrain_m: float = 1200.0, max_objects_m: float = 320.0,
                 scene: Scene | None = None, conditions: Conditions | None = None) -> None:
        if not raw_oversample > 0:
            raise ValueError(f"raw_oversample must be positive, got {raw_oversample}")
        self.conditions = conditions if conditions is not None else Conditions()
        sky = self.conditions.sky_for(world.sky)
        self.world = world if sky == world.sky else world.with_changes(sky=sky)
        self.lens = lens
        self.scene = scene if scene is not None else build_scene(self.world,
                                                                 self.conditions.lighting)
        self.max_terrain_m = max_terrain_m
        self.max_objects_m = max_objects_m
        self._rays = _Rays.of(lens)
        self._stamps = np.full(self.scene.prims.shape[0], -1, dtype=np.int64)
        self._cull = kernel.cull_table(self.scene.prims)
        self._wind = (_Wind(self.scene, self.conditions.wind, self.conditions.seed)
                      if self.conditions.wind.sway_m > 0 and len(self.scene.prims) else None)
        self._effects = CameraEffects.of(self.conditions)
        self._optics_lens = _decentred(lens, self.conditions)
        self._stamp_base = 0
        self._lock = threading.Lock()
        self._raw_oversample = raw_oversample
        self._raw: _RawMaps | None = None
        self._raw_tilted: dict[float, _RawMaps] = {}  # by margin (deg)
        self._sky_luts: dict[int, NDArray[np.float32]] = {}
        self._hf_max = float(self.scene.textures.heightfield.max())
        prims = self.scene.prims
        self._z_top = float(prims[:, kernel.P_ZHI].max()) if len(prims) else 0.0

    # --- public --------------------------------------------------------------------------

    def camera_height_m(self, pose: CameraPose) -> float:
        """Camera height (m, up): the terrain under the pose plus the height above it."""
        return float(self.world.terrain_height_m(pose.east_m, pose.north_m)
                     + pose.height_above_terrain_m)

    def gaze_rad(self, pose: CameraPose) -> float:
        return float(gaze_yaw_rad(pose.yaw_rad, math.radians(self.lens.yaw_offset_deg)))

    def layers(self, pose: CameraPose, *, time_s: float = 0.0) -> PanoramaLayers:
        rows, cols = len(self._rays.tan_el), len(self._rays.rel_az)
        bgr = np.empty((rows, cols, 3), np.uint8)
        depth = np.empty((rows, cols), np.float32)
        surface = np.empty((rows, cols), np.uint8)
        self._render_into(bgr, depth, surface, self._rays, pose, time_s)
        return PanoramaLayers(bgr, depth, surface)

    def panorama_rgb(self, pose: CameraPose, *, time_s: float = 0.0) -> NDArray[np.uint8]:
        """The colour panorama (the scene's light and wind at time_s; no sensor effects)."""
        rows, cols = len(self._rays.tan_el), len(self._rays.rel_az)
        bgr = np.empty((rows, cols, 3), np.uint8)
        self._render_into(bgr, None, None, self._rays, pose, time_s)
        return bgr

    def panorama(self, pose: CameraPose, *, time_s: float = 0.0) -> NDArray[np.uint8]:
        """Gray panorama: the BGR one through the same BT.601 weights as deploy.to_gray."""
        return cv2.cvtColor(self.panorama_rgb(pose, time_s=time_s), cv2.COLOR_BGR2GRAY)

    def raw(self, pose: CameraPose, effects: CameraEffects | None = None,
            frame_index: int = 0, *, time_s: float = 0.0, yaw_rate_rad_s: float = 0.0
            ) -> NDArray[np.uint8]:
        """The raw BGR donut frame, (image_height_px, image_width_px, 3), through the lens
        as it really sits (decentred by the conditions), with the conditions' sensor effects,
        or `effects` instead of them (seeded by frame_index). time_s drives the wind;
        yaw_rate_rad_s blurs the frame over the conditions' shutter time. A pose with roll or
        pitch looks along the tilted optical axis (TILT_MARGIN_DEG)."""
        if pose.roll_rad != 0 or pose.pitch_rad != 0:
            maps = self._tilted_maps(pose)
        else:
            if self._raw is None:
                self._raw = _RawMaps.build(self._optics_lens, self._raw_oversample)
            maps = self._raw
        canvas = np.empty(maps.canvas_shape, np.uint8)
        canvas[maps.background_rows:, :maps.background.shape[1]] = maps.background
        rows, cols = maps.pano_shape
        pano = np.empty((rows, cols, 3), np.uint8)
        self._render_into(pano, None, None, maps.rays, pose, time_s)
        shutter = self.conditions.sensor.shutter_s
        if shutter > 0 and yaw_rate_rad_s != 0:
            pano = motion_blur(pano, yaw_rate_rad_s * shutter * cols / (2.0 * math.pi))
        canvas[:rows, :cols] = pano
        canvas[:rows, cols:] = pano[:, :1]  # the seam: bilinear taps past 360 degrees wrap
        map1, map2 = maps.maps_for(pose.roll_rad, pose.pitch_rad,
                                   math.radians(self.lens.yaw_offset_deg))
        frame = cv2.remap(canvas, map1, map2, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)
        effects = self._effects if effects is None else effects
        if effects.is_identity:
            return frame
        return apply_effects(frame, self._optics_lens, effects, frame_index,
                             self._sun_pixel(pose))

    def _tilted_maps(self, pose: CameraPose) -> _RawMaps:
        """The raw maps whose panorama reaches far enough for this tilt: margins in steps of
        TILT_STEP_DEG (a taller panorama costs render time), built once each."""
        tilt_deg = math.degrees(math.acos(min(1.0, math.cos(pose.roll_rad)
                                              * math.cos(pose.pitch_rad))))
        margin = min(TILT_MARGIN_DEG, TILT_STEP_DEG * max(1, math.ceil(tilt_deg / TILT_STEP_DEG
                                                                       - 1e-9)))
        maps = self._raw_tilted.get(margin)
        if maps is None:
            maps = _RawMaps.build(self._optics_lens, self._raw_oversample, margin)
            self._raw_tilted[margin] = maps
        return maps

    def _sun_pixel(self, pose: CameraPose) -> tuple[float, float] | None:
        """Where the sun lies in the raw frame, if inside the lens's elevation range."""
        sky = self.world.sky
        az = math.radians(sky.sun_azimuth_deg) - self.gaze_rad(pose)
        x, y = self._optics_lens.pixel_from_ray(az, math.radians(sky.sun_elevation_deg))
        return None if not np.isfinite(x) else (float(x), float(y))

    # --- internals -----------------------------------------------------------------------

    def _render_into(self, bgr: NDArray, depth: NDArray | None, surface: NDArray | None,
                     rays: _Rays, pose: CameraPose, time_s: float = 0.0) -> None:
        """Render into bgr and, unless None, depth and surface (skipping them saves the
        kernel two strided writes per pixel, about 5% of a panorama)."""
        with_layers = depth is not None and surface is not None
        if not with_layers:
            depth = np.empty((0, 0), np.float32)
            surface = np.empty((0, 0), np.uint8)
        az = rays.absolute_azimuths(self.gaze_rad(pose))
        cam_z = self.camera_height_m(pose)
        s, t = self.scene, self.scene.textures
        with self._lock:
            lut = self._sky_luts.get(id(rays))
            if lut is None:
                lut = kernel.sky_table(rays.sin_el, rays.cos_el, rays.tan_el, SKY_AZIMUTHS,
                                       s.sky, t.clouds)
                self._sky_luts[id(rays)] = lut
            if self._wind is None:
                prims, cull = s.prims, self._cull
                start, items, grid = s.cell_start, s.cell_items, s.grid
            else:
                prims, cull = self._wind.at(time_s)
                start, items, grid = self._wind.cell_start, self._wind.cell_items, \
                    self._wind.grid
            base = self._stamp_base
            self._stamp_base += len(az)
            kernel.render_columns(
                bgr, depth, surface, rays.tan_el, rays.sin_el, rays.cos_el, az,
                float(pose.east_m), float(pose.north_m), cam_z, rays.pixel_rad,
                t.heightfield, t.heightfield_res_m, self._hf_max, t.macro, t.macro_res_m,
                t.grass, t.grass_tile_m, t.clump, t.clump_tile_m, t.flowers, t.flowers_tile_m,
                t.bark, t.noise3, s.sky, lut, prims, cull, s.prim_rgb, start,
                items, grid, self._stamps, base, self.max_terrain_m,
                self.max_objects_m, self._z_top, with_layers)


def _decentred(lens: LensModel, conditions: Conditions) -> LensModel:
    """The lens as it really sits: its centre moved by the conditions' decentre."""
    dx, dy = conditions.decentre_for(lens.image_width_px)
    if dx == 0 and dy == 0:
        return lens
    try:
        return lens.with_changes(center_x_px=lens.center_x_px + dx,
                                 center_y_px=lens.center_y_px + dy)
    except LensError as e:
        raise ConditionsError(f"conditions {conditions.name!r}: 'sensor.decentre_px' "
                              f"{conditions.sensor.decentre_px} moves the lens out of the "
                              f"frame ({e})") from None


@dataclass(frozen=True)
class _RawMaps:
    """The raw frame as one remap of a canvas: the oversampled panorama on top (one extra
    column repeating column 0), the static lens background (reflection, housing) below.

    With margin_deg > 0 the panorama reaches margin_deg beyond the lens's elevation range and
    the remap follows the camera's attitude (maps_for): each mirror pixel's camera-frame ray
    is turned by roll and pitch into the level frame the panorama is rendered in."""

    rays: _Rays
    pano_shape: tuple[int, int]
    background: NDArray[np.uint8]
    background_rows: int
    canvas_shape: tuple[int, int, int]
    map1: NDArray
    map2: NDArray
    margin_deg: float = 0.0
    inside: NDArray | None = None      # (h, w) uint8: the mirror's pixels
    base_x: NDArray | None = None      # the level remap onto this (taller) panorama
    base_y: NDArray | None = None
    coarse: _CoarseRays | None = None  # rays on a grid TILT_GRID_PX apart

    @classmethod
    def build(cls, lens: LensModel, oversample: float, margin_deg: float = 0.0) -> _RawMaps:
        rows = int(math.ceil(lens.radius_outer_px - lens.radius_inner_px)) + 1
        cols = max(8, int(round(2.0 * math.pi * lens.radius_outer_px * oversample / 8.0)) * 8)
        if margin_deg > 0:  # the same row pitch, over a wider elevation range
            span = lens.elevation_max_deg - lens.elevation_min_deg
            rows = int(math.ceil((rows - 1) * (span + 2 * margin_deg) / span)) + 1
            big = lens.with_changes(output_rows=rows, output_cols=cols,
                                    elevation_min_deg=lens.elevation_min_deg - margin_deg,
                                    elevation_max_deg=lens.elevation_max_deg + margin_deg)
        else:
            big = lens.with_changes(output_rows=rows, output_cols=cols)
        rays = _Rays.of(big)
        h, w = lens.image_height_px, lens.image_width_px
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
        az, el = lens.ray_from_pixel(xx, yy)
        inside = np.isfinite(el)
        az_grid = np.append(rays.rel_az, rays.rel_az[0] + 2.0 * math.pi)
        col = np.interp(np.where(inside, az, 0.0), az_grid, np.arange(cols + 1.0))
        # az_grid starts at -pi; azimuths in (-pi, pi] all fall inside it.
        el_grid = big.panorama_elevations_rad()
        row = np.interp(-np.where(inside, el, 0.0), -el_grid, np.arange(float(rows)))
        map_x = np.where(inside, col, xx).astype(np.float32)
        map_y = np.where(inside, row, yy + rows).astype(np.float32)
        map1, map2 = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
        common = dict(rays=rays, pano_shape=(rows, cols), background=lens_background(lens),
                      background_rows=rows, canvas_shape=(rows + h, max(cols + 1, w), 3),
                      map1=map1, map2=map2)
        if margin_deg <= 0:
            return cls(**common)
        return cls(**common, margin_deg=margin_deg, inside=inside.astype(np.uint8),
                   base_x=map_x, base_y=map_y, coarse=_CoarseRays.of(lens, big))

    def maps_for(self, roll_rad: float, pitch_rad: float, mount_yaw_rad: float
                 ) -> tuple[NDArray, NDArray]:
        """The remap for a camera at this roll and pitch (NED body angles: roll right wing
        down, pitch nose up), mounted at mount_yaw_rad on the body: the level remap plus how
        far each ray moves, computed on a coarse grid and upsampled (it is smooth)."""
        if self.coarse is None or (roll_rad == 0 and pitch_rad == 0):
            return self.map1, self.map2
        assert self.base_x is not None and self.base_y is not None and self.inside is not None
        c = self.coarse
        turn = level_from_camera(roll_rad, pitch_rad, mount_yaw_rad)
        du = np.empty(c.shape, np.float32)
        dv = np.empty(c.shape, np.float32)
        kernel.tilt_deltas(du, dv, c.rays, c.az, c.el, turn, c.col_step, c.row_step)
        h, w = self.base_x.shape
        du_full = cv2.resize(du, (w, h), interpolation=cv2.INTER_LINEAR)
        dv_full = cv2.resize(dv, (w, h), interpolation=cv2.INTER_LINEAR)
        map_x = np.empty_like(self.base_x)
        map_y = np.empty_like(self.base_y)
        kernel.tilted_maps(map_x, map_y, self.base_x, self.base_y, self.inside, du_full,
                           dv_full, float(self.pano_shape[1]))
        return map_x, map_y


TILT_GRID_PX: Final = 4  # tilted maps: the rays' shifts are computed every 4th pixel


@dataclass(frozen=True)
class _CoarseRays:
    """Camera-frame rays on a coarse pixel grid whose bilinear upsampling (cv2.resize) lands
    on the frame's pixels; radii clamped to the annulus, so the shifts stay smooth across
    its edges."""

    shape: tuple[int, int]
    rays: NDArray[np.float64]   # (3, n): forward, right, down
    az: NDArray[np.float64]
    el: NDArray[np.float64]
    col_step: float
    row_step: float

    @classmethod
    def of(cls, lens: LensModel, big: LensModel) -> _CoarseRays:
        h, w = lens.image_height_px, lens.image_width_px
        ch, cw = -(-h // TILT_GRID_PX), -(-w // TILT_GRID_PX)
        # cv2.resize's pixel centres: coarse j sits at full-resolution (j + 0.5) * w / cw - 0.5
        ys = (np.arange(ch) + 0.5) * (h / ch) - 0.5
        xs = (np.arange(cw) + 0.5) * (w / cw) - 0.5
        yy, xx = np.meshgrid(ys, xs, indexing="ij")
        dx, dy = xx - lens.center_x_px, yy - lens.center_y_px
        eps = 1e-6  # (a radius exactly on a rim may round to just outside it)
        r = np.clip(np.hypot(dx, dy), lens.radius_inner_px + eps, lens.radius_outer_px - eps)
        phi = np.arctan2(dy, dx)
        az, el = lens.ray_from_pixel(lens.center_x_px + r * np.cos(phi),
                                     lens.center_y_px + r * np.sin(phi))
        assert np.all(np.isfinite(el)), "coarse rays must all lie on the mirror"
        az, el = az.reshape(-1), el.reshape(-1)
        rays = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])
        els = big.panorama_elevations_rad()
        return cls(shape=(ch, cw), rays=np.ascontiguousarray(rays), az=az.copy(), el=el.copy(),
                   col_step=2.0 * math.pi / big.output_cols,
                   row_step=float(els[0] - els[1]))


def lens_background(lens: LensModel) -> NDArray[np.uint8]:
    """What a Kogeto frame shows besides the mirror: the camera's own lens reflected in the
    inner disc (dark glass, metal rings, a highlight) and the grey housing past the outer rim."""
    h, w = lens.image_height_px, lens.image_width_px
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    dx, dy = xx - lens.center_x_px, yy - lens.center_y_px
    r = np.hypot(dx, dy)
    ri, ro = lens.radius_inner_px, lens.radius_outer_px
    light = 0.5 + 0.5 * (-dx - dy) / np.maximum(r, 1.0) / math.sqrt(2.0)  # lit from top-left
    q = r / ri
    inner = np.select(
        [q < 0.32, q < 0.42, q < 0.58, q < 0.66, q < 0.86, q < 0.95],
        [0.05 + 0.05 * light, 0.16 + 0.12 * light, 0.10 + 0.06 * light,
         0.34 + 0.25 * light, 0.12 + 0.08 * light, 0.45 + 0.2 * light],
        0.22 + 0.1 * light)
    # a specular glint on the glass
    glint = np.exp(-(((dx + 0.16 * ri) ** 2 + (dy + 0.16 * ri) ** 2) / (0.05 * ri) ** 2))
    inner = inner + 0.7 * glint
    s = (r - ro) / max(ro, 1.0)
    outer = np.where(s < 0.012, 0.12, 0.55 + 0.18 * light - 0.6 * np.clip(s - 0.02, 0, 1))
    gray = np.where(r < ri, inner, outer)
    tint = np.array([1.02, 1.0, 0.97], np.float32)  # slightly warm plastic/metal (B, G, R)
    img = np.clip(gray[..., None] * tint * 255.0, 0, 255)
    return np.ascontiguousarray(img.astype(np.uint8))
