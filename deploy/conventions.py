"""The conventions of design.md, one function each; everything else calls these.

Frames and angles:
- World frame: ENU metres (x east, y north, z up). MAVLink's LOCAL_NED is (x north, y east,
  z down); `ned_from_enu` / `enu_from_ned` are the only conversion.
- Heading / yaw: MAVLink's NED yaw in radians, 0 = north, positive clockwise (east = +pi/2).
- Gaze: the camera's forward direction = vehicle yaw + calibrated mounting offset.
- Panorama: 201 rows (row 0 = highest elevation) x 1800 columns; column 900 is the gaze and a
  column to the right is 0.2 degree clockwise.
- Network output (x, y) = (cos a, sin a), a = wrap(home_bearing - gaze_yaw): x forward,
  y right (clockwise positive).
- Angles wrap to (-pi, pi].
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

PANO_ROWS: Final = 201
PANO_COLS: Final = 1800
GAZE_COLUMN: Final = 900
COLUMNS_PER_DEG: Final = 5
DEG_PER_COLUMN: Final = 1.0 / COLUMNS_PER_DEG
DEFAULT_STEP_M: Final = 0.25

FloatArray = NDArray[np.float64]


def wrap_angle(angle_rad: ArrayLike) -> FloatArray | float:
    """Wrap radians to (-pi, pi]; scalars stay Python floats."""
    a = np.asarray(angle_rad, dtype=np.float64)
    # -(( -a + pi) mod 2pi) + pi maps onto (-pi, pi] (pi stays pi, -pi becomes pi).
    wrapped = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return float(wrapped) if wrapped.ndim == 0 else wrapped


def rad_from_deg(angle_deg: ArrayLike) -> FloatArray | float:
    r = np.deg2rad(np.asarray(angle_deg, dtype=np.float64))
    return float(r) if r.ndim == 0 else r


def deg_from_rad(angle_rad: ArrayLike) -> FloatArray | float:
    d = np.rad2deg(np.asarray(angle_rad, dtype=np.float64))
    return float(d) if d.ndim == 0 else d


def angular_error_deg(predicted_rad: ArrayLike, true_rad: ArrayLike) -> FloatArray | float:
    """Absolute wrapped difference of two angles, in degrees (the paper's error measure)."""
    diff = np.abs(np.asarray(wrap_angle(np.subtract(predicted_rad, true_rad))))
    return deg_from_rad(diff)


# --- frames ---------------------------------------------------------------------------------

_SWAP_XY_FLIP_Z: Final = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def ned_from_enu(enu: ArrayLike) -> FloatArray:
    """(east, north[, up]) -> (north, east[, down]); works on (..., 2) and (..., 3) arrays."""
    v = np.asarray(enu, dtype=np.float64)
    if v.shape[-1] not in (2, 3):
        raise ValueError(f"ENU vectors need 2 or 3 components, got shape {v.shape}")
    m = _SWAP_XY_FLIP_Z[: v.shape[-1], : v.shape[-1]]
    return v @ m.T


def enu_from_ned(ned: ArrayLike) -> FloatArray:
    """(north, east[, down]) -> (east, north[, up]); the inverse of `ned_from_enu`."""
    return ned_from_enu(ned)  # the map is its own inverse


# --- bearings and the relative home vector --------------------------------------------------


def bearing_rad(from_ne: ArrayLike, to_ne: ArrayLike) -> FloatArray | float:
    """NED yaw of the direction from one (north, east) point to another."""
    d = np.subtract(to_ne, from_ne, dtype=np.float64)
    b = np.arctan2(d[..., 1], d[..., 0])
    return float(b) if np.ndim(b) == 0 else b


def home_bearing_rad(position_enu: ArrayLike, nest_enu: ArrayLike) -> FloatArray | float:
    """NED yaw pointing from a world (east, north) position towards the nest."""
    return bearing_rad(ned_from_enu(np.asarray(position_enu, dtype=np.float64)[..., :2]),
                       ned_from_enu(np.asarray(nest_enu, dtype=np.float64)[..., :2]))


def relative_home_angle(home_bearing_rad: ArrayLike, gaze_yaw_rad: ArrayLike
                        ) -> FloatArray | float:
    """a = wrap(home_bearing - gaze_yaw): where home lies relative to the gaze, clockwise +."""
    return wrap_angle(np.subtract(home_bearing_rad, gaze_yaw_rad))


def network_target(relative_angle_rad: ArrayLike) -> FloatArray:
    """The training label: (cos a, sin a) = (forward, right)."""
    a = np.asarray(relative_angle_rad, dtype=np.float64)
    return np.stack([np.cos(a), np.sin(a)], axis=-1)


def relative_home_vector(
    position_enu: ArrayLike, nest_enu: ArrayLike, gaze_yaw_rad: ArrayLike
) -> FloatArray:
    """The network target for a view at a world position with a gaze, in NED terms."""
    a = relative_home_angle(home_bearing_rad(position_enu, nest_enu), gaze_yaw_rad)
    return network_target(a)


def relative_home_vector_paper(
    position_enu: ArrayLike, nest_enu: ArrayLike, gaze_yaw_rad: ArrayLike
) -> FloatArray:
    """The paper's form x_rel = R_z(-omega) x_home in ENU, omega the counter-clockwise heading.

    Its components come out as (right, forward), i.e. `relative_home_vector` swapped; a
    property test pins the two forms together. Kept for cross-checking against the paper.
    """
    d = np.subtract(nest_enu, position_enu, dtype=np.float64)[..., :2]
    x_home = d / np.linalg.norm(d, axis=-1, keepdims=True)
    omega = -np.asarray(gaze_yaw_rad, dtype=np.float64)
    # Rotating the world by -omega brings the gaze (at ENU angle pi/2 + omega) onto +y.
    c, s = np.cos(-omega), np.sin(-omega)
    x = c * x_home[..., 0] - s * x_home[..., 1]
    y = s * x_home[..., 0] + c * x_home[..., 1]
    return np.stack([x, y], axis=-1)


def predicted_angle(output: ArrayLike) -> tuple[FloatArray | float, FloatArray | float]:
    """Network output (..., 2) -> (relative angle atan2(y, x) in rad, confidence |(x, y)|)."""
    o = np.asarray(output, dtype=np.float64)
    angle = np.arctan2(o[..., 1], o[..., 0])
    conf = np.hypot(o[..., 0], o[..., 1])
    if angle.ndim == 0:
        return float(angle), float(conf)
    return angle, conf


def gaze_yaw_rad(vehicle_yaw_rad: ArrayLike, mount_yaw_offset_rad: float) -> FloatArray | float:
    """The camera's gaze: the body's forward axis plus the calibrated mounting offset."""
    return wrap_angle(np.add(vehicle_yaw_rad, mount_yaw_offset_rad))


def level_from_camera(roll_rad: float, pitch_rad: float, mount_yaw_rad: float
                      ) -> FloatArray:
    """3 x 3 rotation of a camera-frame direction (forward, right, down; forward = the gaze)
    into the level frame at the gaze (x = the gaze's horizontal direction, z down), for a
    camera mounted at mount_yaw_rad on a body at ATTITUDE's roll (right wing down +) and pitch
    (nose up +): camera -> body (yaw by the mount), body -> level (the NED body-to-earth
    rotation R_y(pitch) R_x(roll), yaw-free), level body -> level gaze (yaw back by the mount).
    Its transpose takes a level ray to the tilted camera's frame."""
    return _rot_z(-mount_yaw_rad) @ _rot_y(pitch_rad) @ _rot_x(roll_rad) @ _rot_z(mount_yaw_rad)


def _rot_x(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def homing_step(
    position_ne: ArrayLike,
    gaze_yaw: float,
    predicted_rel_rad: float,
    step_m: float = DEFAULT_STEP_M,
) -> tuple[float, FloatArray]:
    """One visual-homing step: yaw to the predicted home direction, move `step_m` that way.

    Returns (new_yaw_rad, target (north, east) in metres).
    """
    new_yaw = float(wrap_angle(gaze_yaw + predicted_rel_rad))
    p = np.asarray(position_ne, dtype=np.float64)
    target = p + step_m * np.array([math.cos(new_yaw), math.sin(new_yaw)])
    return new_yaw, target


# --- panorama columns and gaze rolls --------------------------------------------------------


def relative_azimuth_deg(column: ArrayLike) -> FloatArray | float:
    """Azimuth of a panorama column relative to the gaze, degrees, clockwise positive."""
    az = (np.asarray(column, dtype=np.float64) - GAZE_COLUMN) * DEG_PER_COLUMN
    return float(az) if az.ndim == 0 else az


def column_of_relative_azimuth(azimuth_deg: ArrayLike) -> FloatArray | float:
    """Fractional panorama column of a gaze-relative azimuth (wrapped into [0, 1800))."""
    col = np.mod(np.asarray(azimuth_deg, dtype=np.float64) * COLUMNS_PER_DEG + GAZE_COLUMN,
                 PANO_COLS)
    return float(col) if col.ndim == 0 else col


def roll_shift_columns(degrees_clockwise: int) -> int:
    """np.roll shift that turns the gaze `degrees_clockwise` degrees clockwise."""
    return -COLUMNS_PER_DEG * int(degrees_clockwise)


def roll_gaze(panorama: NDArray, degrees_clockwise: int) -> NDArray:
    """The view after turning the gaze k whole degrees clockwise (azimuth axis is the last)."""
    if int(degrees_clockwise) != degrees_clockwise:
        raise ValueError(f"gaze rolls are whole degrees, got {degrees_clockwise}")
    return np.roll(panorama, roll_shift_columns(int(degrees_clockwise)), axis=-1)
