"""The per-column rendering kernel (numba): a level camera sees the world column by column.

For each panorama column (one absolute azimuth): a voxel-space (y-buffer) pass marches the
heightfield front to back and gives every row below the terrain's horizon its ground distance;
then a 2D grid walk (Amanatides-Woo) along the column visits the cells that the column's
vertical half-plane crosses, and every trunk (cylinder), crown lobe (spheroid) and conifer
crown (cone) registered there is intersected exactly, row by row, against a depth buffer; the
walk stops once every row is nearer than the next cell. Only the visible surface of each row is
shaded (deferred), with textures filtered by the pixel's footprint.

Depth is horizontal distance (m) from the camera axis: for a level camera it orders the hits of
one row like the distance along the ray does. Nothing here depends on the column's index, only
on its azimuth, so a column seen at another yaw renders identically.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# No division-by-zero checks (numpy error model) and floating-point contraction and
# reassociation: about 1.5x. No 'nnan'/'ninf': depths use inf for the sky. Compiled once and
# cached on disk; the result is the same on every call, so frames stay byte-identical.
_FAST = {"contract", "arcp", "nsz", "afn", "reassoc"}
_jit = njit(cache=True, error_model="numpy", fastmath=_FAST)
_jit_inline = njit(cache=True, error_model="numpy", fastmath=_FAST, inline="always")

SKY, GROUND, TRUNK, FOLIAGE, FOLIAGE_BACK = 0, 1, 2, 3, 4
CYLINDER, SPHEROID, CONE = 0, 1, 2
# primitive table columns
P_TYPE, P_E, P_N, P_ZLO, P_ZHI, P_RADIUS, P_HOLES, P_NOISE, P_DETAIL, P_COS, P_SIN = range(11)
P_COLUMNS = 11  # P_COS, P_SIN: the tree's heading (counter-clockwise), for its own textures
# cull table columns (cull_table(prims)): what the column walk needs to reject a primitive
C_E, C_N, C_RADIUS2, C_DETAIL = range(4)
# Beyond this distance a column skips detail primitives (crown lobes, upper conifer tiers):
# a tree there spans a few columns, and its main crown carries its silhouette.
DETAIL_M = 70.0
# sky parameter vector
(S_SUN_E, S_SUN_N, S_SUN_U, S_SUN_AZ, S_SUN_EL, S_EXPOSURE, S_COVER, S_HAZE_M,
 S_CLOUD_H_M, S_CLOUD_TILE_M, S_DIRECT, S_AMBIENT, S_GLOW, S_GRAY) = range(14)
S_LENGTH = 14  # S_DIRECT..S_GRAY: the conditions' sky kind (1, 1, 1, 0 = a clear sky)

MACRO_SCALE = 2.0 / 255.0  # the ground map is uint8: 0..255 -> 0..2 (lit colours exceed 1)
HORIZON_RGB = (0.80, 0.85, 0.90)
ZENITH_RGB = (0.33, 0.52, 0.82)
CLOUD_RGB = (0.93, 0.94, 0.96)


@_jit_inline
def _bilinear(img, x, y):
    h, w = img.shape[0], img.shape[1]
    x = min(max(x, 0.0), w - 1.0)
    y = min(max(y, 0.0), h - 1.0)
    x0 = min(int(x), w - 2)
    y0 = min(int(y), h - 2)
    fx, fy = x - x0, y - y0
    return ((img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx) * (1 - fy)
            + (img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx) * fy)


@_jit_inline
def _bilinear4(img, x, y, out4):
    """Bilinear lookup of all 4 channels of an (h, w, 4) image, clamped at the edges."""
    h, w = img.shape[0], img.shape[1]
    x = min(max(x, 0.0), w - 1.0)
    y = min(max(y, 0.0), h - 1.0)
    x0 = min(int(x), w - 2)
    y0 = min(int(y), h - 2)
    fx, fy = x - x0, y - y0
    w00, w10 = (1 - fx) * (1 - fy), fx * (1 - fy)
    w01, w11 = (1 - fx) * fy, fx * fy
    for i in range(4):
        out4[i] = (img[y0, x0, i] * w00 + img[y0, x0 + 1, i] * w10
                   + img[y0 + 1, x0, i] * w01 + img[y0 + 1, x0 + 1, i] * w11)


@_jit_inline
def _noise3(table, x, y, z):
    """Trilinear value noise in [0, 1] from a periodic (n, n, n) lattice, n a power of two."""
    m = table.shape[0] - 1  # the side is a power of two: & wraps, negatives too
    fx0, fy0, fz0 = math.floor(x), math.floor(y), math.floor(z)
    fx, fy, fz = x - fx0, y - fy0, z - fz0
    ix, iy, iz = int(fx0) & m, int(fy0) & m, int(fz0) & m
    jx, jy, jz = (ix + 1) & m, (iy + 1) & m, (iz + 1) & m
    fx = fx * fx * (3 - 2 * fx)
    fy = fy * fy * (3 - 2 * fy)
    fz = fz * fz * (3 - 2 * fz)
    a = table[iz, iy, ix] + (table[iz, iy, jx] - table[iz, iy, ix]) * fx
    b = table[iz, jy, ix] + (table[iz, jy, jx] - table[iz, jy, ix]) * fx
    c = table[jz, iy, ix] + (table[jz, iy, jx] - table[jz, iy, ix]) * fx
    d = table[jz, jy, ix] + (table[jz, jy, jx] - table[jz, jy, ix]) * fx
    ab = a + (b - a) * fy
    cd = c + (d - c) * fy
    return ab + (cd - ab) * fz


@_jit_inline
def _mip(size, levels, u, v, lod):
    """Flat index of the nearest texel in a packed mip pyramid of a size x size tiling
    texture (level k, of side size >> k, follows the levels before it); levels =
    mip_levels(size), passed in so that the per-pixel call does not recount it."""
    k = min(max(int(lod + 0.5), 0), levels)
    side = size >> k
    offset = ((size * size - side * side) << 2) // 3  # exact: 4 (s^2 - q^2) is a multiple of 3
    # sides are powers of two: & wraps negative indices too
    iu = int(math.floor(u * side)) & (side - 1)
    iv = int(math.floor(v * side)) & (side - 1)
    return offset + iv * side + iu


@_jit_inline
def mip_levels(size):
    """Levels below the full-size one of a size x size pyramid (size a power of two)."""
    levels = 0
    while (1 << levels) < size:
        levels += 1
    return levels


@_jit_inline
def mip_side(tex):
    """Side of the texture whose packed pyramid has tex.shape[0] texels: (4 s^2 - 1) / 3."""
    return int(math.sqrt((3 * tex.shape[0] + 1) / 4) + 0.5)


@_jit
def _first_row_at_or_below(tan_el, value):
    """Rows run from high to low elevation; first row whose tan(elevation) <= value."""
    lo, hi = 0, tan_el.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if tan_el[mid] <= value:
            hi = mid
        else:
            lo = mid + 1
    return lo


@_jit
def _row_span(tan_el, tan_lo, tan_hi):
    """Rows r0..r1-1 whose tan(elevation) lies in [tan_lo, tan_hi]."""
    r0 = _first_row_at_or_below(tan_el, tan_hi)
    r1 = _first_row_at_or_below(tan_el, tan_lo - 1e-12)
    # r1 is the first row strictly below tan_lo
    return r0, r1


@_jit
def _box_tans(tc, half, z_lo, z_hi, cam_z):
    t_near = max(tc - half, 1e-3)
    t_far = tc + half
    top = z_hi - cam_z
    bottom = z_lo - cam_z
    tan_hi = top / (t_near if top > 0 else t_far)
    tan_lo = bottom / (t_near if bottom < 0 else t_far)
    return tan_lo, tan_hi


@_jit_inline
def _terrain_pass(t_row, kind_row, tan_el, cam_e, cam_n, cam_z, de, dn, hf, hf_res, hf_max,
                  max_dist):
    rows = tan_el.shape[0]
    row = rows - 1
    prev_d = 0.0
    prev_h = _bilinear(hf, cam_e / hf_res, cam_n / hf_res)
    d = 0.25
    while row >= 0 and d < max_dist:
        h = _bilinear(hf, (cam_e + d * de) / hf_res, (cam_n + d * dn) / hf_res)
        tan_d = (h - cam_z) / d
        slope = (h - prev_h) / (d - prev_d)
        while row >= 0 and tan_el[row] <= tan_d:
            # where this row's ray meets the terrain segment between prev_d and d
            denom = tan_el[row] - slope
            t = d
            if denom < -1e-12:
                t = (prev_h - prev_d * slope - cam_z) / denom
            t = min(max(t, prev_d), d)
            t_row[row] = t
            kind_row[row] = GROUND
            row -= 1
        prev_d, prev_h = d, h
        d += 0.03 + 0.022 * d
        if row >= 0 and tan_el[row] >= 0.0 and cam_z + tan_el[row] * d > hf_max:
            return  # this row's ray (and every higher one) now passes over all terrain


@_jit_inline
def _local(prims, p, x, y):
    """World (east, north) -> the primitive's own frame (turned with its tree): a tree moved
    and turned rigidly keeps its leaves, gaps and bark."""
    dx, dy = x - prims[p, P_E], y - prims[p, P_N]
    c, s = prims[p, P_COS], prims[p, P_SIN]
    return c * dx + s * dy, c * dy - s * dx


@_jit_inline
def _leaf_noise(noise3, prims, p, x, y, z, salt):
    """Leaf-cluster noise (0..1) at a crown's surface point: below the primitive's hole
    fraction the point is a gap; the value also shades the clusters."""
    off = prims[p, P_NOISE] + salt
    lx, ly = _local(prims, p, x, y)
    return _noise3(noise3, lx * 2.6 + off, ly * 2.6 - off, z * 2.6 + 0.5 * off)


@_jit_inline
def _open(t_row, r0, r1, t_near):
    """Does any row r0..r1-1 hold something farther than t_near?"""
    for r in range(r0, r1):
        if t_row[r] > t_near:
            return True
    return False


@_jit_inline
def _intersect(p, prims, noise3, t_row, kind_row, prim_row, n_row, tan_el, cam_e, cam_n, cam_z,
               de, dn):
    """Paint primitive p into the column's depth buffer; True if any row changed."""
    wx = prims[p, P_E] - cam_e
    wy = prims[p, P_N] - cam_n
    tc = wx * de + wy * dn
    p2 = wx * wx + wy * wy - tc * tc
    rad = prims[p, P_RADIUS]
    if p2 >= rad * rad:
        return False
    half = math.sqrt(rad * rad - p2)
    if tc + half <= 1e-3:
        return False
    z_lo, z_hi = prims[p, P_ZLO], prims[p, P_ZHI]
    kind = int(prims[p, P_TYPE])
    holes = prims[p, P_HOLES]
    painted = False
    if kind == CYLINDER:
        t = tc - half
        if t <= 0.02:  # the camera is inside or touching the trunk
            return False
        r0, r1 = _row_span(tan_el, (z_lo - cam_z) / t, (z_hi - cam_z) / t)
        if not _open(t_row, r0, r1, t):
            return False
        for r in range(r0, r1):
            if t < t_row[r]:
                t_row[r] = t
                kind_row[r] = TRUNK
                prim_row[r] = p
                painted = True
        return painted
    tan_lo, tan_hi = _box_tans(tc, half, z_lo, z_hi, cam_z)
    r0, r1 = _row_span(tan_el, tan_lo, tan_hi)
    t_near = tc - half
    if not _open(t_row, r0, r1, t_near):
        return False  # hidden behind what the column already holds
    if kind == SPHEROID:
        inv_w2 = 1.0 / (half * half)
        zc = 0.5 * (z_lo + z_hi)
        hh = 0.5 * (z_hi - z_lo) * half / rad
        inv_hh2 = 1.0 / (hh * hh)
        dz = cam_z - zc
        cq = tc * tc * inv_w2 + dz * dz * inv_hh2 - 1.0
        b0 = -2.0 * tc * inv_w2
        b1 = 2.0 * dz * inv_hh2
        for r in range(r0, r1):
            if t_row[r] <= t_near:
                continue
            k = tan_el[r]
            a = inv_w2 + k * k * inv_hh2
            b = b0 + k * b1
            disc = b * b - 4.0 * a * cq
            if disc < 0.0:
                continue
            sq = math.sqrt(disc)
            inv_2a = 0.5 / a
            t0 = (-b - sq) * inv_2a
            t1 = (-b + sq) * inv_2a
            if t1 <= 0.0:
                continue
            if t0 > 0.0:
                if t0 >= t_row[r]:
                    continue
                v = _leaf_noise(noise3, prims, p, cam_e + t0 * de, cam_n + t0 * dn,
                                cam_z + t0 * k, 0.0)
                if v >= holes:
                    t_row[r] = t0
                    kind_row[r] = FOLIAGE
                    prim_row[r] = p
                    n_row[r] = v
                    painted = True
                    continue
                if t1 < t_row[r]:
                    v = _leaf_noise(noise3, prims, p, cam_e + t1 * de, cam_n + t1 * dn,
                                    cam_z + t1 * k, 7.3)
                    if v >= holes:
                        t_row[r] = t1
                        kind_row[r] = FOLIAGE_BACK
                        prim_row[r] = p
                        n_row[r] = v
                        painted = True
            elif t1 < t_row[r]:  # inside the crown: leaves all around, no gaps
                t_row[r] = max(t1, 0.05)
                kind_row[r] = FOLIAGE_BACK
                prim_row[r] = p
                n_row[r] = 0.5
                painted = True
        return painted
    # CONE: apex at z_hi, base disc of radius `rad` at z_lo
    s = rad / (z_hi - z_lo)
    s2 = s * s
    q = z_hi - cam_z
    for r in range(r0, r1):
        if t_row[r] <= t_near:
            continue
        k = tan_el[r]
        best = np.inf  # no hit (inf < inf is false: never painted)
        a = 1.0 - s2 * k * k
        b = -2.0 * tc + 2.0 * s2 * q * k
        c = tc * tc + p2 - s2 * q * q
        if abs(a) > 1e-12:
            disc = b * b - 4.0 * a * c
            if disc >= 0.0:
                sq = math.sqrt(disc)
                for t in ((-b - sq) / (2.0 * a), (-b + sq) / (2.0 * a)):
                    z = cam_z + k * t
                    if t > 0.0 and z_lo <= z <= z_hi and t < best:
                        best = t
        elif abs(b) > 1e-12:
            t = -c / b
            z = cam_z + k * t
            if t > 0.0 and z_lo <= z <= z_hi:
                best = t
        if abs(k) > 1e-12:
            tb = (z_lo - cam_z) / k
            if tb > 0.0 and (tb - tc) * (tb - tc) + p2 <= rad * rad and tb < best:
                best = tb
        if best < t_row[r]:
            v = _leaf_noise(noise3, prims, p, cam_e + best * de, cam_n + best * dn,
                            cam_z + best * k, 0.0)
            if v >= holes:
                t_row[r] = best
                kind_row[r] = FOLIAGE
                prim_row[r] = p
                n_row[r] = v
                painted = True
    return painted


