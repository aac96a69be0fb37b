"""deploy/unwarp: raw 1080 x 1080 frame -> 201 x 1800 panorama, per frame, on one thread.

    .venv/bin/python bench/run.py unwarp

Figures (goal for unwarp_1080_ms: at most 1 ms on this machine):
  unwarp_1080_ms          Unwarper (cv2.remap on fixed-point CV_16SC2 maps + interpolation
                          table), BGR input as a camera gives it (includes the grey conversion);
                          baseline: unwarp_naive, per-pixel bilinear numpy, same run
  unwarp_1080_gray_ms     the same on a grey frame (no colour conversion)
  unwarp_1080_float_maps_ms   cv2.remap on float32 maps (what the fixed-point maps replace)
  unwarp_1080_nearest_ms  fixed-point maps with INTER_NEAREST (the floor for a table lookup)
  unwarp_1080_gather_ms   same-run reference (issue 14): a nearest-neighbour gather through
                          the same map in numpy, fancy indexing of the gray frame by precomputed
                          flat indices, one memory read per output pixel
  (each figure is timed on its own with a warm frame, as before: timed in turn, each call
  starts with the others' data in the caches and all of them rise by 20-40%)
  unwarp_1080_whole_frame_ms  the path before issue 14, same run: the whole BGR frame to gray,
                          then the same remap (Unwarper now converts only the window its taps
                          reach; the panoramas are bit-identical)
  unwarp_1080_cv2_threads_ms  unwarp_1080_ms with OpenCV's default thread count (what
                          homing-onboard runs with: it sets none), cv2.getNumberOfCPUs()
  unwarp_1080_attitude_maps_ms  Unwarper.maps(roll, pitch): building the attitude-compensated
                          maps of one look (3 deg roll, -2 deg pitch, 20 deg mount yaw); wall
                          and unwarp_1080_attitude_maps_cpu_ms (process time, for a shared
                          machine); unwarp_1080_attitude_ms: maps + the unwarp through them;
                          baseline: LensModel.tilted_panorama_maps, every pixel's ray turned
  unwarp_1080_float_maps_max_levels  parity of the float32 maps with the fixed-point ones on
                          this (noise) frame: the largest difference, grey levels (the reason
                          the fixed-point maps stay, see deploy/unwarp.py)
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
from _timing import figure, time_ms

from homing.deploy.conventions import level_from_camera
from homing.deploy.lens import LensModel
from homing.deploy.unwarp import Unwarper, to_gray, unwarp_naive

REPEAT = 300
NAIVE_REPEAT = 15
# bearingNet's geometry: rims at 200 and 400 px of a 1024-class frame, here 1080 x 1080.
LENS = LensModel(1080, 1080, 539.5, 539.5, 211.0, 422.0)


def run() -> dict[str, dict]:
    default_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (1080, 1080, 3), dtype=np.uint8)
    gray = to_gray(bgr)
    unwarp = Unwarper(LENS)
    naive = figure(time_ms(lambda: unwarp_naive(LENS, bgr), NAIVE_REPEAT))
    map_x, map_y = LENS.panorama_maps()
    map1, map2 = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
    h, w = gray.shape
    flat = (np.clip(np.rint(map_y), 0, h - 1).astype(np.intp) * w
            + np.clip(np.rint(map_x), 0, w - 1).astype(np.intp))
    float_maps = cv2.remap(gray, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    levels = np.abs(float_maps.astype(int) - unwarp(gray).astype(int)).max()
    cv2.setNumThreads(default_threads)
    threaded = figure(time_ms(lambda: unwarp(bgr), REPEAT, warmup=10))
    cv2.setNumThreads(1)
    return {
        **attitude_figures(bgr),
        "unwarp_1080_cv2_threads_ms": threaded,
        "unwarp_1080_float_maps_max_levels": figure([float(levels)], "level"),
        "unwarp_1080_ms": figure(time_ms(lambda: unwarp(bgr), REPEAT, warmup=10),
                                 baseline=naive["median"]),
        "unwarp_1080_gray_ms": figure(time_ms(lambda: unwarp(gray), REPEAT, warmup=10)),
        "unwarp_1080_float_maps_ms": figure(time_ms(
            lambda: cv2.remap(gray, map_x, map_y, cv2.INTER_LINEAR), REPEAT, warmup=10)),
        "unwarp_1080_nearest_ms": figure(time_ms(
            lambda: cv2.remap(gray, map1, None, cv2.INTER_NEAREST), REPEAT, warmup=10)),
        "unwarp_1080_gather_ms": figure(time_ms(lambda: gray.ravel()[flat], REPEAT, warmup=10)),
        "unwarp_1080_whole_frame_ms": figure(time_ms(
            lambda: cv2.remap(to_gray(bgr), map1, map2, cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE), REPEAT, warmup=10)),
    }


ATTITUDE_REPEAT = 40


def attitude_figures(bgr: np.ndarray) -> dict[str, dict]:
    """The attitude-compensated unwarp's cost per look (maps built per look, no cache)."""
    lens = LENS.with_changes(yaw_offset_deg=20.0)
    unwarp = Unwarper(lens)
    roll, pitch = math.radians(3.0), math.radians(-2.0)
    turn = level_from_camera(roll, pitch, math.radians(20.0)).T
    exact = figure(time_ms(lambda: lens.tilted_panorama_maps(turn), 5))
    unwarp.maps(roll, pitch)   # the node grid, built once per unwarper
    return {
        "unwarp_1080_attitude_maps_ms": figure(time_ms(lambda: unwarp.maps(roll, pitch),
                                                       ATTITUDE_REPEAT, warmup=3),
                                               baseline=exact["median"]),
        "unwarp_1080_attitude_maps_cpu_ms": figure(time_ms(
            lambda: unwarp.maps(roll, pitch), ATTITUDE_REPEAT, warmup=3,
            clock=time.process_time)),
        "unwarp_1080_attitude_ms": figure(time_ms(lambda: unwarp(bgr, roll, pitch),
                                                  ATTITUDE_REPEAT, warmup=3)),
    }
