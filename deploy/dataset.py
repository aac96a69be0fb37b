"""Training samples from a learning flight: (location, gaze roll) -> (view, relative home vector).

Each raw frame is unwarped once (deploy's `Unwarper`, the flight's calibration) and kept as a
uint8 panorama: 99 locations are 36 MB, where the 35,640 float views they stand for would be
13 GB. A sample is a location and a whole-degree clockwise gaze roll k in [0, 360); its view is
`conventions.roll_gaze(panorama, k)`, made when asked for, and its label is the network target
for the gaze `conventions.gaze_yaw_rad(recorded yaw + k degrees, mounting offset)`.

Sample index i = location * 360 + k. Locations within `exclude_radius_m` of the nest (inclusive)
are left out: at the nest the home direction is undefined (the paper trains on 99 of 100 points).
Label noise, if asked for, is drawn once per sample (as the authors' labels file is written
once): the relative angle gets N(0, sigma) added before it becomes (cos, sin).
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from homing.deploy import conventions as cv
from homing.deploy.formats.learning_flight import Flight
from homing.deploy.unwarp import Unwarper

GAZES_PER_LOCATION: Final = 360
DEFAULT_EXCLUDE_RADIUS_M: Final = 0.05  # the nest only, for both patterns (spiral's r_1 = 6 cm)


class DatasetError(ValueError):
    """The inputs cannot make a training set (shapes, no locations left, bad panorama size)."""


def _rng(seed: int, stream: int) -> np.random.Generator:
    # Independent streams for label noise and shuffling, both fixed by the one seed.
    return np.random.default_rng([int(seed), stream])


class PanoramaDataset:
    """360 gaze rolls per kept location, made on the fly.

    `PanoramaDataset(panoramas, positions_ned_m, yaws_rad, nest_ned_m, ...)` with the flight's
    uint8 panoramas (N, 201, 1800), (north, east) positions (N, 2) and vehicle yaws (N,), or
    `PanoramaDataset.from_flight(flight)`. Attributes are read-only by convention.
    """

    def __init__(
        self,
        panoramas: NDArray[np.uint8],
        positions_ned_m: ArrayLike,
        yaws_rad: ArrayLike,
        nest_ned_m: ArrayLike,
        *,
        label_noise_deg: float = 0.0,
        exclude_radius_m: float = DEFAULT_EXCLUDE_RADIUS_M,
        mount_offset_rad: float = 0.0,
        seed: int = 0,
    ) -> None:
        panoramas = np.asarray(panoramas)
        positions = np.asarray(positions_ned_m, dtype=np.float64)
        yaws = np.asarray(yaws_rad, dtype=np.float64)
        nest = np.asarray(nest_ned_m, dtype=np.float64)
        n = len(panoramas)
        if panoramas.dtype != np.uint8 or panoramas.shape[1:] != (cv.PANO_ROWS, cv.PANO_COLS):
            raise DatasetError(f"panoramas must be uint8 (N, {cv.PANO_ROWS}, {cv.PANO_COLS}), "
                               f"got {panoramas.dtype} {panoramas.shape}")
        if positions.shape != (n, 2) or yaws.shape != (n,) or nest.shape != (2,):
            raise DatasetError(f"{n} panoramas need (N, 2) positions, (N,) yaws and a (2,) "
                               f"nest, got {positions.shape}, {yaws.shape} and {nest.shape}")
        if not (np.isfinite(positions).all() and np.isfinite(yaws).all()
                and np.isfinite(nest).all()):
            raise DatasetError("positions, yaws and the nest must be finite")
        if not (label_noise_deg >= 0 and math.isfinite(label_noise_deg)):
            raise DatasetError(f"label_noise_deg must be a number >= 0, got {label_noise_deg}")
        if not exclude_radius_m >= 0:
            raise DatasetError(f"exclude_radius_m must be >= 0, got {exclude_radius_m}")
        distance = np.hypot(positions[:, 0] - nest[0], positions[:, 1] - nest[1])
        keep = distance > exclude_radius_m  # never the nest itself: its label is undefined
        if not keep.any():
            raise DatasetError(f"no location is farther than {exclude_radius_m} m from the nest "
                               f"({n} given)")
        ids = np.arange(n)
        self.panoramas: NDArray[np.uint8] = np.ascontiguousarray(panoramas[keep])
        self.positions_ned_m: NDArray[np.float64] = positions[keep]
        self.yaws_rad: NDArray[np.float64] = yaws[keep]
        self.nest_ned_m: tuple[float, float] = (float(nest[0]), float(nest[1]))
        self.mount_offset_rad = float(mount_offset_rad)
        self.label_noise_deg = float(label_noise_deg)
        self.exclude_radius_m = float(exclude_radius_m)
        self.seed = int(seed)
        self.location_ids: NDArray[np.int64] = ids[keep]  # indices into the flight's frames
        self.excluded_ids: NDArray[np.int64] = ids[~keep]
        self.angles_rad = self._relative_angles()  # (L, 360), noise-free
        noisy = self.angles_rad
        if self.label_noise_deg > 0:
            sigma = math.radians(self.label_noise_deg)
            noisy = noisy + _rng(self.seed, 0).normal(0.0, sigma, size=noisy.shape)
        # (L * 360, 2) float32 network targets in sample order
        self.labels: NDArray[np.float32] = (
            cv.network_target(noisy).reshape(-1, 2).astype(np.float32))

    @classmethod
    def from_flight(cls, flight: Flight, *, label_noise_deg: float = 0.0,
                    exclude_radius_m: float = DEFAULT_EXCLUDE_RADIUS_M, seed: int = 0
                    ) -> PanoramaDataset:
        """Unwarp every frame of a flight once with its own calibration."""
        lens = flight.meta.lens
        if (lens.output_rows, lens.output_cols) != (cv.PANO_ROWS, cv.PANO_COLS):
            raise DatasetError(f"{flight.folder}: the calibration's output_size is "
                               f"{lens.output_rows} x {lens.output_cols}; the network needs "
                               f"{cv.PANO_ROWS} x {cv.PANO_COLS}")
        if len(flight) == 0:
            raise DatasetError(f"{flight.folder}: the flight has no frames")
        unwarp = Unwarper(lens)
        panoramas = np.empty((len(flight), cv.PANO_ROWS, cv.PANO_COLS), dtype=np.uint8)
        for i in range(len(flight)):
            panoramas[i] = unwarp(flight.frame(i))
        return cls(panoramas, flight.positions_ned_m(), flight.yaws_rad(),
                   flight.meta.nest_ned_m, mount_offset_rad=math.radians(lens.yaw_offset_deg),
                   label_noise_deg=label_noise_deg, exclude_radius_m=exclude_radius_m, seed=seed)

    def _relative_angles(self) -> NDArray[np.float64]:
        rolls_rad = np.radians(np.arange(GAZES_PER_LOCATION, dtype=np.float64))
        gaze = cv.gaze_yaw_rad(self.yaws_rad[:, None] + rolls_rad[None, :], self.mount_offset_rad)
        position_enu = cv.enu_from_ned(self.positions_ned_m)
        nest_enu = cv.enu_from_ned(np.asarray(self.nest_ned_m))
        bearing = np.asarray(cv.home_bearing_rad(position_enu, nest_enu))
        return np.asarray(cv.relative_home_angle(bearing[:, None], gaze))

    # --- samples --------------------------------------------------------------------------

    @property
    def num_locations(self) -> int:
        return len(self.panoramas)

    def __len__(self) -> int:
        return self.num_locations * GAZES_PER_LOCATION

    def location_and_roll(self, i: int | NDArray) -> tuple[int | NDArray, int | NDArray]:
        """Sample index -> (kept-location index, clockwise gaze roll in whole degrees)."""
        if np.ndim(i):
            return np.divmod(i, GAZES_PER_LOCATION)
        return divmod(int(i), GAZES_PER_LOCATION)

    def view(self, i: int) -> NDArray[np.uint8]:
        """The uint8 (201, 1800) view of sample i (a fresh array)."""
        loc, k = self.location_and_roll(i)
        return cv.roll_gaze(self.panoramas[loc], k)

    def label(self, i: int) -> NDArray[np.float32]:
        return self.labels[i]

    def __getitem__(self, i: int) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range for {len(self)} samples")
        i %= len(self)
        return self.view(i), self.labels[i]

    def true_angles_rad(self) -> NDArray[np.float64]:
        """(len,) noise-free relative home angle of every sample (what errors are measured
        against)."""
        return self.angles_rad.reshape(-1)

    def shuffled_order(self, seed: int | None = None) -> NDArray[np.int64]:
        """A permutation of all sample indices, fixed by the seed (the dataset's by default)."""
        return _rng(self.seed if seed is None else seed, 1).permutation(len(self))
