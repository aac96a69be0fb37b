"""Homing by view (issue 16): the learning flight's views decide the last metre and the arrival,
where the network cannot.

The network's home-vector field has a sink a few decimetres from the nest (the learning
flight's views near the nest are few and one-sided), and its confidence collapses there, so
neither its bearing nor its confidence can say "home". The stored views can (Zeil et al. 2003:
the rotational image difference, RIDF, grows with the distance between two views). Per look:

- the nest ratio: the RIDF minimum against the view taken at the nest, in units of D1, the
  median difference of the learning flight's views about 1 m from the nest (`calibrate`);
- nest ratio <= `arrive_ratio`: home (a changed light only raises it, so it never fires
  falsely);
- nest ratio <= `near_ratio` (about half a metre out), or the best match within
  `near_match_m` and the *light-corrected* nest ratio <= `near_ratio`: the look is
  *localised* against the stored views within `anchor_radius_m` of the nest: the point whose
  distances to them best explain the look's differences to them, through the
  difference-vs-distance profile of the learning flight's own pairs of views
  (`difference_profile`, `localise`) and one light factor per look (issue 17: a moved sun or
  an overcast sky scales the look's correlations with every stored view alike; the factor
  taken out of the nest difference gives the light-corrected ratio). The look's nest fix is
  paired with the previous look's when that was seen with the opposite gaze, which cancels
  the body-frame shift of a decentred camera; the step goes straight to the (paired) fix
  with the gaze turned round, so that the next look pairs; a paired fix within `arrive_m`
  is home;
- farther out: the network's bearing (`--method perfect-memory`: the best-matching stored
  view's home direction), with a step of `far_fraction` of that view's distance from the
  nest (an adaptive step, at least --step-m); where the network is unsure (below
  --min-confidence), or differs from the best match by more than `veto_deg` (45 deg; a
  changed light turns the network's bearing, not the best match's), the best match's home
  direction.

What it gains over the paper's loop, in SITL campaigns and in closed loops over forest seeds
1-3: docs/homing.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.formats.view_memory import ViewMemory, ViewMemoryError
from homing.deploy.ridf import References, best_turn, references, ridf, view_code
from homing.deploy.view_memory import best_match, nest_difference


@dataclass(frozen=True)
class ViewCalibration:
    """The nest difference of the learning flight's views about 1 m from the nest."""

    d1: float
    views: int


def calibrate(memory: ViewMemory, band_m: tuple[float, float] = (0.7, 1.3),
              profile: DifferenceProfile | None = None) -> ViewCalibration:
    """D1 from the views 0.7-1.3 m from the nest; a flight with none there (a coarse grid)
    falls back to `profile` at 1 m (interpolated between its bins), views = 0."""
    nest = memory.nest_index()
    d = memory.distances_m
    use = (d >= band_m[0]) & (d <= band_m[1])
    if not use.any():
        if profile is not None:
            return ViewCalibration(float(profile.at(np.asarray(1.0))), 0)
        raise ViewMemoryError(f"view memory: no view {band_m[0]}-{band_m[1]} m from the nest "
                              f"to scale the nest difference by")
    _, diffs = best_turn(ridf(memory.codes[nest], memory.codes[use]))
    return ViewCalibration(float(np.median(diffs)), int(use.sum()))


# --- localisation against the stored views near the nest ---------------------------------------


@dataclass(frozen=True)
class DifferenceProfile:
    """How the RIDF minimum between two views grows with the distance between them, from
    the learning flight's pairs of views (median per distance bin, made non-decreasing);
    `at(r)` interpolates it (linearly to 0 at r = 0 below the first bin)."""

    r_m: NDArray[np.float64]
    difference: NDArray[np.float64]

    def at(self, r: NDArray) -> NDArray[np.float64]:
        return np.interp(r, np.r_[0.0, self.r_m], np.r_[0.0, self.difference])


def difference_profile(memory: ViewMemory, max_r_m: float = 2.0, bin_m: float = 0.1,
                       anchors: NDArray | None = None) -> DifferenceProfile:
    """The profile of the pairs among `anchors` (default: the views within `max_r_m` of the
    nest) at most `max_r_m` apart, in `bin_m` bins of at least two pairs."""
    idx = np.flatnonzero(memory.distances_m <= max_r_m) if anchors is None else anchors
    r_all, d_all = [], []
    for a in idx:
        others = idx[idx > a]
        if len(others) == 0:
            continue
        r = np.hypot(*(memory.offsets_ne_m[others] - memory.offsets_ne_m[a]).T)
        use = others[r <= max_r_m]
        if len(use) == 0:
            continue
        _, diffs = best_turn(ridf(memory.codes[a], memory.codes[use]))
        r_all.append(r[r <= max_r_m])
        d_all.append(diffs)
    if not r_all:
        raise ViewMemoryError("view memory: no pairs of views to build a difference profile")
    r, d = np.concatenate(r_all), np.concatenate(d_all)
    edges = np.arange(0.0, max_r_m + bin_m, bin_m)
    centres, medians = [], []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = (r >= lo) & (r < hi)
        if sel.sum() >= 2:
            centres.append(float(np.median(r[sel])))
            medians.append(float(np.median(d[sel])))
    if not centres:
        raise ViewMemoryError(f"view memory: too few pairs of views within {max_r_m} m of each "
                              f"other for a difference profile")
    return DifferenceProfile(np.asarray(centres), np.maximum.accumulate(np.asarray(medians)))


