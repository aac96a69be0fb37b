"""Find the annulus of a catadioptric frame: its centre and its inner and outer rim.

A Hough circle alone locks onto the lens housing (the brightest, most complete circle in a real
Kogeto frame), so the rims are told apart by what lies between them: the mirrored scene is
textured along the azimuth, while the housing outside and the camera's own reflection inside
are smooth, circularly symmetric rings. The fit, per frame:

1. coarse centres: maxima of the ring energy (how sharp the azimuth-averaged radial profile
   is around a candidate centre) on a small copy of the frame, for a few radius ranges;
2. around each candidate, in polar coordinates: the texture profile T(r) (median over azimuth
   of the azimuthal high-pass) gives the textured band, and the rim sharpness E(r) (median
   over azimuth of |dI/dr|, high only for edges that go all the way round) snaps the band's
   ends to the two rims;
3. along 720 spokes at full resolution, the strongest radial edge near each rim; a RANSAC
   circle per rim rejects spokes where a flare or the scene hides the rim; a least-squares fit
   of two concentric circles to the inliers; repeated around the new centre.

Across frames, `fit_annulus_frames` drops frames that fail (dark, flat) or disagree with the
median fit, and fits the pooled inlier points of the rest. Pure functions on uint8 gray frames.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy.unwarp import to_gray

FloatArray = NDArray[np.float64]

N_SPOKES = 720
MIN_CONTRAST = 24.0          # grey levels between the 1st and 99th percentile of a usable frame
MIN_INLIER_FRACTION = 0.35   # of the spokes on which a rim must be found
GOOD_ENOUGH_FRACTION = 0.9  # both rims found on this many spokes: stop trying candidates
RADIUS_RATIO_RANGE = (0.2, 0.85)
RIM_REACH_OUT = 0.025    # how far (fraction of r, at least 3 px) a rim may lie outside the band
RIM_REACH_BAND = 0.08    # how far into the band it may lie


class AnnulusNotFound(ValueError):
    """No annulus could be fitted to a frame (or to any of several frames); says why."""


@dataclass(frozen=True)
class AnnulusResiduals:
    """How well the circles fit the rim points (px) and how many frames agreed."""

    rms_inner_px: float
    rms_outer_px: float
    inlier_fraction_inner: float    # spokes on which the rim was found within tolerance
    inlier_fraction_outer: float
    concentricity_px: float         # distance between the two rims' centres fitted separately
    frames_used: int = 1
    frames_rejected: int = 0
    center_spread_px: float = 0.0   # largest distance of a used frame's own centre from the fit

    def as_dict(self) -> dict[str, float | int]:
        return {
            "rms_inner_px": round(self.rms_inner_px, 4),
            "rms_outer_px": round(self.rms_outer_px, 4),
            "inlier_fraction_inner": round(self.inlier_fraction_inner, 4),
            "inlier_fraction_outer": round(self.inlier_fraction_outer, 4),
            "concentricity_px": round(self.concentricity_px, 4),
            "frames_used": self.frames_used,
            "frames_rejected": self.frames_rejected,
            "center_spread_px": round(self.center_spread_px, 4),
        }


@dataclass(frozen=True)
class AnnulusFit:
    center_x_px: float
    center_y_px: float
    radius_inner_px: float
    radius_outer_px: float
    residuals: AnnulusResiduals


@dataclass(frozen=True)
class RimPoints:
    """Edge points found on one rim: all spokes' points and which are inliers."""

    x_px: FloatArray
    y_px: FloatArray
    inlier: NDArray[np.bool_]


@dataclass(frozen=True)
class _FrameFit:
    fit: AnnulusFit
    inner: RimPoints
    outer: RimPoints
    quality: float


# --- small geometry -------------------------------------------------------------------------


def fit_circle(x: FloatArray, y: FloatArray) -> tuple[float, float, float]:
    """Least-squares circle (cx, cy, r): algebraic (Kasa) start, then Gauss-Newton steps."""
    (cx, cy), (r,) = fit_concentric_circles([(x, y)])
    return cx, cy, r