@_jit
def _objects_pass(t_row, kind_row, prim_row, n_row, tan_el, cam_e, cam_n, cam_z, de, dn, prims,
                  cull, noise3, cell_start, cell_items, grid, stamps, stamp, max_dist, z_top):
    origin_e, origin_n, cs = grid[0], grid[1], grid[2]
    nx, ny = int(grid[3]), int(grid[4])
    x = (cam_e - origin_e) / cs
    y = (cam_n - origin_n) / cs
    # Enter the grid (the camera may stand outside it).
    t = 0.0
    if not (0.0 <= x < nx and 0.0 <= y < ny):
        t_in, t_out = 0.0, max_dist
        for pos, d, n in ((x, de, nx), (y, dn, ny)):
            if abs(d) < 1e-12:
                if not 0.0 <= pos < n:
                    return
                continue
            ta = (0.0 - pos) * cs / d
            tb = (n - pos) * cs / d
            t_in = max(t_in, min(ta, tb))
            t_out = min(t_out, max(ta, tb))
        if t_in >= t_out:
            return
        t = t_in + 1e-6
        x += t * de / cs
        y += t * dn / cs
    ix = min(max(int(math.floor(x)), 0), nx - 1)
    iy = min(max(int(math.floor(y)), 0), ny - 1)
    step_x = 1 if de > 0 else -1
    step_y = 1 if dn > 0 else -1
    inf = 1e30
    t_max_x = ((ix + (step_x > 0)) - x) * cs / de + t if abs(de) > 1e-12 else inf
    t_max_y = ((iy + (step_y > 0)) - y) * cs / dn + t if abs(dn) > 1e-12 else inf
    t_delta_x = cs / abs(de) if abs(de) > 1e-12 else inf
    t_delta_y = cs / abs(dn) if abs(dn) > 1e-12 else inf
    rows = t_row.shape[0]
    next_check = 8.0
    while t < max_dist:
        if t >= next_check:
            # Done when every row that anything beyond t could still reach (below the
            # tallest tree top seen from t) already holds something nearer than t.
            r_cut = _first_row_at_or_below(tan_el, (z_top - cam_z) / t)
            done = True
            for r in range(r_cut, rows):
                if t_row[r] > t:
                    done = False
                    break
            if done:
                return
            next_check = 1.3 * t
        cell = iy * nx + ix
        detail = t < DETAIL_M
        for k in range(cell_start[cell], cell_start[cell + 1]):
            p = cell_items[k]
            if stamps[p] == stamp:
                continue
            if not detail and cull[p, C_DETAIL] > 0.0:
                continue
            stamps[p] = stamp
            # most primitives of a cell miss the column's plane: reject them from the compact
            # table (4 per cache line pair) before touching their full row in prims
            wx = cull[p, C_E] - cam_e
            wy = cull[p, C_N] - cam_n
            tc = wx * de + wy * dn
            if wx * wx + wy * wy - tc * tc >= cull[p, C_RADIUS2]:
                continue
            _intersect(p, prims, noise3, t_row, kind_row, prim_row, n_row, tan_el, cam_e,
                       cam_n, cam_z, de, dn)
        if t_max_x < t_max_y:
            t = t_max_x
            t_max_x += t_delta_x
            ix += step_x
            if ix < 0 or ix >= nx:
                return
        else:
            t = t_max_y
            t_max_y += t_delta_y
            iy += step_y
            if iy < 0 or iy >= ny:
                return