@dataclass(frozen=True)
class Localised:
    """Where a look was taken relative to the nest (north, east), the fit's RMS residual
    (in correlation units), and the look's light factor: how much the light scaled its
    correlations with the stored views (1: the learning flight's light)."""

    offset_ne: NDArray[np.float64]
    rms: float
    factor: float


def correlation(difference: NDArray | float) -> NDArray[np.float64]:
    """A normalised code's RMS difference as a correlation: |a - b|^2 / n = 2 (1 - corr)."""
    return 1.0 - np.square(np.asarray(difference, dtype=np.float64)) / 2.0


def localise(code: NDArray, memory: ViewMemory, anchors: NDArray, profile: DifferenceProfile,
             search_m: float = 1.5, coarse_m: float = 0.1, fine_m: float = 0.02,
             anchor_refs: References | None = None) -> Localised:
    """Where the look was taken: the point whose distances to the anchor views best explain
    the look's differences to them, through the profile and one light factor per look. A
    changed light (a moved sun, an overcast sky) scales every correlation of the look with
    the stored views alike, corr = factor * corr_profile(r): measured on forest seed 1, at
    the nest and 0.5 m out the factor is 0.83 under `field` and `evening` and 0.90 under
    `overcast`, and an additive offset on the differences misplaced a look at the nest by
    1.2 m (field) where this model misplaces it by 0.15 m (docs/homing.md). A coarse grid
    over +-search_m, then a fine one around its best point."""
    _, diffs = best_turn(ridf(code, memory.codes[anchors] if anchor_refs is None
                              else anchor_refs))
    return fit_position(diffs, memory.offsets_ne_m[anchors], profile, search_m, coarse_m,
                        fine_m)


def fit_position(diffs: NDArray, anchor_ne: NDArray, profile: DifferenceProfile,
                 search_m: float = 1.5, coarse_m: float = 0.1, fine_m: float = 0.02
                 ) -> Localised:
    """`localise` on a look's differences to anchor views at `anchor_ne` (M x 2)."""
    rho = correlation(diffs)
    off = np.asarray(anchor_ne, dtype=np.float64)

    def best(centre: NDArray, half_m: float, step_m: float) -> Localised:
        span = np.arange(-half_m, half_m + 1e-9, step_m)
        gn, ge = np.meshgrid(centre[0] + span, centre[1] + span, indexing="ij")
        cands = np.stack([gn.ravel(), ge.ravel()], axis=1)
        r = np.hypot(cands[:, None, 0] - off[None, :, 0], cands[:, None, 1] - off[None, :, 1])
        model = correlation(profile.at(r))
        factor = (model * rho[None, :]).sum(axis=1) / np.maximum((model * model).sum(axis=1),
                                                                 1e-12)
        cost = ((rho[None, :] - factor[:, None] * model) ** 2).mean(axis=1)
        i = int(np.argmin(cost))
        return Localised(cands[i], float(np.sqrt(cost[i])), float(factor[i]))

    return best(best(np.zeros(2), search_m, coarse_m).offset_ne, coarse_m, fine_m)


def light_corrected_ratio(nest_diff: float, factor: float, d1: float) -> float:
    """The nest difference with the look's light factor taken out, in units of D1: what it
    would have been under the learning flight's light (0 when the factor explains it all)."""
    rho = float(correlation(nest_diff)) / max(factor, 1e-6)
    return math.sqrt(max(0.0, 2.0 * (1.0 - rho))) / d1


@dataclass(frozen=True)
class NestFix:
    """A near-home look's estimate of the nest in the local frame, and the gaze it was seen
    at. A camera whose annulus centre is off by a few pixels (`field`: 3.6 px of 1080)
    shifts every look's position by the same vector in the body frame (0.16 m on seed 1),
    so two fixes seen with opposite gazes average it out."""

    gaze_yaw_rad: float
    nest_ne: tuple[float, float]
    home: bool = False          # paired with the look before, it placed the vehicle at the nest