def fit_concentric_circles(rims: Sequence[tuple[FloatArray, FloatArray]], iterations: int = 10
                           ) -> tuple[tuple[float, float], tuple[float, ...]]:
    """Circles with one shared centre and a radius each, minimising geometric distances."""
    # Algebraic: x^2 + y^2 = 2 a x + 2 b y + c_k, linear in (a, b, c_1..c_K).
    k = len(rims)
    rows, rhs = [], []
    for i, (x, y) in enumerate(rims):
        block = np.zeros((len(x), 2 + k))
        block[:, 0], block[:, 1], block[:, 2 + i] = 2 * x, 2 * y, 1.0
        rows.append(block)
        rhs.append(x * x + y * y)
    sol = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    cx, cy = sol[0], sol[1]
    radii = np.array([math.sqrt(max(c + cx * cx + cy * cy, 1e-9)) for c in sol[2:]])
    xs = np.concatenate([x for x, _ in rims])
    ys = np.concatenate([y for _, y in rims])
    owner = np.concatenate([np.full(len(x), i) for i, (x, _) in enumerate(rims)])
    for _ in range(iterations):
        dx, dy = xs - cx, ys - cy
        d = np.maximum(np.hypot(dx, dy), 1e-9)
        resid = d - radii[owner]
        jac = np.zeros((len(xs), 2 + k))
        jac[:, 0], jac[:, 1] = -dx / d, -dy / d
        jac[np.arange(len(xs)), 2 + owner] = -1.0
        step = np.linalg.lstsq(jac, -resid, rcond=None)[0]
        cx, cy, radii = cx + step[0], cy + step[1], radii + step[2:]
        if np.max(np.abs(step)) < 1e-6:
            break
    return (float(cx), float(cy)), tuple(float(r) for r in radii)


def _circle_from_three(x: FloatArray, y: FloatArray) -> tuple[float, float, float] | None:
    (x1, x2, x3), (y1, y2, y3) = x, y
    det = 2.0 * (x1 * (y2 - y3) + x2 * (y3 - y1) + x3 * (y1 - y2))
    if abs(det) < 1e-9:
        return None
    s1, s2, s3 = x1 * x1 + y1 * y1, x2 * x2 + y2 * y2, x3 * x3 + y3 * y3
    cx = (s1 * (y2 - y3) + s2 * (y3 - y1) + s3 * (y1 - y2)) / det
    cy = (s1 * (x3 - x2) + s2 * (x1 - x3) + s3 * (x2 - x1)) / det
    return cx, cy, math.hypot(x1 - cx, y1 - cy)


def ransac_circle(x: FloatArray, y: FloatArray, tol_px: float, trials: int = 300, seed: int = 0
                  ) -> NDArray[np.bool_]:
    """Inlier mask of the circle that most points lie on (within tol_px)."""
    rng = np.random.default_rng(seed)
    n = len(x)
    best = np.zeros(n, dtype=bool)
    if n < 3:
        return best
    for _ in range(trials):
        idx = rng.choice(n, 3, replace=False)
        circle = _circle_from_three(x[idx], y[idx])
        if circle is None:
            continue
        cx, cy, r = circle
        inl = np.abs(np.hypot(x - cx, y - cy) - r) < tol_px
        if inl.sum() > best.sum():
            best = inl
    if best.sum() >= 3:  # one refit on the consensus, then take its inliers
        cx, cy, r = fit_circle(x[best], y[best])
        best = np.abs(np.hypot(x - cx, y - cy) - r) < tol_px
    return best


# --- sampling -------------------------------------------------------------------------------


def _polar(image: NDArray[np.float32], cx: float, cy: float, radii: FloatArray,
           angles: FloatArray) -> NDArray[np.float32]:
    """Bilinear samples of `image` on (angle, radius) rows and columns around (cx, cy)."""
    mx = (cx + radii[None, :] * np.cos(angles)[:, None]).astype(np.float32)
    my = (cy + radii[None, :] * np.sin(angles)[:, None]).astype(np.float32)
    return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _angles(n: int) -> FloatArray:
    return np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)


def ring_energy_terms(small: NDArray[np.float32], cx: float, cy: float, r_max: float
                      ) -> FloatArray:
    """Per radius r = 2, 3, ...: r * (step of the azimuth-averaged profile)^2 around (cx, cy).
    Summed up to a radius it is the ring energy: high where sharp rings are centred. The weight
    by radius keeps a small blob (a highlight, a flare) from outweighing a full ring."""
    off_x, off_y = _ring_offsets(int(r_max))
    samples = cv2.remap(small, off_x + np.float32(cx), off_y + np.float32(cy), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REFLECT)
    profile = samples.mean(axis=0).astype(np.float64)
    return np.arange(2.0, len(profile) + 1) * np.diff(profile) ** 2


