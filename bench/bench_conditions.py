"""Render time per condition preset (issue 17): raw 1080 frames and 201 x 1800 panoramas.

    .venv/bin/python bench/bench_conditions.py [--frames 20]

Median over --frames frames cycling the six poses of bench_render.py, wall and thread CPU,
with each frame at its own time (wind) and index (noise), a yaw rate of 0.5 rad/s (motion
blur), and for `field+tilt` a roll of 3 and pitch of -4 degrees (the camera following the
vehicle). Prints one JSON object per line.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
from bench_render import POSES

from homing.sitl.conditions import PRESETS, load_conditions
from homing.sitl.render import CameraPose, Renderer, default_lens
from homing.sitl.world import build_world


def _median_ms(fn, frames: int) -> tuple[float, float]:
    wall, cpu = [], []
    for i in range(frames):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn(i)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return 1000 * float(np.median(wall)), 1000 * float(np.median(cpu))


def _measure(r: Renderer, roll: float, pitch: float, frames: int
             ) -> tuple[tuple[float, float], tuple[float, float]]:
    """(raw, panorama) medians (wall, CPU ms) over the poses at this roll and pitch."""

    def pose(i: int) -> CameraPose:
        p = POSES[i % len(POSES)]
        return CameraPose(p.east_m, p.north_m, p.yaw_rad, roll_rad=roll, pitch_rad=pitch)

    r.raw(pose(0), time_s=0.0, yaw_rate_rad_s=0.5)  # maps, sky tables
    r.panorama(pose(0))
    raw = _median_ms(lambda i: r.raw(pose(i), frame_index=i, time_s=i / 15.0,
                                     yaw_rate_rad_s=0.5), frames)
    pano = _median_ms(lambda i: r.panorama(pose(i), time_s=i / 15.0), frames)
    return raw, pano


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=20)
    args = ap.parse_args()
    world = build_world("forest", 1)
    base = Renderer(world, default_lens(1080))
    cases = [(name, name, 0.0, 0.0) for name in PRESETS]
    cases.append(("field+tilt", "field", math.radians(3.0), math.radians(-4.0)))
    for label, name, roll, pitch in cases:
        conditions = load_conditions(name)
        # the scene only depends on the light: share clear's where it is the same
        r = Renderer(world, default_lens(1080), conditions=conditions,
                     scene=base.scene if conditions.sky_for(world.sky) == world.sky
                     and conditions.sky.kind == "clear" else None)
        raw, pano = _measure(r, roll, pitch, args.frames)
        print(json.dumps({"conditions": label, "frames": args.frames,
                          "raw_1080_ms": round(raw[0], 1), "raw_1080_cpu_ms": round(raw[1], 1),
                          "panorama_ms": round(pano[0], 1),
                          "panorama_cpu_ms": round(pano[1], 1)}), flush=True)


if __name__ == "__main__":
    main()