@_jit
def _sky(el, sin_el, cos_el, az, sky, clouds, out3):
    sun_el, sun_az = sky[S_SUN_EL], sky[S_SUN_AZ]
    g = min(max(el / 0.55, 0.0), 1.0) ** 0.75
    for i in range(3):
        out3[i] = HORIZON_RGB[i] + (ZENITH_RGB[i] - HORIZON_RGB[i]) * g
    # clouds on a layer at S_CLOUD_H_M: perspective shrinks them towards the horizon
    if el > 0.005 and sky[S_COVER] > 0.0:
        dist = sky[S_CLOUD_H_M] / (sin_el / cos_el)
        tile = sky[S_CLOUD_TILE_M]
        u = dist * math.sin(az) / tile
        v = dist * math.cos(az) / tile
        n = clouds.shape[0]
        c = _bilinear(clouds, (u % 1.0) * (n - 1), (v % 1.0) * (n - 1))
        edge = 1.0 - sky[S_COVER]
        dens = min(max((c - edge) / 0.18 + 0.5, 0.0), 1.0)
        dens *= min(el / 0.05, 1.0) * (1.0 - 0.5 * math.exp(-dist / 20000.0))
        shade = 0.85 + 0.15 * c
        for i in range(3):
            out3[i] += (CLOUD_RGB[i] * shade - out3[i]) * dens
    gray = sky[S_GRAY]
    if gray > 0.0:  # a hazy or overcast sky loses its blue
        lum = 0.3 * out3[0] + 0.59 * out3[1] + 0.11 * out3[2]
        for i in range(3):
            out3[i] += (1.08 * lum - out3[i]) * gray
    glow_k = sky[S_GLOW]
    if glow_k <= 0.0:  # overcast: no sun disc, no glow
        return
    cos_ang = sin_el * math.sin(sun_el) + cos_el * math.cos(sun_el) * math.cos(az - sun_az)
    ang = math.acos(min(max(cos_ang, -1.0), 1.0))
    if glow_k == 1.0:
        glow = 0.55 * math.exp(-ang / 0.06) + 0.18 * math.exp(-ang / 0.45)
    else:  # haze: a dimmer sun in a wider glow
        glow = glow_k * (0.45 * math.exp(-ang / 0.1) + 0.3 * math.exp(-ang / 0.6))
    for i in range(3):
        out3[i] += glow * (1.0, 0.93, 0.75)[i]
    if ang < 0.0095:  # the sun's disc (0.55 degree across)
        for i in range(3):
            out3[i] = 3.0 if glow_k == 1.0 else 1.0 + 2.0 * glow_k