@dataclass(frozen=True)
class RefineConfig:
    arrive_ratio: float = 0.33      # nest ratio at most this: home
    near_ratio: float = 0.7         # nest ratio at most this: localise against the views
    arrive_m: float = 0.08          # a paired nest fix this close: home
    near_match_m: float = 0.75      # or the best match this close and the light-corrected
                                    # nest ratio at most near_ratio: localise
    pair_turn_deg: float = 135.0    # two nest fixes pair when their gazes differ this much
    pair_agree_m: float = 0.4       # ... and agree this closely (twice a decentred shift)
    max_near_step_m: float = 0.5
    anchor_radius_m: float = 1.5    # the stored views a look is localised against
    nest_view_m: float = 0.1        # the memory must hold a view this close to the nest
    far_fraction: float = 0.5       # far out, step this fraction of the distance estimate
    max_far_step_m: float = 0.9     # under the bridge's 1 m step limit
    veto_deg: float | None = 45.0   # far out, the best match's direction instead of the
                                    # network's when the two differ by more than this
                                    # (None: never; docs/homing.md, "Under other light")

    def __post_init__(self) -> None:
        if not 0 < self.arrive_ratio < self.near_ratio:
            raise ValueError(f"refine: need 0 < arrive_ratio < near_ratio, got "
                             f"{self.arrive_ratio}, {self.near_ratio}")
        if not (self.arrive_m > 0 and self.max_near_step_m > 0 and self.anchor_radius_m > 0
                and 0 < self.far_fraction <= 1 and self.max_far_step_m > 0
                and self.near_match_m >= 0 and 0 < self.pair_turn_deg <= 180
                and self.pair_agree_m > 0
                and (self.veto_deg is None or 0 <= self.veto_deg <= 180)):
            raise ValueError("refine: distances and fractions must be positive")


@dataclass(frozen=True)
class ViewHoming:
    """What a look needs to be decided by view: the memory, its scales and the rules."""

    memory: ViewMemory
    calibration: ViewCalibration
    anchors: NDArray[np.int64]
    profile: DifferenceProfile
    config: RefineConfig = field(default_factory=lambda: RefineConfig())
    adaptive_step: bool = True     # False: the fixed --step-m far from home
    far_by_memory: bool = False    # far out the best match's home direction, not the network's
    # the codes prepared once (every look compares with them)
    refs: References = field(init=False, repr=False)
    nest_ref: References = field(init=False, repr=False)
    anchor_refs: References = field(init=False, repr=False)

    def __post_init__(self) -> None:
        refs = references(self.memory.codes)
        object.__setattr__(self, "refs", refs)
        object.__setattr__(self, "nest_ref", refs.take(np.array([self.memory.nest_index()])))
        object.__setattr__(self, "anchor_refs", refs.take(self.anchors))

    @classmethod
    def from_memory(cls, memory: ViewMemory, config: RefineConfig | None = None,
                    adaptive_step: bool = True, far_by_memory: bool = False) -> ViewHoming:
        cfg = config or RefineConfig()
        if not memory.distances_m[memory.nest_index()] <= cfg.nest_view_m:
            raise ViewMemoryError(f"view memory: its view nearest the nest is "
                                  f"{memory.distances_m[memory.nest_index()]:.2f} m from it; "
                                  f"homing by view needs one within {cfg.nest_view_m} m")
        anchors = np.flatnonzero(memory.distances_m <= cfg.anchor_radius_m)
        if len(anchors) < 3:
            raise ViewMemoryError(f"view memory: {len(anchors)} views within "
                                  f"{cfg.anchor_radius_m} m of the nest; localising needs 3")
        profile = difference_profile(memory, anchors=anchors)
        return cls(memory, calibrate(memory, profile=profile), anchors, profile, cfg,
                   adaptive_step, far_by_memory)


@dataclass(frozen=True)
class ViewDecision:
    arrived: bool
    yaw_rad: float
    target_ne: tuple[float, float]
    mode: str                  # "network", "memory", "localised" or "arrived"
    nest_ratio: float
    evidence: dict[str, float]
    fix: NestFix | None = None  # a near-home look's nest fix (the next look pairs with it)