@functools.lru_cache(maxsize=8)
def _ring_offsets(r_max: int, n_angles: int = 96
                  ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """(angle, radius) sampling offsets for radii 1..r_max-1 (cached: the coarse search calls
    the ring energy thousands of times)."""
    radii = np.arange(1.0, max(r_max, 3))
    angles = _angles(n_angles)
    return ((radii[None, :] * np.cos(angles)[:, None]).astype(np.float32),
            (radii[None, :] * np.sin(angles)[:, None]).astype(np.float32))


def coarse_centers(gray: NDArray[np.uint8], fractions: Sequence[float] = (0.15, 0.22, 0.3, 0.4)
                   ) -> list[tuple[float, float]]:
    """Candidate centres (full-resolution px): the frame's middle, and the best ring-energy
    centre for each radius range (a fraction of the frame's shorter side), searched over the
    middle half of a small copy. Housing rings far out need not share the mirror's centre, so
    several ranges are tried and the fits decide."""
    h, w = gray.shape
    scale = 240.0 / max(h, w)
    small = cv2.resize(gray, (max(round(w * scale), 8), max(round(h * scale), 8)),
                       interpolation=cv2.INTER_AREA).astype(np.float32)
    sh, sw = small.shape
    blurred = [cv2.GaussianBlur(small, (0, 0), s) for s in (3.0, 1.5, 0.8)]
    xs = np.arange(0.25 * sw, 0.75 * sw, 3.0)
    ys = np.arange(0.25 * sh, 0.75 * sh, 3.0)
    limits = [max(int(f * min(sh, sw)) - 2, 1) for f in fractions]
    r_top = max(fractions) * min(sh, sw)
    terms = np.array([[np.cumsum(ring_energy_terms(blurred[0], x, y, r_top)) for x in xs]
                      for y in ys])
    found: list[tuple[float, float]] = [((w - 1) / 2, (h - 1) / 2)]
    for limit in limits:
        r_max = limit + 2.0

        def energy(img: NDArray[np.float32], x: float, y: float, r_max: float = r_max) -> float:
            return float(ring_energy_terms(img, x, y, r_max).sum())

        iy, ix = np.unravel_index(int(np.argmax(terms[:, :, limit - 1])), terms.shape[:2])
        cx, cy = float(xs[ix]), float(ys[iy])
        for img, step in zip(blurred, (1.0, 0.5, 0.25), strict=True):  # hill-climb, finer
            for _ in range(8):
                cands = [(cx + dx * step, cy + dy * step) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
                best = int(np.argmax([energy(img, x, y) for x, y in cands]))
                cx, cy = cands[best]
                if best == 4:
                    break
        c = ((cx + 0.5) / scale - 0.5, (cy + 0.5) / scale - 0.5)
        if all(math.hypot(c[0] - o[0], c[1] - o[1]) > 0.01 * max(h, w) for o in found):
            found.append(c)
    return found


# --- the band and the rims ------------------------------------------------------------------


@dataclass(frozen=True)
class _Profiles:
    radii_px: FloatArray       # full-resolution radius of each profile sample
    texture: FloatArray        # T(r): median over azimuth of the azimuthal high-pass
    sharpness: FloatArray      # E(r): median over azimuth of |dI/dr|, grey levels per px


def radial_profiles(work: NDArray[np.float32], scale: float, cx: float, cy: float
                    ) -> _Profiles:
    """T(r) and E(r) around a full-resolution centre, sampled on the working copy."""
    h, w = work.shape
    radii = np.arange(0.0, 0.5 * math.hypot(h, w), 1.0)
    angles = _angles(720)
    # Keep the radii whose circle lies mostly inside the frame: the reflected border is not
    # image content (a rim may still be cropped by the frame's edge in places).
    x = cx * scale + radii[None, :] * np.cos(angles)[:, None]
    y = cy * scale + radii[None, :] * np.sin(angles)[:, None]
    inside = ((x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)).mean(axis=0)
    radii = radii[: max(int(np.argmax(inside < 0.75)) if (inside < 0.75).any() else len(radii),
                        16)]
    polar = _polar(work, cx * scale, cy * scale, radii, angles)
    wrapped = np.concatenate([polar[-8:], polar, polar[:8]])  # azimuth wraps round
    highpass = polar - cv2.blur(wrapped, (1, 15))[8:-8]
    texture = np.median(np.abs(highpass), axis=0)
    grad = np.zeros_like(polar)
    grad[:, 1:-1] = np.abs(polar[:, 2:] - polar[:, :-2]) / 2
    sharpness = np.median(grad, axis=0) * scale
    return _Profiles(radii / scale, texture.astype(np.float64), sharpness.astype(np.float64))


def textured_band(p: _Profiles) -> tuple[float, float] | None:
    """(r_inner, r_outer) estimates (px): the widest run of radii whose texture lies above a
    fifth of the way from the smooth rings' texture level to the scene's."""
    t = np.convolve(p.texture, np.ones(5) / 5, mode="same")
    valid = p.radii_px > 4.0
    lo, hi = np.percentile(t[valid], [10, 90])
    if hi <= 1.5 * lo + 0.2:
        return None
    above = (t > lo + 0.2 * (hi - lo)) & valid
    runs, start = [], None
    for i, a in enumerate(np.append(above, False)):
        if a and start is None:
            start = i
        elif not a and start is not None:
            runs.append((start, i - 1))
            start = None
    # Close short gaps (a dark band of the scene) relative to the radius.
    merged: list[list[int]] = []
    for s, e in runs:
        if merged and p.radii_px[s] - p.radii_px[merged[-1][1]] < 0.04 * p.radii_px[s]:
            merged[-1][1] = e
        else:
            merged.append([s, e])
    if not merged:
        return None
    s, e = max(merged, key=lambda run: p.radii_px[run[1]] - p.radii_px[run[0]])
    return float(p.radii_px[s]), float(p.radii_px[e])


def snap_to_edge(p: _Profiles, lo_px: float, hi_px: float, textured_inside: bool
                 ) -> float | None:
    """The rim in [lo_px, hi_px]: of the full-circle edges there (local maxima of E(r) at least
    a quarter of the strongest), the one across which the texture drops most from the band's
    side to the other, times its sharpness. A bezel or housing edge just outside the rim is as
    sharp, but smooth on both sides."""
    idx = np.flatnonzero((p.radii_px >= lo_px) & (p.radii_px <= hi_px))
    if idx.size == 0:
        return None
    e = p.sharpness
    peaks = [i for i in idx if 0 < i < len(e) - 1 and e[i] >= e[i - 1] and e[i] >= e[i + 1]]
    peaks = [i for i in peaks if e[i] >= 0.25 * e[idx].max()]
    if not peaks:
        return float(p.radii_px[idx[int(np.argmax(e[idx]))]])
    step = p.radii_px[1] - p.radii_px[0]

    def score(i: int) -> float:
        d = max(2, int(round(max(2.0, 0.01 * p.radii_px[i]) / step)))
        t_in = p.texture[max(i - d, 0)]
        t_out = p.texture[min(i + d, len(e) - 1)]
        drop = (t_in - t_out) if textured_inside else (t_out - t_in)
        return e[i] * max(drop, 1e-3)

    return float(p.radii_px[max(peaks, key=score)])


def rims_from_profiles(p: _Profiles) -> tuple[float, float] | None:
    """(r_inner, r_outer) px: the rims at the ends of the textured band. A rim may sit a little
    outside the band (the texture measure is blurred by the rim's own edge) or inside it (a
    dim, smooth part of the scene next to it): RIM_REACH_OUT and RIM_REACH_BAND."""
    band = textured_band(p)
    if band is None:
        return None
    b_in, b_out = band
    r_in = snap_to_edge(p, b_in - max(3.0, RIM_REACH_OUT * b_in), b_in * (1 + RIM_REACH_BAND),
                        textured_inside=False)
    r_out = snap_to_edge(p, b_out * (1 - RIM_REACH_BAND), b_out + max(3.0, RIM_REACH_OUT * b_out),
                         textured_inside=True)
    if r_in is None or r_out is None or r_out <= 1.1 * r_in:
        return None
    return r_in, r_out


def spoke_edges(smooth: NDArray[np.float32], cx: float, cy: float, radius: float,
                half_window_px: float, n_spokes: int = N_SPOKES) -> tuple[FloatArray, FloatArray]:
    """Per spoke, the strongest radial edge within radius +- half_window_px (sub-pixel).
    Returns the edge points (x, y) in full-resolution px."""
    step = 0.5
    radii = np.arange(max(radius - half_window_px, 1.0), radius + half_window_px + step, step)
    angles = _angles(n_spokes)
    prof = _polar(smooth, cx, cy, radii, angles).astype(np.float64)
    grad = np.abs(np.gradient(prof, step, axis=1))
    grad[:, :2] = grad[:, -2:] = 0.0
    k = np.argmax(grad, axis=1)
    rows = np.arange(n_spokes)
    k = np.clip(k, 1, len(radii) - 2)
    g0, g1, g2 = grad[rows, k - 1], grad[rows, k], grad[rows, k + 1]
    denom = g0 - 2 * g1 + g2
    offset = np.where(np.abs(denom) > 1e-9, 0.5 * (g0 - g2) / np.where(denom == 0, 1, denom), 0)
    r = radii[k] + np.clip(offset, -1, 1) * step
    return cx + r * np.cos(angles), cy + r * np.sin(angles)


def _rim_points(smooth: NDArray[np.float32], cx: float, cy: float, radius: float,
                half_window_px: float) -> RimPoints:
    x, y = spoke_edges(smooth, cx, cy, radius, half_window_px)
    tol = max(1.0, 0.004 * radius)
    return RimPoints(x, y, ransac_circle(x, y, tol))


def _fit_from_points(inner: RimPoints, outer: RimPoints) -> AnnulusFit:
    xi, yi = inner.x_px[inner.inlier], inner.y_px[inner.inlier]
    xo, yo = outer.x_px[outer.inlier], outer.y_px[outer.inlier]
    (cx, cy), (ri, ro) = fit_concentric_circles([(xi, yi), (xo, yo)])
    ci, co = fit_circle(xi, yi), fit_circle(xo, yo)
    return AnnulusFit(
        cx, cy, ri, ro,
        AnnulusResiduals(
            rms_inner_px=float(np.sqrt(np.mean((np.hypot(xi - cx, yi - cy) - ri) ** 2))),
            rms_outer_px=float(np.sqrt(np.mean((np.hypot(xo - cx, yo - cy) - ro) ** 2))),
            inlier_fraction_inner=float(inner.inlier.mean()),
            inlier_fraction_outer=float(outer.inlier.mean()),
            concentricity_px=math.hypot(ci[0] - co[0], ci[1] - co[1]),
        ),
    )


def _check_plausible(fit: AnnulusFit, shape: tuple[int, int]) -> str | None:
    h, w = shape
    r = fit.residuals
    found = min(r.inlier_fraction_inner, r.inlier_fraction_outer)
    if found < MIN_INLIER_FRACTION:
        return f"a rim was found on only {100 * found:.0f}% of the spokes"
    ratio = fit.radius_inner_px / fit.radius_outer_px
    if not RADIUS_RATIO_RANGE[0] <= ratio <= RADIUS_RATIO_RANGE[1]:
        return f"inner/outer radius ratio {ratio:.2f} is implausible"
    if not (0 <= fit.center_x_px < w and 0 <= fit.center_y_px < h):
        return "the fitted centre lies outside the frame"
    return None


@dataclass(frozen=True)
class _Prepared:
    smooth: NDArray[np.float32]    # full resolution, lightly blurred (for the spokes)
    work: NDArray[np.float32]      # working copy (at most ~1300 px) for the profiles
    scale: float


def _prepare(gray: NDArray[np.uint8]) -> _Prepared:
    h, w = gray.shape
    img = gray.astype(np.float32)
    scale = min(1.0, 1300.0 / max(h, w))
    work = img if scale == 1.0 else cv2.resize(img, (round(w * scale), round(h * scale)),
                                               interpolation=cv2.INTER_AREA)
    return _Prepared(cv2.GaussianBlur(img, (0, 0), 1.2), cv2.GaussianBlur(work, (0, 0), 1.0),
                     scale)


def _refine(prep: _Prepared, cx: float, cy: float, r_in: float, r_out: float,
            shape: tuple[int, int], windows: Sequence[float]) -> _FrameFit | None:
    """Spoke edges + RANSAC around the current estimate, one round per window (a fraction of
    the radius searched either side of each rim)."""
    result = None
    for i, window in enumerate(windows):
        inner = _rim_points(prep.smooth, cx, cy, r_in, max(3.0, window * r_in))
        outer = _rim_points(prep.smooth, cx, cy, r_out, max(3.0, window * r_out))
        if inner.inlier.sum() < 8 or outer.inlier.sum() < 8:
            return None
        fit = _fit_from_points(inner, outer)
        # Early rounds may start far off; only the last one has to be convincing.
        if i == len(windows) - 1 and _check_plausible(fit, shape) is not None:
            return None
        cx, cy, r_in, r_out = fit.center_x_px, fit.center_y_px, fit.radius_inner_px, \
            fit.radius_outer_px
        r = fit.residuals
        result = _FrameFit(fit, inner, outer,
                           quality=min(r.inlier_fraction_inner, r.inlier_fraction_outer))
    return result


def _contrast_problem(gray: NDArray[np.uint8]) -> str | None:
    lo, hi = np.percentile(gray[::4, ::4], [1, 99])
    if hi - lo < MIN_CONTRAST:
        return (f"the frame is too dark or flat (grey levels {lo:.0f}..{hi:.0f}, need a spread "
                f"of {MIN_CONTRAST:.0f})")
    return None


def _fit_frame(gray: NDArray[np.uint8]) -> _FrameFit:
    problem = _contrast_problem(gray)
    if problem:
        raise AnnulusNotFound(problem)
    prep = _prepare(gray)
    best: _FrameFit | None = None
    tried: list[tuple[float, float]] = []
    for cx, cy in coarse_centers(gray):
        if best is not None and best.quality >= GOOD_ENOUGH_FRACTION:
            break  # rims found all round: the other candidates cannot do better
        if any(math.hypot(cx - x, cy - y) < 0.01 * max(gray.shape) for x, y in tried):
            continue  # an earlier candidate's fit already ended here
        # Wide windows first (the coarse centre may be some px off), then the band and rims
        # again around the fitted centre, where the profiles are sharp, with narrow windows.
        cand: _FrameFit | None = None
        for windows in ((0.06, 0.03), (0.01, 0.01)):
            rims = rims_from_profiles(radial_profiles(prep.work, prep.scale, cx, cy))
            if rims is None:
                cand = None
                break
            cand = _refine(prep, cx, cy, rims[0], rims[1], gray.shape, windows)
            if cand is None:
                break
            cx, cy = cand.fit.center_x_px, cand.fit.center_y_px
        tried.append((cx, cy))
        if cand is not None and (best is None or cand.quality > best.quality):
            best = cand
    if best is None:
        raise AnnulusNotFound("no textured ring between two circular edges was found")
    return best


def _as_gray(frame: NDArray) -> NDArray[np.uint8]:
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
        raise AnnulusNotFound("frames must be uint8 images")
    gray = to_gray(frame)
    if min(gray.shape) < 32:
        raise AnnulusNotFound(f"the frame is too small ({gray.shape[1]} x {gray.shape[0]} px)")
    return np.ascontiguousarray(gray)


def fit_annulus(frame: NDArray) -> AnnulusFit:
    """Centre and rims of one uint8 gray or BGR frame; AnnulusNotFound says why it failed."""
    return _fit_frame(_as_gray(frame)).fit


@dataclass(frozen=True)
class FrameOutcome:
    """What happened to one frame of a multi-frame fit."""

    index: int
    used: bool
    reason: str                    # "" for a used frame
    fit: AnnulusFit | None


def fit_annulus_frames(frames: Sequence[NDArray]) -> tuple[AnnulusFit, list[FrameOutcome]]:
    """One annulus from several frames of the same camera.

    Frames that fail on their own (dark, flat, no rims) or whose fit disagrees with the median
    of the others (centre off by more than max(2 px, 1% of the outer radius), a radius off by
    more than 2%) are rejected; the concentric circles are then fitted to the pooled inlier
    points of the frames kept.
    """
    if not frames:
        raise AnnulusNotFound("no frames given")
    shapes = {np.asarray(f).shape[:2] for f in frames}
    if len(shapes) > 1:
        raise AnnulusNotFound(f"frames differ in size: {sorted(shapes)}")
    fits: list[_FrameFit | None] = []
    reasons: list[str] = []
    for frame in frames:
        try:
            fits.append(_fit_frame(_as_gray(frame)))
            reasons.append("")
        except AnnulusNotFound as e:
            fits.append(None)
            reasons.append(str(e))
    ok = [i for i, f in enumerate(fits) if f is not None]
    if not ok:
        raise AnnulusNotFound(reasons[0] if len(frames) == 1 else
                              f"no annulus in any of the {len(frames)} frames ({reasons[0]})")
    params = np.array([[fits[i].fit.center_x_px, fits[i].fit.center_y_px,  # type: ignore[union-attr]
                        fits[i].fit.radius_inner_px, fits[i].fit.radius_outer_px]  # type: ignore[union-attr]
                       for i in ok])
    med = np.median(params, axis=0)
    center_tol = max(2.0, 0.01 * med[3])
    used = []
    for i, p in zip(ok, params, strict=True):
        off = math.hypot(p[0] - med[0], p[1] - med[1])
        rad = max(abs(p[2] / med[2] - 1), abs(p[3] / med[3] - 1))
        if off > center_tol:
            reasons[i] = f"centre {off:.1f} px from the median of the frames"
        elif rad > 0.02:
            reasons[i] = f"a radius {100 * rad:.1f}% from the median of the frames"
        else:
            used.append(i)
    inner = _pool([fits[i].inner for i in used])  # type: ignore[union-attr]
    outer = _pool([fits[i].outer for i in used])  # type: ignore[union-attr]
    pooled = _fit_from_points(inner, outer)
    spread = max(math.hypot(fits[i].fit.center_x_px - pooled.center_x_px,  # type: ignore[union-attr]
                            fits[i].fit.center_y_px - pooled.center_y_px)  # type: ignore[union-attr]
                 for i in used)
    res = pooled.residuals
    fit = AnnulusFit(
        pooled.center_x_px, pooled.center_y_px, pooled.radius_inner_px, pooled.radius_outer_px,
        AnnulusResiduals(res.rms_inner_px, res.rms_outer_px, res.inlier_fraction_inner,
                         res.inlier_fraction_outer, res.concentricity_px,
                         frames_used=len(used), frames_rejected=len(frames) - len(used),
                         center_spread_px=spread),
    )
    outcomes = [FrameOutcome(i, i in used, reasons[i], fits[i].fit if fits[i] else None)
                for i in range(len(frames))]
    return fit, outcomes


def _pool(rims: Sequence[RimPoints]) -> RimPoints:
    return RimPoints(np.concatenate([r.x_px for r in rims]), np.concatenate([r.y_px for r in rims]),
                     np.concatenate([r.inlier for r in rims]))


# Evidence that a frame shows rims where a calibration puts them. The spoke search alone is no
# evidence: with its narrow windows, the strongest edge of plain scene texture or of noise lands
# within tolerance of any circle on 45-49% of the spokes (measured on rim-less full-disc SITL
# renders and on uniform noise), above MIN_INLIER_FRACTION. A rim is an edge that goes all the
# way round *and* separates the textured band from a smooth ring, so both are measured.
# Measured (tests/calibrate/rim_contrast_table.py, docs/calibrate.md): the real Kogeto frame's
# rims 1.97 (inner) and 3.80 (outer), SITL donuts 4.0-42; SITL full-disc renders and the real
# frame checked at circles inside its band at most 1.69 for one rim (never both above 1.5),
# 1.56 for the geometric mean of both.
MIN_RIM_CONTRAST = 1.5       # each rim
MIN_ANNULUS_CONTRAST = 2.0   # geometric mean of both rims
RIM_EDGE_WINDOW = 0.02       # the rim's edge is looked for within +-2% of its radius (>= 2 px)
RIM_TEXTURE_GUARD = 0.015    # texture is compared 1.5%..7.5% of the radius either side
RIM_TEXTURE_SPAN = 0.06
# A calibration disagrees with the frame beyond the tolerances of a multi-frame fit.
CHECK_CENTER_TOL_FRACTION = 0.01   # of the outer radius, at least 2 px
CHECK_RADIUS_TOL_FRACTION = 0.02


@dataclass(frozen=True)
class RimEvidence:
    """How clearly one rim shows at a given radius (ratios; about 1 where there is no rim)."""

    edge_contrast: float      # E(r) at the rim over E(r)'s median inside the band
    texture_contrast: float   # T(r) on the band's side over T(r) on the other side

    @property
    def contrast(self) -> float:
        """The rim contrast: geometric mean of the two (a smooth sky next to the inner rim
        gives no texture drop, but a strong edge)."""
        return math.sqrt(max(self.edge_contrast, 0.0) * max(self.texture_contrast, 0.0))


def _median_between(radii: FloatArray, values: FloatArray, lo: float, hi: float) -> float | None:
    keep = (radii >= lo) & (radii <= hi)
    return float(np.median(values[keep])) if keep.any() else None


def _ratio(num: float, den: float) -> float:
    return 0.0 if num <= 0.0 else num / max(den, 1e-6)


def rim_evidence(p: _Profiles, radius_inner_px: float, radius_outer_px: float
                 ) -> tuple[RimEvidence, RimEvidence]:
    """(inner, outer) evidence at the given radii, from profiles around the given centre.
    Where the far side of a rim lies outside the frame its texture contrast is 1 (unknown)."""
    width = radius_outer_px - radius_inner_px
    base = _median_between(p.radii_px, p.sharpness, radius_inner_px + 0.1 * width,
                           radius_outer_px - 0.1 * width) or 0.0
    found = []
    for radius, band_side in ((radius_inner_px, 1.0), (radius_outer_px, -1.0)):
        reach = max(2.0, RIM_EDGE_WINDOW * radius)
        near = np.abs(p.radii_px - radius) <= reach
        edge = float(p.sharpness[near].max()) if near.any() else 0.0

        def texture(side: float, radius: float = radius) -> float | None:
            a = radius * (1 + side * RIM_TEXTURE_GUARD)
            b = radius * (1 + side * (RIM_TEXTURE_GUARD + RIM_TEXTURE_SPAN))
            return _median_between(p.radii_px, p.texture, min(a, b), max(a, b))

        band, other = texture(band_side), texture(-band_side)
        tex = 1.0 if band is None or other is None else _ratio(band, other)
        found.append(RimEvidence(_ratio(edge, base), tex))
    return found[0], found[1]


@dataclass(frozen=True)
class AnnulusCheck:
    """A given calibration against the rims found on a frame near it."""

    center_offset_px: float          # fresh fit's centre minus the calibration's, as a distance
    radius_inner_error_px: float     # fresh fit minus calibration
    radius_outer_error_px: float
    rms_inner_px: float              # RMS distance of the rim points from the calibration's circles
    rms_outer_px: float
    inlier_fraction_inner: float
    inlier_fraction_outer: float
    rim_contrast_inner: float        # RimEvidence.contrast at the calibration's circles
    rim_contrast_outer: float
    radius_inner_px: float           # the calibration's, for the tolerances
    radius_outer_px: float

    def as_dict(self) -> dict[str, float]:
        return {k: round(float(v), 4) for k, v in self.__dict__.items()
                if k not in ("radius_inner_px", "radius_outer_px")}

    def problems(self) -> list[str]:
        """What is wrong, in words: absent evidence first (then the offsets mean nothing)."""
        missing = [f"no {name} rim at the calibration's circle (rim contrast {c:.2f}, need "
                   f"{MIN_RIM_CONTRAST:g})"
                   for name, c in (("inner", self.rim_contrast_inner),
                                   ("outer", self.rim_contrast_outer)) if c < MIN_RIM_CONTRAST]
        both = math.sqrt(self.rim_contrast_inner * self.rim_contrast_outer)
        if not missing and both < MIN_ANNULUS_CONTRAST:
            missing.append(f"the rims are too faint to be an annulus (rim contrast {both:.2f} "
                           f"for both, need {MIN_ANNULUS_CONTRAST:g})")
        found = min(self.inlier_fraction_inner, self.inlier_fraction_outer)
        if found < MIN_INLIER_FRACTION:
            missing.append(f"a rim was found on only {100 * found:.0f}% of the spokes "
                           f"(need {100 * MIN_INLIER_FRACTION:.0f}%)")
        if missing:
            return missing
        wrong = []
        center_tol = max(2.0, CHECK_CENTER_TOL_FRACTION * self.radius_outer_px)
        if self.center_offset_px > center_tol:
            wrong.append(f"the rims' centre is {self.center_offset_px:.1f} px from the "
                         f"calibration's (tolerance {center_tol:.1f} px)")
        for name, error, radius in (
                ("inner", self.radius_inner_error_px, self.radius_inner_px),
                ("outer", self.radius_outer_error_px, self.radius_outer_px)):
            tol = max(1.0, CHECK_RADIUS_TOL_FRACTION * radius)
            if abs(error) > tol:
                wrong.append(f"the {name} rim is {error:+.1f} px from the calibration's radius "
                             f"(tolerance {tol:.1f} px)")
        return wrong


def check_annulus(frame: NDArray, center_x_px: float, center_y_px: float,
                  radius_inner_px: float, radius_outer_px: float) -> AnnulusCheck:
    """Find the rims near a calibration's circles on `frame` and measure the calibration, with
    the evidence that there are rims at all (AnnulusCheck.problems says what is wrong)."""
    gray = _as_gray(frame)
    problem = _contrast_problem(gray)
    if problem:
        raise AnnulusNotFound(problem)
    prep = _prepare(gray)
    profiles = radial_profiles(prep.work, prep.scale, center_x_px, center_y_px)
    inner_ev, outer_ev = rim_evidence(profiles, radius_inner_px, radius_outer_px)
    # Start from the rims the profiles show near the calibration's circles (the strongest edge
    # near a rim may be a bezel's), then narrow windows so that the search cannot jump to it.
    rims = rims_from_profiles(profiles)
    if rims is None or abs(rims[0] / radius_inner_px - 1) > 0.05 or \
            abs(rims[1] / radius_outer_px - 1) > 0.05:
        rims = (radius_inner_px, radius_outer_px)
    fresh = _refine(prep, center_x_px, center_y_px, rims[0], rims[1], gray.shape,
                    windows=(0.015, 0.01, 0.01, 0.01))
    if fresh is None:
        raise AnnulusNotFound("no rims near the calibration's circles on this frame")

    def rms(rim: RimPoints, radius: float) -> float:
        x, y = rim.x_px[rim.inlier], rim.y_px[rim.inlier]
        return float(np.sqrt(np.mean((np.hypot(x - center_x_px, y - center_y_px) - radius) ** 2)))

    f = fresh.fit
    return AnnulusCheck(
        center_offset_px=math.hypot(f.center_x_px - center_x_px, f.center_y_px - center_y_px),
        radius_inner_error_px=f.radius_inner_px - radius_inner_px,
        radius_outer_error_px=f.radius_outer_px - radius_outer_px,
        rms_inner_px=rms(fresh.inner, radius_inner_px),
        rms_outer_px=rms(fresh.outer, radius_outer_px),
        inlier_fraction_inner=f.residuals.inlier_fraction_inner,
        inlier_fraction_outer=f.residuals.inlier_fraction_outer,
        rim_contrast_inner=inner_ev.contrast,
        rim_contrast_outer=outer_ev.contrast,
        radius_inner_px=radius_inner_px,
        radius_outer_px=radius_outer_px,
    )