def cull_table(prims):
    """(P, 4) east, north, radius^2 and detail flag of each primitive (see C_*)."""
    cull = np.empty((prims.shape[0], 4))
    cull[:, C_E], cull[:, C_N] = prims[:, P_E], prims[:, P_N]
    cull[:, C_RADIUS2] = prims[:, P_RADIUS] * prims[:, P_RADIUS]
    cull[:, C_DETAIL] = prims[:, P_DETAIL]
    return cull


@_jit
def sky_table(sin_el, cos_el, tan_el, n_az, sky, clouds):
    """(n_az, rows, 3) sky colours over a fine grid of absolute azimuths: sky pixels become a
    lookup. Depends on the azimuth only, never on a column index. Azimuth-major, so that one
    column's rows are contiguous (row-major, each row would be its own page)."""
    rows = tan_el.shape[0]
    out = np.empty((n_az, rows, 3), np.float32)
    rgb = np.empty(3)
    for r in range(rows):
        el = math.atan(tan_el[r])
        for a in range(n_az):
            _sky(el, sin_el[r], cos_el[r], 2.0 * math.pi * a / n_az, sky, clouds, rgb)
            for i in range(3):
                out[a, r, i] = rgb[i]
    return out


@_jit
def render_columns(out, depth_out, kind_out, tan_el, sin_el, cos_el, az, cam_e, cam_n, cam_z,
                   pix_rad, hf, hf_res, hf_max, macro, macro_res, grass, grass_m, clump, clump_m,
                   flowers, flowers_m, bark, noise3, sky, sky_lut, prims, cull, prim_rgb,
                   cell_start, cell_items, grid, stamps, stamp_base, max_terrain_m,
                   max_objects_m, z_top, with_layers):
    """Render columns of absolute NED azimuth az[c] into out (rows, cols, 3) uint8 BGR and,
    if with_layers, depth_out (horizontal metres, inf = sky) and kind_out (SKY/GROUND/...)."""
    rows = tan_el.shape[0]
    t_row = np.empty(rows)
    kind_row = np.empty(rows, np.int64)
    prim_row = np.empty(rows, np.int64)
    n_row = np.empty(rows)
    rgb = np.empty(3)
    ground4 = np.empty(4)
    n_az = sky_lut.shape[0]
    # texels per metre of each texture, as a mip-level offset
    grass_side, clump_side = mip_side(grass), mip_side(clump)
    flowers_side, bark_side = mip_side(flowers), mip_side(bark)
    lod_grass = math.log2(grass_side / grass_m)
    lod_clump = math.log2(clump_side / clump_m)
    lod_flowers = math.log2(flowers_side / flowers_m)
    lod_leaf = math.log2(grass_side / 1.6)
    lod_bark = math.log2(bark_side / 1.2)
    grass_lv, clump_lv = mip_levels(grass_side), mip_levels(clump_side)
    flowers_lv, bark_lv = mip_levels(flowers_side), mip_levels(bark_side)
    # log2 of the pixel footprint (m) is log2(t) + a per-row constant: the pixel's angle, and
    # on the ground its slant 1 / sqrt(sin(elevation))
    lod_pix = math.log2(pix_rad)
    lod_ground = np.empty(rows)
    for r in range(rows):
        lod_ground[r] = lod_pix - 0.5 * math.log2(max(abs(sin_el[r]), 0.02))
    sun_e, sun_n, sun_u = sky[S_SUN_E], sky[S_SUN_N], sky[S_SUN_U]
    exposure = sky[S_EXPOSURE]
    haze_m = sky[S_HAZE_M]
    direct, ambient = sky[S_DIRECT], sky[S_AMBIENT]
    plain = direct == 1.0 and ambient == 1.0  # a clear sky: today's expressions, bit for bit
    for c in range(az.shape[0]):
        de = math.sin(az[c])
        dn = math.cos(az[c])
        sky_col = int(az[c] * (n_az / (2.0 * math.pi)) + 0.5) % n_az
        for r in range(rows):
            t_row[r] = np.inf
            kind_row[r] = SKY
            prim_row[r] = -1
        _terrain_pass(t_row, kind_row, tan_el, cam_e, cam_n, cam_z, de, dn, hf, hf_res, hf_max,
                      max_terrain_m)
        _objects_pass(t_row, kind_row, prim_row, n_row, tan_el, cam_e, cam_n, cam_z, de, dn, prims,
                      cull, noise3, cell_start, cell_items, grid, stamps, stamp_base + c,
                      max_objects_m, z_top)
        for r in range(rows):
            kind = kind_row[r]
            t = t_row[r]
            k = tan_el[r]
            if kind == SKY:
                for i in range(3):
                    rgb[i] = sky_lut[sky_col, r, i]
            else:
                x = cam_e + t * de
                y = cam_n + t * dn
                z = cam_z + t * k
                # log2 of the pixel footprint on the surface, metres (for texture filtering)
                log_t = math.log2(max(t, 1e-9))
                if kind == GROUND:
                    mx, my = x / macro_res, y / macro_res
                    lod = log_t + lod_ground[r]
                    fine = grass[_mip(grass_side, grass_lv, x / grass_m, y / grass_m,
                                      lod + lod_grass)]
                    coarse = clump[_mip(clump_side, clump_lv, x / clump_m, y / clump_m,
                                        lod + lod_clump)]
                    mod = (0.45 + 1.1 * fine) * (0.72 + 0.56 * coarse)
                    _bilinear4(macro, mx, my, ground4)
                    for i in range(3):
                        rgb[i] = ground4[i] * (mod * MACRO_SCALE)
                    bloom = ground4[3] * MACRO_SCALE
                    if bloom > 0.0:
                        f = _mip(flowers_side, flowers_lv, x / flowers_m, y / flowers_m,
                                 lod + lod_flowers)
                        a = flowers[f, 3] * bloom
                        if a > 0.0:  # most texels are the grass between the flowers
                            for i in range(3):
                                rgb[i] += (flowers[f, i] * (0.6 + 0.4 * mod) - rgb[i]) * a
                else:
                    p = prim_row[r]
                    ce, cn = prims[p, P_E], prims[p, P_N]
                    if kind == TRUNK:
                        rad = prims[p, P_RADIUS]
                        nx, ny = (x - ce) / rad, (y - cn) / rad
                        lam = max(nx * sun_e + ny * sun_n, 0.0)
                        lx, ly = _local(prims, p, x, y)
                        ang = math.atan2(ly, lx) + prims[p, P_NOISE]
                        lod = log_t + lod_pix + lod_bark
                        tex = bark[_mip(bark_side, bark_lv, ang * rad / 1.2, z / 4.0, lod)]
                        if plain:
                            light = 0.3 + 1.0 * lam + 0.1 * max(-nx * de - ny * dn, 0.0)
                        else:
                            light = (ambient * (0.3 + 0.1 * max(-nx * de - ny * dn, 0.0))
                                     + direct * lam)
                        for i in range(3):
                            rgb[i] = prim_rgb[p, i] * light * (0.55 + 0.9 * tex)
                    else:
                        ptype = int(prims[p, P_TYPE])
                        a_h = prims[p, P_RADIUS]
                        if ptype == SPHEROID:
                            zc = 0.5 * (prims[p, P_ZLO] + prims[p, P_ZHI])
                            b_v = 0.5 * (prims[p, P_ZHI] - prims[p, P_ZLO])
                            nx = (x - ce) / (a_h * a_h)
                            ny = (y - cn) / (a_h * a_h)
                            nz = (z - zc) / (b_v * b_v)
                        else:
                            hgt = prims[p, P_ZHI] - prims[p, P_ZLO]
                            nx, ny = (x - ce), (y - cn)
                            hr = math.hypot(nx, ny) + 1e-9
                            nx, ny = nx / hr, ny / hr
                            nz = a_h / hgt
                            if z <= prims[p, P_ZLO] + 1e-6:
                                nx, ny, nz = 0.0, 0.0, -1.0
                        norm = math.sqrt(nx * nx + ny * ny + nz * nz) + 1e-12
                        nx, ny, nz = nx / norm, ny / norm, nz / norm
                        off = prims[p, P_NOISE]
                        # fine leaves: the grass detail texture projected on two planes
                        lod = log_t + lod_pix + lod_leaf
                        lx, ly = _local(prims, p, x, y)
                        leaf = 0.5 * (grass[_mip(grass_side, grass_lv, (lx + off) / 1.6,
                                                 z / 1.6, lod)]
                                      + grass[_mip(grass_side, grass_lv, (ly - off) / 1.6,
                                                   z / 1.6 + 0.37, lod)])
                        # clusters: the noise that decided the gaps; gap edges are darker
                        clump_n = min((n_row[r] - prims[p, P_HOLES]) * 2.5, 1.0)
                        if kind == FOLIAGE:
                            lam = max(nx * sun_e + ny * sun_n + nz * sun_u, 0.0)
                            # sky light from above, some bounced from the ground below
                            if plain:
                                light = (0.30 + 0.12 * nz + 1.0 * lam) * (0.55 + 0.45 * clump_n)
                            else:
                                light = ((ambient * (0.30 + 0.12 * nz) + direct * lam)
                                         * (0.55 + 0.45 * clump_n))
                        else:  # the inside of a crown, seen through a gap or from within
                            light = 0.24 + 0.14 * clump_n
                            if not plain:
                                light *= ambient
                        var = 0.55 + 0.9 * leaf
                        for i in range(3):
                            rgb[i] = prim_rgb[p, i] * light * var
                # aerial perspective
                f = t / (t + haze_m)
                for i in range(3):
                    rgb[i] += (HORIZON_RGB[i] - rgb[i]) * f
            if with_layers:
                depth_out[r, c] = t
                kind_out[r, c] = kind
            for i in range(3):
                v = rgb[2 - i] * exposure * 255.0
                out[r, c, i] = 255 if v >= 255.0 else (0 if v <= 0.0 else int(v + 0.5))