def decide_by_view(view: ViewHoming, panorama: NDArray, here_ne: tuple[float, float],
                   gaze_yaw_rad: float, relative_rad: float, step_m: float,
                   origin_ne: tuple[float, float] | None = None, confident: bool = True,
                   last_fix: NestFix | None = None) -> ViewDecision:
    """One look's decision (module docstring). The look was taken at `here_ne` (local NED
    estimate); a step starts at `origin_ne` (decisions.step_origin's choice; None: here).
    `confident`: the network's answer passed --min-confidence; when it did not, far from home
    the best-matching stored view's home direction stands in for it ("memory"), so that a
    vehicle parked where the network is unsure does not hold for ever. `last_fix`: the
    previous look's nest fix, if it was near home."""
    cfg = view.config
    code = view_code(panorama)
    nest_diff = nest_difference(code, view.memory, view.nest_ref)
    ratio = nest_diff / view.calibration.d1
    here = np.asarray(here_ne, dtype=np.float64)
    start = here if origin_ne is None else np.asarray(origin_ne, dtype=np.float64)
    evidence: dict[str, float] = {"nest_ratio": round(ratio, 4)}
    if ratio <= cfg.arrive_ratio:    # a changed light only raises it: never a false arrival
        return ViewDecision(True, gaze_yaw_rad, (float(here[0]), float(here[1])), "arrived",
                            ratio, evidence)
    match = best_match(code, view.memory, view.refs)
    evidence["match_distance_m"] = round(match.distance_m, 3)
    loc = None
    if ratio <= cfg.near_ratio or match.distance_m <= cfg.near_match_m:
        loc = localise(code, view.memory, view.anchors, view.profile,
                       anchor_refs=view.anchor_refs)
        light = light_corrected_ratio(nest_diff, loc.factor, view.calibration.d1)
        evidence.update(light_factor=round(loc.factor, 4), nest_ratio_light=round(light, 4))
        if min(ratio, light) > cfg.near_ratio:
            loc = None
    if loc is not None:
        return near_home(view, loc, here, start, gaze_yaw_rad, ratio, evidence, last_fix)
    yaw, length, mode = float(cv.wrap_angle(gaze_yaw_rad + relative_rad)), step_m, "network"
    if view.far_by_memory or not confident or vetoed(cfg, relative_rad, match.relative_rad):
        yaw, mode = float(cv.wrap_angle(gaze_yaw_rad + match.relative_rad)), "memory"
    if view.adaptive_step:
        length = float(np.clip(cfg.far_fraction * match.distance_m, step_m,
                               cfg.max_far_step_m))
    target = start + length * np.array([math.cos(yaw), math.sin(yaw)])
    return ViewDecision(False, float(cv.wrap_angle(yaw)), (float(target[0]), float(target[1])),
                        mode, ratio, evidence)


def vetoed(cfg: RefineConfig, network_rad: float, memory_rad: float) -> bool:
    """The best match vetoes the network's bearing (RefineConfig.veto_deg)."""
    return cfg.veto_deg is not None and abs(math.degrees(float(
        cv.wrap_angle(network_rad - memory_rad)))) > cfg.veto_deg


def near_home(view: ViewHoming, loc: Localised, here: NDArray, start: NDArray,
              gaze_yaw_rad: float, ratio: float, evidence: dict[str, float],
              last_fix: NestFix | None) -> ViewDecision:
    """A localised look: its nest fix, averaged with the previous look's when that was seen
    with the opposite gaze (a decentred camera's body-frame shift cancels); home when a
    paired fix lies within arrive_m for the second look running (one pair can still be 0.25 m
    off with a 480 px camera under another light: its estimates fall 15-20 % short of the
    nest's distance). Otherwise a step towards the fix with the gaze turned round, so that the
    next look pairs with this one."""
    cfg = view.config
    fix = NestFix(gaze_yaw_rad, (float(here[0] - loc.offset_ne[0]),
                                 float(here[1] - loc.offset_ne[1])))
    nest = np.asarray(fix.nest_ne)
    paired = False
    if last_fix is not None:
        turn = abs(math.degrees(float(cv.wrap_angle(gaze_yaw_rad - last_fix.gaze_yaw_rad))))
        other = np.asarray(last_fix.nest_ne)
        if turn >= cfg.pair_turn_deg and float(np.hypot(*(other - nest))) <= cfg.pair_agree_m:
            nest, paired = (nest + other) / 2.0, True
    to_nest = nest - here
    dist = float(np.hypot(*to_nest))
    evidence.update(nest_offset_n_m=round(float(-to_nest[0]), 3),
                    nest_offset_e_m=round(float(-to_nest[1]), 3), paired=float(paired),
                    localise_rms=round(loc.rms, 4))
    at_nest = paired and dist <= cfg.arrive_m
    fix = NestFix(fix.gaze_yaw_rad, fix.nest_ne, at_nest)
    if at_nest and last_fix is not None and last_fix.home:
        return ViewDecision(True, gaze_yaw_rad, (float(here[0]), float(here[1])), "arrived",
                            ratio, evidence, fix)
    heading = math.atan2(to_nest[1], to_nest[0])
    target = start + min(dist, cfg.max_near_step_m) * np.array([math.cos(heading),
                                                                math.sin(heading)])
    return ViewDecision(False, float(cv.wrap_angle(gaze_yaw_rad + math.pi)),
                        (float(target[0]), float(target[1])), "localised", ratio, evidence, fix)
