"""`calib.yaml`: the lens calibration that crosses from `homing-calibrate` to deploy and train.

Schema version 1, top-level keys:
    schema_version: 1
    image_size: [width, height]          # px
    center: [cx, cy]                     # px
    radius_inner: float                  # px, the top of the panorama
    radius_outer: float                  # px, the bottom
    profile: {type: polynomial, coefficients: [0.0, 1.0]}   # s = p(u), see lens.py
    elevation_deg: [min, max]
    flip: bool                           # mirror reverses the sense of rotation
    yaw_offset_deg: float                # camera forward relative to the body's forward
    output_size: [rows, cols]            # 201 x 1800
    residuals: {...}                     # optional, written by homing-calibrate
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any, Final

import yaml

from homing.deploy.conventions import PANO_COLS, PANO_ROWS
from homing.deploy.formats.text import read_text
from homing.deploy.lens import LensError, LensModel

SCHEMA_VERSION: Final = 1
_REQUIRED: Final = ("schema_version", "image_size", "center", "radius_inner", "radius_outer")


class CalibrationError(ValueError):
    """The calibration file is unreadable or a field is wrong; the message names both."""


def _pair(doc: dict[str, Any], key: str, where: str, kind: type = float) -> tuple[Any, Any]:
    value = doc[key]
    if not (isinstance(value, list | tuple) and len(value) == 2):
        raise CalibrationError(f"{where}: '{key}' must be a list of two numbers, got {value!r}")
    try:
        a, b = (kind(v) for v in value)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: '{key}' must hold numbers, got {value!r}") from None
    if kind is float and not (math.isfinite(a) and math.isfinite(b)):
        raise CalibrationError(f"{where}: '{key}' must be finite, got {value!r}")
    return a, b


def _number(doc: dict[str, Any], key: str, where: str) -> float:
    value = doc[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CalibrationError(f"{where}: '{key}' must be a finite number, got {value!r}")
    return float(value)


def _profile(doc: dict[str, Any], where: str) -> tuple[float, ...]:
    prof = doc.get("profile", {"type": "polynomial", "coefficients": [0.0, 1.0]})
    if not isinstance(prof, dict) or prof.get("type") != "polynomial":
        raise CalibrationError(
            f"{where}: 'profile' must be {{type: polynomial, coefficients: [...]}}, got {prof!r}"
        )
    coeffs = prof.get("coefficients")
    if not isinstance(coeffs, list) or not all(
        isinstance(c, int | float) and not isinstance(c, bool) for c in coeffs
    ):
        raise CalibrationError(f"{where}: 'profile.coefficients' must be a list of numbers")
    return tuple(float(c) for c in coeffs)


def lens_from_dict(doc: Any, where: str = "calibration") -> LensModel:
    """Build a lens from a parsed calibration document; errors name `where` and the field."""
    if not isinstance(doc, dict):
        raise CalibrationError(f"{where}: expected a mapping of calibration keys, got "
                               f"{type(doc).__name__}")
    for key in _REQUIRED:
        if key not in doc:
            raise CalibrationError(f"{where}: missing required key '{key}'")
    if doc["schema_version"] != SCHEMA_VERSION:
        raise CalibrationError(f"{where}: 'schema_version' {doc['schema_version']!r} is not "
                               f"supported (this homing reads {SCHEMA_VERSION})")
    known = {*_REQUIRED, "profile", "elevation_deg", "flip", "yaw_offset_deg", "output_size",
             "residuals", "source", "notes"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise CalibrationError(f"{where}: unknown key(s) {', '.join(unknown)}")
    width, height = _pair(doc, "image_size", where, int)
    cx, cy = _pair(doc, "center", where)
    el_min, el_max = _pair(doc, "elevation_deg", where) if "elevation_deg" in doc else (-30, 30)
    rows, cols = (_pair(doc, "output_size", where, int) if "output_size" in doc
                  else (PANO_ROWS, PANO_COLS))
    flip = doc.get("flip", True)
    if not isinstance(flip, bool):
        raise CalibrationError(f"{where}: 'flip' must be true or false, got {flip!r}")
    yaw_offset = _number(doc, "yaw_offset_deg", where) if "yaw_offset_deg" in doc else 0.0
    try:
        return LensModel(
            image_width_px=width, image_height_px=height, center_x_px=cx, center_y_px=cy,
            radius_inner_px=_number(doc, "radius_inner", where),
            radius_outer_px=_number(doc, "radius_outer", where),
            elevation_min_deg=el_min, elevation_max_deg=el_max, profile=_profile(doc, where),
            flip=flip, yaw_offset_deg=yaw_offset, output_rows=rows, output_cols=cols,
        )
    except LensError as e:
        raise CalibrationError(f"{where}: {e}") from None


def dict_from_lens(lens: LensModel) -> dict[str, Any]:
    """The calibration document of a lens (the inverse of `lens_from_dict`)."""
    return {
        "schema_version": SCHEMA_VERSION,
        "image_size": [lens.image_width_px, lens.image_height_px],
        "center": [round(lens.center_x_px, 3), round(lens.center_y_px, 3)],
        "radius_inner": round(lens.radius_inner_px, 3),
        "radius_outer": round(lens.radius_outer_px, 3),
        "profile": {"type": "polynomial", "coefficients": [float(c) for c in lens.profile]},
        "elevation_deg": [float(lens.elevation_min_deg), float(lens.elevation_max_deg)],
        "flip": bool(lens.flip),
        "yaw_offset_deg": float(lens.yaw_offset_deg),
        "output_size": [lens.output_rows, lens.output_cols],
    }


def load_calibration(path: str | Path) -> LensModel:
    path = Path(path)
    text = read_text(path, CalibrationError, "no such calibration file", "cannot read calibration")
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise CalibrationError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    return lens_from_dict(doc, where=str(path))


def save_calibration(lens: LensModel, path: str | Path, extra: dict[str, Any] | None = None
                     ) -> None:
    """Write atomically (temp file + rename) so a reader never sees half a calibration."""
    doc = dict_from_lens(lens)
    if extra:
        doc.update(extra)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("# homing lens calibration (see deploy/formats/calib.py)\n"
                   + yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    tmp.replace(path)


def hashed_fields(lens: LensModel) -> dict[str, Any]:
    """The calibration fields that shape the panorama: what `calibration_hash` covers.

    The mounting yaw offset is left out: it does not change the panorama a model sees, only
    how its answer becomes a world bearing, so re-measuring it must not invalidate a model.
    """
    doc = dict_from_lens(lens)
    doc.pop("yaw_offset_deg")
    return doc


def calibration_hash(lens: LensModel) -> str:
    """SHA-256 over the canonical JSON of `hashed_fields(lens)`."""
    canonical = json.dumps(hashed_fields(lens), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()
