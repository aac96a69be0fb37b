"""Prints the rim contrasts of docs/calibrate.md ("Rim contrast"): `homing-calibrate --check`'s
evidence on frames with rims (the real Kogeto frame at its fitted circles, SITL donuts) and
without (SITL full-disc renders checked at circles inside the disc, the real frame checked at
circles inside its band, noise). Not a test; run it to regenerate the table:

    .venv/bin/python tests/calibrate/rim_contrast_table.py [path/to/img3.jpg]
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from homing.deploy.annulus import check_annulus, fit_annulus
from homing.deploy.lens import LensModel
from homing.sitl.render import CameraEffects, CameraPose, Renderer, default_lens
from homing.sitl.world import build_world

SIZE = 640
FULL_DISC = LensModel(SIZE, SIZE, (SIZE - 1) / 2, (SIZE - 1) / 2, 3.0, 0.499 * SIZE, -70.0, 85.0)
CENTRE = ((SIZE - 1) / 2, (SIZE - 1) / 2)


def rows(kogeto: Path) -> list[tuple[str, np.ndarray, tuple[float, float, float, float]]]:
    out = []
    if kogeto.exists():
        real = cv2.imread(str(kogeto))
        f = fit_annulus(real)
        width = f.radius_outer_px - f.radius_inner_px
        out += [("real Kogeto frame, fitted circles", real,
                 (f.center_x_px, f.center_y_px, f.radius_inner_px, f.radius_outer_px)),
                ("real Kogeto frame, circles 20% inside its band", real,
                 (f.center_x_px, f.center_y_px, f.radius_inner_px + 0.2 * width,
                  f.radius_outer_px - 0.2 * width))]
    lens = default_lens(SIZE)
    donut = (lens.center_x_px, lens.center_y_px, lens.radius_inner_px, lens.radius_outer_px)
    forest = build_world("forest", seed=1)
    r = Renderer(forest, lens)
    for i in range(3):
        pose = CameraPose(forest.nest_enu_m[0] + 2 * i, forest.nest_enu_m[1] - i, float(i))
        out.append((f"SITL donut, forest 1, view {i}", r.raw(pose), donut))
    effects = CameraEffects(noise_sigma=4.0, vignetting=0.3, exposure=1.0, flare=0.8, seed=1)
    out.append(("SITL donut, forest 1, noise + vignetting + flare",
                r.raw(CameraPose(*forest.nest_enu_m, 2.0), effects), donut))
    out.append(("SITL donut, landmarks 2", Renderer(build_world("landmarks", seed=2), lens).raw(
        CameraPose(0.0, 0.0, 0.5)), donut))
    for kind, seed in (("forest", 1), ("forest", 2), ("landmarks", 3), ("forest", 4)):
        world = build_world(kind, seed=seed)
        rf = Renderer(world, FULL_DISC)
        for i in range(2):
            frame = rf.raw(CameraPose(world.nest_enu_m[0] + 3 * i, world.nest_enu_m[1] + i,
                                      0.3 + 0.7 * i))
            out.append((f"SITL full disc, {kind} {seed}, view {i}, circles 0.2 / 0.4", frame,
                        (*CENTRE, 0.2 * SIZE, 0.4 * SIZE)))
        out.append((f"SITL full disc, {kind} {seed}, view 0, circles 0.15 / 0.45", frame,
                    (*CENTRE, 0.15 * SIZE, 0.45 * SIZE)))
    noise = np.random.default_rng(0).integers(0, 256, (SIZE, SIZE), dtype=np.uint8)
    out.append(("uniform noise, circles 0.2 / 0.4", noise, (*CENTRE, 0.2 * SIZE, 0.4 * SIZE)))
    return out


def main(argv: list[str]) -> int:
    kogeto = Path(argv[0]) if argv else (Path(__file__).resolve().parents[3] / "shared" / "data"
                                         / "kogeto" / "img3.jpg")
    print("| frames | inner | outer | inliers inner / outer | verdict |\n|---|---|---|---|---|")
    for name, frame, circles in rows(kogeto):
        c = check_annulus(frame, *circles)
        verdict = "; ".join(c.problems()) or "ok"
        print(f"| {name} | {c.rim_contrast_inner:.2f} | {c.rim_contrast_outer:.2f} | "
              f"{c.inlier_fraction_inner:.2f} / {c.inlier_fraction_outer:.2f} | {verdict} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
