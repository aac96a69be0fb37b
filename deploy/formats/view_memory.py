"""memory.npz: the learning flight's views as RIDF codes (homing.deploy.ridf), for the
view-based arrival test, the near-home refinement and the perfect-memory baseline.

    codes          (M, rows, 360) float16   ridf.view_code of each learning-flight panorama
    offsets_ne_m   (M, 2) float64           view position minus the nest, local NED (metres)
    gaze_yaw_rad   (M,) float64             the view's gaze yaw (NED, clockwise from north)
    meta           JSON string              schema_version, calibration_hash, source

Written with numpy's savez (a zip of .npy members) to a temporary name and renamed, so a
reader never sees half a file. A view memory is tied to its calibration by the hash, as a
model is.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from homing.deploy.conventions import COLUMNS_PER_DEG, PANO_COLS

SCHEMA_VERSION: Final = 1
CODE_COLS: Final = PANO_COLS // COLUMNS_PER_DEG   # a view code has one column per degree


class ViewMemoryError(ValueError):
    """A memory file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class ViewMemory:
    codes: NDArray[np.float32]
    offsets_ne_m: NDArray[np.float64]
    gaze_yaw_rad: NDArray[np.float64]
    calibration_hash: str
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        m = len(self.codes)
        if self.codes.ndim != 3 or self.codes.shape[-1] != CODE_COLS or m == 0:
            raise ViewMemoryError(f"view memory: codes of shape {self.codes.shape}, expected "
                                  f"(M > 0, rows, {CODE_COLS})")
        if self.offsets_ne_m.shape != (m, 2) or self.gaze_yaw_rad.shape != (m,):
            raise ViewMemoryError(f"view memory: {m} codes but offsets "
                                  f"{self.offsets_ne_m.shape} and yaws "
                                  f"{self.gaze_yaw_rad.shape}")

    def __len__(self) -> int:
        return len(self.codes)

    @property
    def distances_m(self) -> NDArray[np.float64]:
        return np.hypot(self.offsets_ne_m[:, 0], self.offsets_ne_m[:, 1])

    def nest_index(self) -> int:
        """The view taken nearest the nest."""
        return int(np.argmin(self.distances_m))


def save_view_memory(memory: ViewMemory, path: str | Path) -> Path:
    path = Path(path)
    meta = {**memory.meta, "schema_version": SCHEMA_VERSION,
            "calibration_hash": memory.calibration_hash}
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, codes=memory.codes.astype(np.float16), offsets_ne_m=memory.offsets_ne_m,
                 gaze_yaw_rad=memory.gaze_yaw_rad, meta=np.array(json.dumps(meta)))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_view_memory(path: str | Path) -> ViewMemory:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            members = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ViewMemoryError(f"{path}: no such view memory file") from None
    except (OSError, ValueError) as exc:
        raise ViewMemoryError(f"{path}: not a view memory (.npz): {exc}") from None
    for key in ("codes", "offsets_ne_m", "gaze_yaw_rad", "meta"):
        if key not in members:
            raise ViewMemoryError(f"{path}: field {key!r} missing")
    try:
        meta = json.loads(str(members["meta"]))
    except json.JSONDecodeError as exc:
        raise ViewMemoryError(f"{path}: field 'meta' is not JSON: {exc}") from None
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise ViewMemoryError(f"{path}: schema_version {meta.get('schema_version')!r}, this "
                              f"version reads {SCHEMA_VERSION}")
    codes = members["codes"].astype(np.float32)
    if not np.all(np.isfinite(codes)):
        raise ViewMemoryError(f"{path}: field 'codes' has non-finite values")
    try:
        return ViewMemory(codes, members["offsets_ne_m"].astype(np.float64),
                          members["gaze_yaw_rad"].astype(np.float64),
                          str(meta.get("calibration_hash", "")), meta)
    except ViewMemoryError as exc:
        raise ViewMemoryError(f"{path}: {exc}") from None
