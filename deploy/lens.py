"""A Kogeto-Dot-style catadioptric lens: ray (azimuth, elevation) <-> raw pixel.

The raw frame holds an annulus around (cx, cy). With the lens pointing up, the inner rim is
the highest elevation (the panorama's top row) and the outer rim the lowest. Between them the
radius follows a monotone radial profile: s = p(u), where
    u = (el_max - el) / (el_max - el_min)            in [0, 1], 0 at the top,
    s = (r - radius_inner) / (radius_outer - radius_inner)  in [0, 1],
and p is a polynomial with p(0) = 0 and p(1) = 1 (linear, p(u) = u, by default) or a table.

Camera-frame azimuth is measured from the camera's forward direction, clockwise positive. The
forward direction appears straight up in the raw image (pixel (cx, cy - r)); the image angle
phi = atan2(y - cy, x - cx) grows clockwise on screen. A mirror reverses the sense of rotation,
which `flip` says: azimuth = flip_sign * (phi - phi_forward). The mounting yaw offset (camera
forward relative to the body's forward) is carried here because the calibration owns it, but is
applied by `conventions.gaze_yaw_rad`, never inside the unwarp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from homing.deploy.conventions import PANO_COLS, PANO_ROWS, relative_azimuth_deg, wrap_angle

PHI_FORWARD_RAD: Final = -math.pi / 2  # straight up in image coordinates (y grows downwards)


class LensError(ValueError):
    """A lens parameter is out of range; the message names the field."""


@dataclass(frozen=True)
class LensModel:
    """Calibrated catadioptric lens. Pixel coordinates: x right, y down, origin at the top-left
    pixel's centre."""

    image_width_px: int
    image_height_px: int
    center_x_px: float
    center_y_px: float
    radius_inner_px: float
    radius_outer_px: float
    elevation_min_deg: float = -30.0
    elevation_max_deg: float = 30.0
    # Polynomial coefficients of p(u), lowest order first; (0, 1) is linear.
    profile: tuple[float, ...] = (0.0, 1.0)
    flip: bool = True
    yaw_offset_deg: float = 0.0
    output_rows: int = PANO_ROWS
    output_cols: int = PANO_COLS
    _inverse_table: tuple[NDArray, NDArray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._validate()
        # Dense table of the monotone profile for the inverse s -> u (exact for linear).
        u = np.linspace(0.0, 1.0, 4097)
        object.__setattr__(self, "_inverse_table", (u, self.profile_s(u)))

    def _validate(self) -> None:
        w, h = self.image_width_px, self.image_height_px
        if w <= 0 or h <= 0:
            raise LensError(f"image_size: width and height must be positive, got [{w}, {h}]")
        if not (0 <= self.center_x_px < w and 0 <= self.center_y_px < h):
            raise LensError(
                f"center: ({self.center_x_px:g}, {self.center_y_px:g}) lies outside the "
                f"{w} x {h} image"
            )
        if not 0 < self.radius_inner_px < self.radius_outer_px:
            raise LensError(
                f"radius_inner/radius_outer: need 0 < inner < outer, got "
                f"{self.radius_inner_px:g} and {self.radius_outer_px:g}"
            )
        reach = min(self.center_x_px, self.center_y_px, w - 1 - self.center_x_px,
                    h - 1 - self.center_y_px)
        # A rim may touch the frame's edge by a pixel (real frames crop the housing).
        if self.radius_outer_px > reach + 1.0:
            raise LensError(
                f"radius_outer: {self.radius_outer_px:g} px does not fit the {w} x {h} image "
                f"around centre ({self.center_x_px:g}, {self.center_y_px:g}); at most {reach:g}"
            )
        if not -90.0 <= self.elevation_min_deg < self.elevation_max_deg <= 90.0:
            raise LensError(
                f"elevation_deg: need -90 <= min < max <= 90, got "
                f"[{self.elevation_min_deg:g}, {self.elevation_max_deg:g}]"
            )
        if len(self.profile) < 2:
            raise LensError("profile: needs at least two polynomial coefficients")
        p0, p1 = np.polynomial.polynomial.polyval([0.0, 1.0], self.profile)
        if abs(p0) > 1e-6 or abs(p1 - 1.0) > 1e-6:
            raise LensError(f"profile: must map 0 -> 0 and 1 -> 1, got p(0)={p0:g}, p(1)={p1:g}")
        deriv = np.polynomial.polynomial.polyder(self.profile)
        slopes = np.polynomial.polynomial.polyval(np.linspace(0.0, 1.0, 1001), deriv)
        if np.min(slopes) <= 0:
            raise LensError("profile: must be strictly increasing on [0, 1] (a monotone lens)")
        if self.output_rows < 2 or self.output_cols < 2:
            raise LensError(
                f"output_size: need at least 2 x 2, got {self.output_rows} x {self.output_cols}"
            )

    # --- the radial profile ---------------------------------------------------------------

    @property
    def flip_sign(self) -> float:
        return -1.0 if self.flip else 1.0

    def profile_s(self, u: ArrayLike) -> NDArray:
        return np.polynomial.polynomial.polyval(np.asarray(u, dtype=np.float64), self.profile)

    def profile_u(self, s: ArrayLike) -> NDArray:
        """Inverse profile: interpolate the dense table, then one Newton step for accuracy."""
        s = np.asarray(s, dtype=np.float64)
        table_u, table_s = self._inverse_table
        u = np.interp(s, table_s, table_u, left=np.nan, right=np.nan)
        deriv = np.polynomial.polynomial.polyder(self.profile)
        return u - (self.profile_s(u) - s) / np.polynomial.polynomial.polyval(u, deriv)

    # --- ray <-> pixel --------------------------------------------------------------------

    def pixel_from_ray(self, azimuth_rad: ArrayLike, elevation_rad: ArrayLike
                       ) -> tuple[NDArray, NDArray]:
        """Camera-frame ray -> raw pixel (x, y). Elevations outside the range give NaN."""
        el_min, el_max = math.radians(self.elevation_min_deg), math.radians(self.elevation_max_deg)
        u = (el_max - np.asarray(elevation_rad, dtype=np.float64)) / (el_max - el_min)
        u = np.where((u >= -1e-9) & (u <= 1 + 1e-9), np.clip(u, 0.0, 1.0), np.nan)
        r = self.radius_inner_px + self.profile_s(u) * (self.radius_outer_px - self.radius_inner_px)
        phi = PHI_FORWARD_RAD + self.flip_sign * np.asarray(azimuth_rad, dtype=np.float64)
        return self.center_x_px + r * np.cos(phi), self.center_y_px + r * np.sin(phi)

    def ray_from_pixel(self, x: ArrayLike, y: ArrayLike) -> tuple[NDArray, NDArray]:
        """Raw pixel -> camera-frame (azimuth, elevation) in radians; NaN off the annulus."""
        dx = np.asarray(x, dtype=np.float64) - self.center_x_px
        dy = np.asarray(y, dtype=np.float64) - self.center_y_px
        r = np.hypot(dx, dy)
        s = (r - self.radius_inner_px) / (self.radius_outer_px - self.radius_inner_px)
        u = self.profile_u(s)
        el_min, el_max = math.radians(self.elevation_min_deg), math.radians(self.elevation_max_deg)
        elevation = el_max - u * (el_max - el_min)
        azimuth = wrap_angle(self.flip_sign * (np.arctan2(dy, dx) - PHI_FORWARD_RAD))
        azimuth = np.where(np.isnan(elevation), np.nan, azimuth)
        return np.asarray(azimuth), elevation

    # --- the panorama grid ----------------------------------------------------------------

    def panorama_elevations_rad(self) -> NDArray:
        """Elevation of each panorama row: row 0 = el_max, last row = el_min."""
        return np.radians(np.linspace(self.elevation_max_deg, self.elevation_min_deg,
                                      self.output_rows))

    def panorama_azimuths_rad(self) -> NDArray:
        """Gaze-relative azimuth of each panorama column (column cols/2 is the gaze)."""
        cols = np.arange(self.output_cols, dtype=np.float64)
        if self.output_cols == PANO_COLS:
            return np.radians(np.asarray(relative_azimuth_deg(cols)))
        # Other widths (small test panoramas) keep the same layout, scaled.
        return (cols - self.output_cols / 2) * (2 * math.pi / self.output_cols)

    def panorama_maps(self) -> tuple[NDArray, NDArray]:
        """Float32 maps (map_x, map_y) of shape (rows, cols): the raw pixel each panorama
        pixel samples."""
        az, el = np.meshgrid(self.panorama_azimuths_rad(), self.panorama_elevations_rad())
        x, y = self.pixel_from_ray(az, el)
        return x.astype(np.float32), y.astype(np.float32)

    def pixel_from_camera_vector(self, v: NDArray) -> tuple[NDArray, NDArray]:
        """Camera-frame directions v (3, ...): forward, right, down -> raw pixel (x, y), as
        `pixel_from_ray` of their (azimuth, elevation) but without its trigonometry of the
        azimuth. Elevations beyond the lens's range are clamped onto the nearer rim: a tilted
        camera's level view repeats the rim's pixels where the mirror does not reach."""
        return self.pixel_from_polar(*self.polar_from_camera_vector(v))

    def polar_from_camera_vector(self, v: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """Camera-frame directions (3, ...) -> (u, cos phi, sin phi): the profile's argument
        (unclamped: beyond [0, 1] past a rim) and the image angle's cosine and sine. All three
        are smooth in the direction, so they may be interpolated (the unwarp's tilted maps)."""
        vx, vy, vz = np.asarray(v[0]), np.asarray(v[1]), np.asarray(v[2])
        horizontal = np.hypot(vx, vy)
        el_min, el_max = math.radians(self.elevation_min_deg), math.radians(self.elevation_max_deg)
        u = (el_max - np.arctan2(-vz, horizontal)) / (el_max - el_min)
        # cos and sin of the azimuth are v's horizontal components;
        # phi = PHI_FORWARD + flip_sign * azimuth
        cos_az, sin_az = vx / horizontal, self.flip_sign * vy / horizontal
        cos_phi = math.cos(PHI_FORWARD_RAD) * cos_az - math.sin(PHI_FORWARD_RAD) * sin_az
        sin_phi = math.sin(PHI_FORWARD_RAD) * cos_az + math.cos(PHI_FORWARD_RAD) * sin_az
        return u, cos_phi, sin_phi

    def pixel_from_polar(self, u: NDArray, cos_phi: NDArray, sin_phi: NDArray
                         ) -> tuple[NDArray, NDArray]:
        """(u, cos phi, sin phi) -> raw pixel (x, y), u clamped onto the rims; in the inputs'
        precision (float32 arrays stay float32: the unwarp's tilted maps, per pixel)."""
        u = np.clip(u, 0.0, 1.0)
        dtype = np.result_type(u, cos_phi, sin_phi)
        # p(u) by Horner's rule with r's scale and offset folded in: r = a + b * p(u)
        scale = self.radius_outer_px - self.radius_inner_px
        coeffs = [c * scale for c in self.profile]
        coeffs[0] += self.radius_inner_px
        r = np.full_like(u, coeffs[-1], dtype=dtype)
        for c in reversed(coeffs[:-1]):
            r *= u
            r += dtype.type(c)
        return self.center_x_px + r * cos_phi, self.center_y_px + r * sin_phi

    def panorama_vectors(self) -> NDArray:
        """(3, rows, cols) unit directions (forward, right, down) of the panorama's pixels in
        the level frame at the gaze."""
        az, el = np.meshgrid(self.panorama_azimuths_rad(), self.panorama_elevations_rad())
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])

    def tilted_panorama_maps(self, camera_from_level: NDArray, vectors: NDArray | None = None
                             ) -> tuple[NDArray, NDArray]:
        """Float32 maps (map_x, map_y) of the level panorama seen through a tilted camera:
        each panorama pixel's level ray (`vectors`, default `panorama_vectors()`) turned by
        the 3 x 3 `camera_from_level` (conventions.level_from_camera(...).T) into the
        camera's frame, and the raw pixel that sees it."""
        v = self.panorama_vectors() if vectors is None else vectors
        turned = np.tensordot(np.asarray(camera_from_level, np.float64), v, axes=1)
        x, y = self.pixel_from_camera_vector(turned)
        return x.astype(np.float32), y.astype(np.float32)

    def with_changes(self, **changes: object) -> LensModel:
        """A copy with some fields changed (validated again)."""
        from dataclasses import fields, replace

        names = {f.name for f in fields(self) if f.init}
        unknown = set(changes) - names
        if unknown:
            raise LensError(f"unknown lens field(s): {', '.join(sorted(unknown))}")
        return replace(self, **changes)  # type: ignore[arg-type]
