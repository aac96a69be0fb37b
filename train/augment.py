"""Photometric and tilt augmentations for homing-train (issue 17, item 3); off unless asked.

A learning flight is flown under one light, and the homing an hour later sees another. An
augmented run trains on `copies` versions of every location: the panorama as recorded and
`copies - 1` altered ones, each with its own draw of

- brightness: a gain exp(N(0, brightness)) on the [0, 1] image;
- contrast: the image scaled about its mean by exp(N(0, contrast));
- gamma: x ** exp(N(0, gamma));
- noise: Gaussian pixel noise of sd `noise` (in [0, 1] units);
- tilt: the camera tilted by up to `tilt_deg` in a random direction, which moves every
  column's rows by tilt * cos(azimuth - direction) (the horizon's sinusoid, as the SITL
  camera renders a tilted vehicle, tests/sitl).

The epoch count is divided by `copies`, so that an augmented run takes as many optimizer steps
as the preset's, each sample drawn from one of the copies. The paper preset is never
augmented unless `--augment` says so. What each one does under changed light:
docs/train.md ("Augmentations").
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Final

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy.dataset import PanoramaDataset
from homing.deploy.lens import LensModel

NAMED: Final = {
    # light that changes between learning and homing; the camera tilts a few degrees
    "field": "brightness=0.3,contrast=0.25,gamma=0.25,noise=0.02,tilt=5,copies=4",
    "light": "brightness=0.3,contrast=0.25,gamma=0.25,copies=4",
}


class AugmentError(ValueError):
    pass


@dataclass(frozen=True)
class Augment:
    brightness: float = 0.0   # sd of the log gain
    contrast: float = 0.0     # sd of the log contrast factor
    gamma: float = 0.0        # sd of the log gamma
    noise: float = 0.0        # pixel noise sd, [0, 1] units
    tilt: float = 0.0         # largest camera tilt, degrees
    copies: int = 4           # versions of every location, the recorded one included

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (math.isfinite(value) and value >= 0):
                raise AugmentError(f"--augment: {f.name} must be a number >= 0, got {value}")
        if self.tilt > 15:
            raise AugmentError(f"--augment: tilt {self.tilt} deg is more than 15 deg")
        if self.copies < 2:
            raise AugmentError(f"--augment: copies must be >= 2, got {self.copies}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def parse_augment(text: str) -> Augment:
    """A named set (`field`, `light`) or `key=value,...` of Augment's fields."""
    spec = NAMED.get(text.strip(), text)
    known = {f.name: f.type for f in fields(Augment)}
    values: dict[str, Any] = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in known:
            raise AugmentError(f"--augment: {item!r} is not key=value with a key of "
                               f"{', '.join(known)} (or a name: {', '.join(NAMED)})")
        if key in values:
            raise AugmentError(f"--augment: {key} given twice")
        try:
            values[key] = int(value) if key == "copies" else float(value)
        except ValueError:
            raise AugmentError(f"--augment: {key}={value!r} is not a number") from None
    if not values:
        raise AugmentError(f"--augment: {text!r} sets nothing")
    return Augment(**values)


def tilt_rows(lens: LensModel, tilt_deg: float, direction_rad: float) -> NDArray[np.float32]:
    """Per panorama column, how many rows a camera tilt moves the scene (rows, float)."""
    el = lens.panorama_elevations_rad()
    rows_per_rad = (len(el) - 1) / float(el[0] - el[-1])
    az = lens.panorama_azimuths_rad()
    return (math.radians(tilt_deg) * np.cos(az - direction_rad) * rows_per_rad
            ).astype(np.float32)


def augment_panorama(pano: NDArray[np.uint8], augment: Augment, lens: LensModel,
                     rng: np.random.Generator) -> NDArray[np.uint8]:
    """One altered copy of a uint8 panorama (rows, cols)."""
    x = pano.astype(np.float32) / 255.0
    if augment.tilt > 0:
        shift = tilt_rows(lens, float(rng.uniform(0, augment.tilt)),
                          float(rng.uniform(0, 2 * math.pi)))
        rows, cols = x.shape
        map_x = np.broadcast_to(np.arange(cols, dtype=np.float32), (rows, cols))
        map_y = np.arange(rows, dtype=np.float32)[:, None] + shift[None, :]
        x = cv2.remap(x, np.ascontiguousarray(map_x), np.ascontiguousarray(map_y),
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if augment.gamma > 0:
        x = x ** math.exp(rng.normal(0, augment.gamma))
    if augment.contrast > 0:
        mean = float(x.mean())
        x = mean + (x - mean) * math.exp(rng.normal(0, augment.contrast))
    if augment.brightness > 0:
        x = x * math.exp(rng.normal(0, augment.brightness))
    if augment.noise > 0:
        x = x + rng.normal(0, augment.noise, x.shape).astype(np.float32)
    return np.rint(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def augmented_dataset(dataset: PanoramaDataset, augment: Augment, lens: LensModel,
                      seed: int) -> PanoramaDataset:
    """The dataset's locations `copies` times: first as recorded, then altered (seeded)."""
    rng = np.random.default_rng([seed, 17])
    altered = [np.stack([augment_panorama(p, augment, lens, rng) for p in dataset.panoramas])
               for _ in range(augment.copies - 1)]
    n = augment.copies
    return PanoramaDataset(np.concatenate([dataset.panoramas, *altered]),
                           np.tile(dataset.positions_ned_m, (n, 1)),
                           np.tile(dataset.yaws_rad, n), dataset.nest_ned_m,
                           label_noise_deg=dataset.label_noise_deg,
                           exclude_radius_m=0.0, mount_offset_rad=dataset.mount_offset_rad,
                           seed=dataset.seed)
