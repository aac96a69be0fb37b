"""Textures of a world, built once per renderer: the ground's colour map with its lighting and
tree shadows baked in, tiling detail textures with mip stacks, bark, foliage noise, clouds.

Scales: the ground map has 1 m cells (patches of grass, dry grass, dirt, leaf litter under the
crowns, shadows); a 19 m tiling texture adds clumps, a 2.5 m one grass detail, a 5 m one
flowers. The detail periods are incommensurate, so no repetition shows. Every texture is a
pure function of the world (its seeds and trees).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.sitl import _world_kernel as kernel
from homing.sitl.conditions import Lighting
from homing.sitl.noise import fbm_grid, tileable_fbm
from homing.sitl.world import World

GRASS_LUSH = np.array([0.24, 0.40, 0.10])
GRASS_DRY = np.array([0.50, 0.47, 0.25])
DIRT = np.array([0.40, 0.31, 0.21])
LITTER = np.array([0.31, 0.22, 0.13])
FLOWER_RGB = np.array([[0.98, 0.95, 0.85], [0.98, 0.85, 0.15], [0.62, 0.38, 0.80],
                       [0.35, 0.45, 0.95], [0.95, 0.45, 0.55]])


@dataclass(frozen=True)
class SceneTextures:
    heightfield: NDArray[np.float32]
    heightfield_res_m: float
    macro: NDArray[np.uint8]         # (n, n, 4): lit RGB + flower weight * 255/2, 1 m cells
    macro_res_m: float
    grass: NDArray[np.float32]       # packed mip pyramids (see mip_stack)
    grass_tile_m: float
    clump: NDArray[np.float32]
    clump_tile_m: float
    flowers: NDArray[np.float32]     # (texels, 4) premultiplied RGBA
    flowers_tile_m: float
    bark: NDArray[np.float32]
    noise3: NDArray[np.float32]      # (32, 32, 32) lattice in [0, 1]
    clouds: NDArray[np.float32]      # tiling (n, n) in [0, 1]


def mip_stack(img: NDArray) -> NDArray[np.float32]:
    """Packed mip pyramid of a square power-of-two tiling image: level k (side size >> k, the
    image averaged over 2^k x 2^k blocks) follows the levels before it, flattened to
    (texels,) or (texels, channels). Small far levels stay cache-resident."""
    size = img.shape[0]
    if size & (size - 1) or img.shape[1] != size:
        raise ValueError(f"mip_stack needs a square power-of-two image, got {img.shape}")
    levels = []
    level = img.astype(np.float32)
    while True:
        levels.append(level.reshape(level.shape[0] * level.shape[1], *level.shape[2:]))
        if level.shape[0] == 1:
            break
        s = level.shape[0] // 2
        level = level.reshape(s, 2, s, 2, *level.shape[2:]).mean(axis=(1, 3))
    return np.ascontiguousarray(np.concatenate(levels))


def _smoothstep(lo: float, hi: float, x: NDArray) -> NDArray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _crown_maps(world: World, prims: NDArray, n: int, res: float, shadow_blur_m: float = 0.7
                ) -> tuple[NDArray, NDArray]:
    """(cover, shadow) on the ground grid: crowns seen from above (for leaf litter) and the
    shadows of crowns and trunks cast away from the sun."""
    cover = np.zeros((n, n), np.float32)
    shadow = np.zeros((n, n), np.float32)
    sky = world.sky
    el = math.radians(max(sky.sun_elevation_deg, 1.0))
    az = math.radians(sky.sun_azimuth_deg)
    away = np.array([-math.sin(az), -math.cos(az)])  # (east, north) direction of shadows
    shift = 4
    scale = (1 << shift) / res
    angle = math.degrees(math.atan2(away[1], away[0]))
    ground = np.asarray(world.terrain_height_m(prims[:, kernel.P_E], prims[:, kernel.P_N]))
    for p, z0 in zip(prims, ground.reshape(-1), strict=True):
        if p[kernel.P_DETAIL] > 0.0:
            continue  # lobes lie within their crown's shadow, near enough at 1 m cells
        kind = int(p[kernel.P_TYPE])
        e, nn, zlo, zhi, rad = (p[kernel.P_E], p[kernel.P_N], p[kernel.P_ZLO], p[kernel.P_ZHI],
                                p[kernel.P_RADIUS])
        if kind == kernel.CYLINDER:
            length = (zhi - z0) / math.tan(el)
            a = (int(e * scale), int(nn * scale))
            b = (int((e + away[0] * length) * scale), int((nn + away[1] * length) * scale))
            cv2.line(shadow, a, b, 0.8, max(1, int(round(2 * rad / res))), cv2.LINE_AA, shift)
            continue
        centre_z = 0.5 * (zlo + zhi) if kind == kernel.SPHEROID else zlo + 0.3 * (zhi - zlo)
        centre = (int(e * scale), int(nn * scale))
        radius = int(rad * (0.9 if kind == kernel.SPHEROID else 0.7) * scale)
        cv2.circle(cover, centre, radius, 1.0, -1, cv2.LINE_AA, shift)
        off = max(centre_z - z0, 0.0) / math.tan(el)
        sc = (int((e + away[0] * off) * scale), int((nn + away[1] * off) * scale))
        axes = (int(rad / math.sin(el) * scale), int(rad * scale))
        cv2.ellipse(shadow, sc, axes, angle, 0, 360, 0.85, -1, cv2.LINE_AA, shift)
    cover = cv2.GaussianBlur(np.minimum(cover, 1.0), (0, 0), 2.0 / res)
    shadow = cv2.GaussianBlur(np.minimum(shadow, 1.0), (0, 0), shadow_blur_m / res)
    return cover, shadow


def ground_map(world: World, prims: NDArray, lighting: Lighting | None = None
               ) -> NDArray[np.float32]:
    """(n, n, 4) float32: ground colour with sun, slope, shadows baked in; flower weight.
    `lighting` (the conditions' sky kind) weighs direct and diffuse light, softens shadows."""
    light_kind = lighting if lighting is not None else Lighting()
    hf = world.heightfield
    res = world.terrain.resolution_m
    n = hf.shape[0]
    g = world.ground
    lam = g.patch_wavelength_m
    dryness = _smoothstep(-0.25, 0.3, fbm_grid(n, res, lam, g.seed * 7 + 1, 4))
    dirt_noise = fbm_grid(n, res, lam / 3.5, g.seed * 7 + 2, 3)
    threshold = float(np.quantile(dirt_noise, 1.0 - g.dirt_fraction)) if g.dirt_fraction > 0 \
        else np.inf
    dirt = _smoothstep(threshold - 0.04, threshold + 0.04, dirt_noise)
    cover, shadow = _crown_maps(world, prims, n, res, light_kind.shadow_blur_m)
    litter = np.clip(cover * 1.1, 0.0, 1.0)
    albedo = GRASS_LUSH + dryness[..., None] * (GRASS_DRY - GRASS_LUSH)
    albedo = albedo + (litter[..., None]) * (LITTER - albedo)
    albedo = albedo + (dirt[..., None] * 0.9) * (DIRT - albedo)
    # slope lighting from the heightfield's normal
    dzdn, dzde = np.gradient(hf.astype(np.float64), res)
    normal = np.stack([-dzde, -dzdn, np.ones_like(dzde)], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    s = world.sky
    az, el = math.radians(s.sun_azimuth_deg), math.radians(s.sun_elevation_deg)
    sun = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    direct = np.clip(normal @ sun, 0.0, 1.0) * (1.0 - shadow)
    ambient = 0.42 * (1.0 - 0.35 * cover)
    if light_kind != Lighting():  # (a clear sky keeps today's expression, bit for bit)
        ambient = ambient * light_kind.ambient
        direct = direct * light_kind.direct
    light = ambient + 1.05 * direct
    out = np.empty((n, n, 4), np.float32)
    out[..., :3] = albedo * light[..., None]
    bloom = _smoothstep(0.0, 0.35, fbm_grid(n, res, 11.0, g.seed * 7 + 3, 3))
    out[..., 3] = g.flower_density * bloom * (1.0 - dryness) * (1.0 - dirt) * (1.0 - litter)
    return out


def flower_texture(seed: int, size: int = 256, count: int = 260) -> NDArray[np.float32]:
    """Premultiplied RGBA tile of small blossoms (a few px across). They keep 4 px off the
    tile's edges, so the tile repeats without a seam."""
    rng = np.random.default_rng([seed, 0xF10])
    img = np.zeros((size, size, 4), np.float32)
    for _ in range(count):
        x, y = rng.uniform(4, size - 4, 2)
        rad = rng.uniform(0.8, 2.2)
        r, g, b = FLOWER_RGB[rng.integers(0, len(FLOWER_RGB))]
        cv2.circle(img, (int(x * 16), int(y * 16)), int(rad * 16),
                   (float(r), float(g), float(b), 1.0), -1, cv2.LINE_AA, 4)
    return img


def bark_texture(seed: int, size: int = 128) -> NDArray[np.float32]:
    """Vertical furrows: noise smeared along the trunk (the tile's vertical axis)."""
    base = tileable_fbm(size, 12, seed * 11 + 5, 4, persistence=0.6)
    streaks = sum(np.roll(base, k, axis=0) for k in range(-6, 7)) / 13.0
    return (0.6 * streaks + 0.4 * base).astype(np.float32)


def _quantised(ground: NDArray) -> NDArray[np.uint8]:
    """uint8 ground map (a quarter of the float's memory: 4 MB for a 1 km world, cache-kinder),
    scaled as kernel.MACRO_SCALE says."""
    return np.clip(np.rint(ground / kernel.MACRO_SCALE), 0, 255).astype(np.uint8)


def _frozen(a: NDArray) -> NDArray:
    a.flags.writeable = False
    return a


@lru_cache(maxsize=4)
def _detail_textures(ground_seed: int) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Tiling detail textures (grass, clumps, flowers, bark) as mip stacks; shared, read-only."""
    grass = tileable_fbm(256, 24, ground_seed * 13 + 1, 4, persistence=0.65)
    clump = tileable_fbm(256, 6, ground_seed * 13 + 2, 5, persistence=0.55)
    return (_frozen(mip_stack(grass)), _frozen(mip_stack(clump)),
            _frozen(mip_stack(flower_texture(ground_seed))),
            _frozen(mip_stack(bark_texture(ground_seed))))


@lru_cache(maxsize=4)
def _cloud_texture(sky_seed: int) -> NDArray:
    return _frozen(tileable_fbm(512, 5, sky_seed * 13 + 3, 6, persistence=0.55))


def build_textures(world: World, prims: NDArray, lighting: Lighting | None = None
                   ) -> SceneTextures:
    grass, clump, flowers, bark = _detail_textures(world.ground.seed)
    noise3 = np.random.default_rng([world.seed, 0x3D]).uniform(0.0, 1.0, (32, 32, 32)).astype(
        np.float32)
    return SceneTextures(
        heightfield=world.heightfield, heightfield_res_m=world.terrain.resolution_m,
        macro=_quantised(ground_map(world, prims, lighting)),
        macro_res_m=world.terrain.resolution_m,
        grass=grass, grass_tile_m=2.5, clump=clump, clump_tile_m=19.0,
        flowers=flowers, flowers_tile_m=5.0, bark=bark, noise3=noise3,
        clouds=_cloud_texture(world.sky.seed),
    )