@_jit
def tilt_deltas(du, dv, rays_cam, az_cam, el_cam, turn, col_step, row_step):
    """On a coarse grid: how far (panorama columns du, rows dv) each ray rays_cam[:, k]
    (forward, right, down; its camera-frame azimuth and elevation az_cam, el_cam) moves when
    turned by the 3 x 3 `turn`. Small and smooth over the annulus (no seam at +-180 degrees),
    so a bilinear upsampling of it is exact to well under a pixel."""
    fu, fv = du.reshape(-1), dv.reshape(-1)
    for k in range(rays_cam.shape[1]):
        x, y, z = rays_cam[0, k], rays_cam[1, k], rays_cam[2, k]
        dx = turn[0, 0] * x + turn[0, 1] * y + turn[0, 2] * z
        dy = turn[1, 0] * x + turn[1, 1] * y + turn[1, 2] * z
        dz = turn[2, 0] * x + turn[2, 1] * y + turn[2, 2] * z
        d_az = math.atan2(dy, dx) - az_cam[k]
        if d_az > math.pi:
            d_az -= 2.0 * math.pi
        elif d_az < -math.pi:
            d_az += 2.0 * math.pi
        fu[k] = d_az / col_step
        fv[k] = (el_cam[k] - math.asin(min(max(-dz, -1.0), 1.0))) / row_step


