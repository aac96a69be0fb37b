"""Rotational image difference (RIDF, Zeil, Hofmann & Chahl 2003) between panoramic views.

A view code is a panorama shrunk to `CODE_COLS` = 360 columns (one per degree, column 180 the
gaze, as the full panorama's column 900) and `CODE_ROWS` rows by area averaging, then
normalised to zero mean and unit variance: the normalisation makes the difference blind to
exposure and gain, which change between a learning flight and a homing flight an hour later.

    code = view_code(panorama)                     # (CODE_ROWS, 360) float32
    diffs = ridf(code, refs)                       # (M, 360): RMS difference per gaze turn
    turn_deg, difference = best_turn(diffs)        # per reference

`ridf(...)[m, d]` is the RMS difference between `refs[m]` and the view after turning its gaze
d whole degrees clockwise (conventions.roll_gaze at code resolution). So if the minimum lies
at d, the view's gaze points d degrees counter-clockwise of the reference's gaze:
gaze_yaw = reference_gaze_yaw - d.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy.conventions import PANO_COLS, PANO_ROWS
from homing.deploy.formats.view_memory import CODE_COLS

CODE_ROWS: Final = 40
_DEG_PER_CODE_COL: Final = 360.0 / CODE_COLS


def view_code(panorama: NDArray, rows: int = CODE_ROWS) -> NDArray[np.float32]:
    """The (rows, 360) normalised code of a 201 x 1800 panorama (uint8 or float)."""
    pano = np.asarray(panorama)
    if pano.shape != (PANO_ROWS, PANO_COLS):
        raise ValueError(f"view_code: panorama shape {pano.shape}, expected "
                         f"({PANO_ROWS}, {PANO_COLS})")
    small = cv2.resize(pano.astype(np.float32), (CODE_COLS, rows), interpolation=cv2.INTER_AREA)
    return normalise_code(small)


def normalise_code(code: NDArray) -> NDArray[np.float32]:
    """Zero mean, unit variance (a flat view stays all zeros rather than dividing by 0)."""
    c = np.asarray(code, dtype=np.float32)
    c = c - c.mean()
    sd = float(c.std())
    return (c / sd if sd > 1e-6 else c).astype(np.float32)


@dataclass(frozen=True)
class References:
    """Reference codes prepared once for many `ridf` calls: their conjugate spectra along the
    azimuth and their energies (a view memory's codes are compared with every look)."""

    shape: tuple[int, int]                 # (rows, 360) of one code
    spectra: NDArray[np.complex64]         # (M, rows, 181)
    energy: NDArray[np.float64]            # (M,) sum of squares

    def __len__(self) -> int:
        return len(self.spectra)

    def take(self, index: NDArray) -> References:
        return References(self.shape, self.spectra[index], self.energy[index])


def references(refs: NDArray) -> References:
    r = np.asarray(refs, dtype=np.float32)
    if r.ndim == 2:
        r = r[None]
    if r.ndim != 3:
        raise ValueError(f"ridf: references of shape {r.shape}, expected (M, rows, cols)")
    return References((r.shape[1], r.shape[2]),
                      np.conj(np.fft.rfft(r, axis=-1)).astype(np.complex64),
                      np.square(r, dtype=np.float64).sum(axis=(1, 2)))


def ridf(code: NDArray, refs: NDArray | References) -> NDArray[np.float32]:
    """(M, 360) RMS differences of `code` turned d degrees clockwise against each of `refs`
    ((M, rows, 360), one (rows, 360) reference -> (1, 360), or prepared `References`), by FFT
    cross-correlation along the azimuth: |a - roll(b)|^2 = |a|^2 + |b|^2 - 2 corr."""
    a = np.asarray(code, dtype=np.float32)
    prepared = refs if isinstance(refs, References) else references(refs)
    if a.ndim != 2 or prepared.shape != a.shape:
        raise ValueError(f"ridf: code {a.shape} and references {prepared.shape} differ in "
                         f"shape")
    # corr[m, d] = sum_{row, c} a[row, c + d] * r[m, row, c]: the code turned d clockwise
    # (np.roll(a, -d)) against the reference.
    spec = (prepared.spectra * np.fft.rfft(a, axis=-1).astype(np.complex64)).sum(axis=1)
    corr = np.fft.irfft(spec, n=a.shape[-1], axis=-1)
    sq = float(np.square(a, dtype=np.float64).sum()) + prepared.energy[:, None] - 2.0 * corr
    return np.sqrt(np.maximum(sq, 0.0) / a.size).astype(np.float32)


def best_turn(diffs: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per row of `ridf`'s output: (the clockwise gaze turn in degrees, wrapped to
    (-180, 180] and refined to a fraction of a degree by a parabola through the minimum and
    its neighbours, and the minimum difference)."""
    d = np.atleast_2d(np.asarray(diffs, dtype=np.float64))
    n = d.shape[-1]
    i = np.argmin(d, axis=-1)
    rows = np.arange(d.shape[0])
    lo, mid, hi = d[rows, (i - 1) % n], d[rows, i], d[rows, (i + 1) % n]
    curv = lo - 2.0 * mid + hi
    frac = np.where(curv > 1e-12, 0.5 * (lo - hi) / np.where(curv > 1e-12, curv, 1.0), 0.0)
    turn = (i + frac) * _DEG_PER_CODE_COL
    turn = np.where(turn > 180.0, turn - 360.0, turn)
    return turn, mid
