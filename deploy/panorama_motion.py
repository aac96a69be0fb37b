"""How the panorama moves between two frames: the yaw turned (cross-correlation along the
azimuth) and the flow field of a translation (the scene flows away from the direction of
travel). Used by `homing-calibrate --verify` (deploy/calib_verify.py) and `homing-train
import --sync-offset auto` (train/import_sync.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv

YAW_ROWS: Final = 50            # rows of the panorama the yaw is measured on
YAW_MAX_CYCLES: Final = 120     # azimuth frequencies used (cycles per turn: 3 deg and longer)
YAW_UPSAMPLE: Final = 8         # correlation grid: 0.2 deg / 8
FLOW_COLS: Final = 900        # panoramas shrunk to this many columns for the flow (0.4 deg)
FLOW_ROWS: Final = 100
PAD_COLS: Final = 90          # the panorama wraps: columns copied around for the flow


def azimuth_rows(panorama: NDArray) -> NDArray[np.float32]:
    """The panorama shrunk to YAW_ROWS rows at full azimuth resolution."""
    small = cv2.resize(np.asarray(panorama, dtype=np.float32), (panorama.shape[1], YAW_ROWS),
                       interpolation=cv2.INTER_AREA)
    return small - small.mean(axis=1, keepdims=True)


def yaw_step_deg(rows: NDArray, previous_rows: NDArray) -> float:
    """The yaw change (degrees, clockwise +) from `previous_rows` to `rows` (both `azimuth_rows` of
    a panorama): phase correlation along the azimuth, to a fraction of a column. A gaze turned
    by y degrees is the old view rolled by roll_shift's columns (conventions.roll_gaze)."""
    cols = rows.shape[1]
    cross = (np.fft.rfft(rows, axis=1) * np.conj(np.fft.rfft(previous_rows, axis=1))).sum(axis=0)
    cross[0] = 0.0
    cross[YAW_MAX_CYCLES + 1:] = 0.0  # the unwarp's fixed pixel-grid pattern lives up there
    n = cols * YAW_UPSAMPLE           # the zero-padded spectrum: a finer correlation grid
    corr = np.fft.irfft(cross, n=n)
    k = int(np.argmax(corr))
    lo, mid, hi = corr[k - 1], corr[k], corr[(k + 1) % n]
    curve = lo - 2 * mid + hi
    shift = k + (float(np.clip(0.5 * (lo - hi) / curve, -0.5, 0.5)) if curve < 0 else 0.0)
    shift = ((shift + n / 2) % n - n / 2) / YAW_UPSAMPLE  # np.roll shift in columns
    return -shift / cv.COLUMNS_PER_DEG


@dataclass(frozen=True)
class PairFlow:
    rotation_cols: float      # mean horizontal flow (columns of FLOW_COLS)
    direction_rad: float      # az_m: direction of the flow's source, gaze-relative
    amplitude_cols: float     # K


def pair_flow(pano_a: NDArray[np.uint8], pano_b: NDArray[np.uint8]) -> PairFlow:
    """The flow from panorama a to b (full size), fitted as a + K sin(az - az_m)."""
    a = cv2.resize(pano_a, (FLOW_COLS, FLOW_ROWS), interpolation=cv2.INTER_AREA)
    b = cv2.resize(pano_b, (FLOW_COLS, FLOW_ROWS), interpolation=cv2.INTER_AREA)
    wrap = lambda p: np.concatenate([p[:, -PAD_COLS:], p, p[:, :PAD_COLS]], axis=1)  # noqa: E731
    flow = cv2.calcOpticalFlowFarneback(wrap(a), wrap(b), None, 0.5, 4, 21, 3, 7, 1.5, 0)
    u = np.median(flow[:, PAD_COLS:-PAD_COLS, 0], axis=0)
    az = np.radians(np.asarray(cv.relative_azimuth_deg(
        np.arange(FLOW_COLS) * (cv.PANO_COLS / FLOW_COLS))))
    design = np.stack([np.ones_like(az), np.sin(az), np.cos(az)], axis=1)
    (c0, s, c), *_ = np.linalg.lstsq(design, u, rcond=None)
    # K sin(az - az_m) = K cos(az_m) sin(az) - K sin(az_m) cos(az)
    return PairFlow(float(c0), math.atan2(-c, s), math.hypot(s, c))