@_jit
def tilted_maps(map_x, map_y, base_x, base_y, inside, du, dv, cols):
    """map = base + (du, dv) on the mirror's pixels (inside != 0), the column wrapped into
    [0, cols); elsewhere base (the lens background)."""
    h, w = base_x.shape[0], base_x.shape[1]
    for y in range(h):
        for x in range(w):
            if inside[y, x]:
                u = base_x[y, x] + du[y, x]
                if u < 0.0:
                    u += cols
                elif u >= cols:
                    u -= cols
                map_x[y, x] = u
                map_y[y, x] = base_y[y, x] + dv[y, x]
            else:
                map_x[y, x] = base_x[y, x]
                map_y[y, x] = base_y[y, x]


@_jit
def sensor_pass(frame, gain, flare, gain_k, noise, sigma, out):
    """out = round((frame * gain + flare) * gain_k + sigma * noise), clipped to 0..255, in one
    pass: frame, out (h, w, 3) uint8; gain (h, w) float32 (exposure x vignetting); flare
    (h, w, 3) float32 or empty; noise (h, >= 3w) float32 window or empty."""
    h, w = frame.shape[0], frame.shape[1]
    with_flare = flare.shape[0] > 0
    with_noise = noise.shape[0] > 0 and sigma > 0.0
    for y in range(h):
        for x in range(w):
            g = gain[y, x]
            for c in range(3):
                v = frame[y, x, c] * g
                if with_flare:
                    v += flare[y, x, c]
                v *= gain_k
                if with_noise:
                    v += sigma * noise[y, 3 * x + c]
                out[y, x, c] = 255 if v >= 254.5 else (0 if v < 0.5 else int(v + 0.5))
