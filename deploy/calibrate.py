"""`homing-calibrate`: fit the annulus of raw Kogeto frames, write calib.yaml and a preview.

    homing-calibrate FRAME [FRAME ...] --out calib.yaml [--preview preview.png]
                     [--flip/--no-flip] [--yaw-offset-deg X] [--elevation-deg MIN MAX]
    homing-calibrate --check calib.yaml FRAME [FRAME ...]
    homing-calibrate --verify FLIGHT/ [--calib calib.yaml]
    homing-calibrate --center CX,CY --radii RIN,ROUT --image-size W,H --out calib.yaml
                     [FRAME ...] [--preview preview.png] [--flip/--no-flip] [--yaw-offset DEG]

FRAME is an image file or a video file (evenly spaced frames are sampled from it). The fit sees
the centre and the rims; the mirror's sense of rotation, the camera's mounting yaw and the
elevations at the rims it cannot see, so they come from the options. A known geometry
(--center, --radii, --image-size) is written as given, without a search; a FRAME is then
optional and only used for the preview. Pixel coordinates have their origin at the centre of
the top-left pixel: a 1024 px wide image's centre is x = 511.5.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy.annulus import (
    AnnulusFit,
    AnnulusNotFound,
    FrameOutcome,
    check_annulus,
    fit_annulus_frames,
)
from homing.deploy.calib_verify import verify
from homing.deploy.conventions import column_of_relative_azimuth, relative_azimuth_deg
from homing.deploy.formats.calib import CalibrationError, load_calibration, save_calibration
from homing.deploy.formats.cli import ExitCode
from homing.deploy.formats.learning_flight import FlightError, read_flight
from homing.deploy.lens import LensError, LensModel
from homing.deploy.unwarp import FrameError, Unwarper, to_gray

DEFAULT_VIDEO_FRAMES = 8
GRID_STEP_DEG = 30
_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm"}
_VIDEO_SUFFIXES = {".avi", ".mp4", ".mkv", ".mov", ".mjpg", ".mjpeg", ".h264", ".webm"}


class VerifyFailed(Exception):
    """--verify: the flight's motion contradicts the calibration."""


class CalibrateError(Exception):
    """A user-facing failure: printed as one line, exit status 1."""


# --- reading frames -------------------------------------------------------------------------


def read_video_frames(path: Path, count: int) -> list[NDArray[np.uint8]]:
    """Up to `count` frames spread evenly over a video (all of them if it is shorter)."""
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise CalibrateError(f"{path}: not an image or a video that OpenCV can read")
        frames: list[NDArray[np.uint8]] = []
        ok, frame = cap.read()
        while ok:
            frames.append(frame)
            ok, frame = cap.read()
    finally:
        cap.release()
    if not frames:
        raise CalibrateError(f"{path}: not an image or a video that OpenCV can read")
    if len(frames) <= count:
        return frames
    picks = np.linspace(0, len(frames) - 1, count).round().astype(int)
    return [frames[i] for i in picks]


def read_frames(paths: Sequence[str], video_frames: int = DEFAULT_VIDEO_FRAMES
                ) -> list[NDArray[np.uint8]]:
    """Images and videos -> a list of uint8 frames (BGR or gray); one clear error per bad file."""
    frames: list[NDArray[np.uint8]] = []
    for name in paths:
        path = Path(name)
        if not path.is_file():
            raise CalibrateError(f"{path}: no such file")
        suffix = path.suffix.lower()
        image = None if suffix in _VIDEO_SUFFIXES else cv2.imread(str(path))
        if image is not None:
            frames.append(image)
        elif suffix in _IMAGE_SUFFIXES:  # do not hand it to the video decoder (it logs noise)
            raise CalibrateError(f"{path}: not an image that OpenCV can read")
        else:
            frames.extend(read_video_frames(path, video_frames))
    sizes = {f.shape[:2] for f in frames}
    if len(sizes) > 1:
        listed = ", ".join(f"{w} x {h}" for h, w in sorted(sizes))
        raise CalibrateError(f"frames differ in size ({listed}): give frames of one camera mode")
    return frames


# --- calibration ----------------------------------------------------------------------------


def lens_from_geometry(center: tuple[float, float], radii: tuple[float, float],
                       image_size: tuple[int, int], *, flip: bool, yaw_offset_deg: float,
                       elevation_deg: Sequence[float] | None) -> LensModel:
    """The calibrated lens; the elevation range defaults to LensModel's."""
    kwargs: dict[str, float] = {}
    if elevation_deg is not None:
        kwargs = {"elevation_min_deg": elevation_deg[0], "elevation_max_deg": elevation_deg[1]}
    return LensModel(image_size[0], image_size[1], center[0], center[1], radii[0], radii[1],
                     flip=flip, yaw_offset_deg=yaw_offset_deg, **kwargs)  # type: ignore[arg-type]


def lens_from_fit(fit: AnnulusFit, image_size: tuple[int, int], *, flip: bool,
                  yaw_offset_deg: float, elevation_deg: Sequence[float] | None) -> LensModel:
    return lens_from_geometry((fit.center_x_px, fit.center_y_px),
                              (fit.radius_inner_px, fit.radius_outer_px), image_size, flip=flip,
                              yaw_offset_deg=yaw_offset_deg, elevation_deg=elevation_deg)


def _pair(text: str, flag: str, form: str) -> tuple[float, float]:
    """'A,B' -> two finite numbers; errors name the flag and the form (e.g. CX,CY)."""
    try:
        a, b = (float(p) for p in text.split(","))
    except ValueError:  # not numbers, or not two of them
        a = b = math.nan
    if not (math.isfinite(a) and math.isfinite(b)):
        raise CalibrateError(f"{flag}: expected two numbers {form}, got {text!r}")
    return a, b


def known_geometry(center: str, radii: str, image_size: str) -> tuple[
        tuple[float, float], tuple[float, float], tuple[int, int]]:
    """--center CX,CY --radii RIN,ROUT --image-size W,H -> checked values; errors name the flag."""
    cx, cy = _pair(center, "--center", "CX,CY")
    r_in, r_out = _pair(radii, "--radii", "RIN,ROUT")
    w_f, h_f = _pair(image_size, "--image-size", "W,H")
    if w_f != int(w_f) or h_f != int(h_f) or w_f < 1 or h_f < 1:
        raise CalibrateError(f"--image-size: expected whole positive pixels W,H, got "
                             f"{image_size!r}")
    w, h = int(w_f), int(h_f)
    if not 0 < r_in < r_out:
        raise CalibrateError(f"--radii: need 0 < RIN < ROUT, got {r_in:g},{r_out:g}")
    if not (0 <= cx <= w - 1 and 0 <= cy <= h - 1):
        raise CalibrateError(f"--center: ({cx:g}, {cy:g}) lies outside the {w} x {h} image of "
                             f"--image-size (pixel centres run 0..{w - 1} and 0..{h - 1})")
    reach = min(cx, cy, w - 1 - cx, h - 1 - cy)
    if r_out > reach + 1.0:  # as LensModel: a rim may touch the frame's edge by a pixel
        raise CalibrateError(f"--radii: the outer circle ({r_out:g} px) leaves the {w} x {h} "
                             f"image around --center ({cx:g}, {cy:g}); at most {reach + 1.0:g}")
    return (cx, cy), (r_in, r_out), (w, h)


def residuals_document(fit: AnnulusFit, outcomes: Sequence[FrameOutcome]) -> dict[str, object]:
    doc: dict[str, object] = dict(fit.residuals.as_dict())
    rejected = {str(o.index): o.reason for o in outcomes if not o.used}
    if rejected:
        doc["rejected_frames"] = rejected
    return doc


# --- preview --------------------------------------------------------------------------------


def draw_raw(frame: NDArray[np.uint8], lens: LensModel, side_px: int) -> NDArray[np.uint8]:
    """The raw frame around the annulus with the fitted circles, scaled to side_px square."""
    bgr = cv2.cvtColor(to_gray(frame), cv2.COLOR_GRAY2BGR) if frame.ndim == 2 else frame.copy()
    half = int(math.ceil(1.15 * lens.radius_outer_px))
    cx, cy = lens.center_x_px, lens.center_y_px
    pad = cv2.copyMakeBorder(bgr, half, half, half, half, cv2.BORDER_CONSTANT, value=(0, 0, 0))
    x0, y0 = int(round(cx)), int(round(cy))
    crop = pad[y0:y0 + 2 * half + 1, x0:x0 + 2 * half + 1]
    scale = side_px / crop.shape[0]
    out = cv2.resize(crop, (side_px, side_px), interpolation=cv2.INTER_AREA)
    shift = 4  # sub-pixel drawing
    centre = (int(round((cx - x0 + half) * scale * (1 << shift))),
              int(round((cy - y0 + half) * scale * (1 << shift))))
    rims = ((lens.radius_inner_px, (0, 0, 255)), (lens.radius_outer_px, (0, 255, 0)))
    for radius, colour in rims:
        cv2.circle(out, centre, int(round(radius * scale * (1 << shift))), colour, 2, cv2.LINE_AA,
                   shift)
    cv2.drawMarker(out, (centre[0] >> shift, centre[1] >> shift), (0, 255, 255),
                   cv2.MARKER_CROSS, 24, 2)
    # The camera's forward direction (azimuth 0) is straight up from the centre.
    top = (centre[0] >> shift, int(round((cy - y0 + half - lens.radius_outer_px) * scale)))
    cv2.putText(out, "forward", (top[0] - 40, max(top[1] - 10, 20)), cv2.FONT_HERSHEY_SIMPLEX,
                0.8, (0, 255, 255), 2, cv2.LINE_AA)
    return out


def draw_panorama(panorama: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The unwarped panorama with an azimuth grid every 30 degrees (relative to the gaze,
    clockwise positive), labelled in a strip underneath."""
    rows, cols = panorama.shape
    pano = cv2.cvtColor(panorama, cv2.COLOR_GRAY2BGR)
    strip = np.zeros((28, cols, 3), np.uint8)
    for az in range(-180, 180, GRID_STEP_DEG):
        col = int(round(float(column_of_relative_azimuth(az))))
        colour = (0, 255, 255) if az == 0 else (0, 200, 0)
        cv2.line(pano, (col, 0), (col, rows - 1), colour, 1)
        label = f"{relative_azimuth_deg(col):+.0f}" if az else "0 gaze"
        cv2.putText(strip, label, (min(max(col - 18, 0), cols - 70), 20),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.55, colour, 1, cv2.LINE_AA)
    return np.vstack([pano, strip])


def make_preview(frame: NDArray[np.uint8], lens: LensModel) -> NDArray[np.uint8]:
    panel = draw_panorama(Unwarper(lens)(frame))
    width = panel.shape[1]
    raw = draw_raw(frame, lens, min(900, width))
    canvas = np.zeros((raw.shape[0], width, 3), np.uint8)
    x0 = (width - raw.shape[1]) // 2
    canvas[:, x0:x0 + raw.shape[1]] = raw
    return np.vstack([canvas, panel])


def write_png(path: Path, image: NDArray[np.uint8]) -> None:
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise CalibrateError(f"{path}: could not encode the preview")
    try:
        path.write_bytes(data.tobytes())
    except OSError as e:
        raise CalibrateError(f"{path}: cannot write the preview ({e.strerror or e})") from None


# --- the command ----------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, not usage + error
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="homing-calibrate", description=__doc__.split("\n\n")[0],
                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("frames", nargs="*", metavar="FRAME", help="raw frames: images or videos")
    p.add_argument("--out", type=Path, help="calibration file to write (calib.yaml)")
    p.add_argument("--preview", type=Path, help="PNG: fitted circles + unwarped panorama")
    p.add_argument("--check", type=Path, metavar="CALIB",
                   help="measure this calibration on the frames instead; fails where the frames "
                        "show no rims at its circles or rims elsewhere")
    p.add_argument("--verify", type=Path, metavar="FLIGHT",
                   help="check a learning flight's calibration (its own, or --calib) against "
                        "the flight's motion: handedness and forward offset; fails on a "
                        "mismatch (docs/calibrate.md)")
    p.add_argument("--calib", type=Path, metavar="CALIB",
                   help="with --verify: the calibration to check (default: the flight's)")
    p.add_argument("--center", metavar="CX,CY",
                   help="known annulus centre (px; origin at the top-left pixel's centre): "
                        "write the geometry as given, no search")
    p.add_argument("--radii", metavar="RIN,ROUT", help="known inner and outer radius (px)")
    p.add_argument("--image-size", metavar="W,H", help="raw frame size of the known geometry")
    p.add_argument("--flip", action=argparse.BooleanOptionalAction, default=True,
                   help="the mirror reverses the sense of rotation (default: yes, a Kogeto Dot)")
    p.add_argument("--yaw-offset-deg", "--yaw-offset", dest="yaw_offset_deg", type=float,
                   default=0.0, metavar="DEG",
                   help="camera forward relative to the vehicle's forward, clockwise (deg)")
    p.add_argument("--elevation-deg", type=float, nargs=2, metavar=("MIN", "MAX"),
                   help="elevations at the outer and inner rim (default -30 30)")
    p.add_argument("--video-frames", type=int, default=DEFAULT_VIDEO_FRAMES,
                   help=f"frames sampled from each video (default {DEFAULT_VIDEO_FRAMES})")
    return p


def _writable(path: Path, what: str) -> None:
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise CalibrateError(f"{path}: is a directory, cannot write the {what} there")
    if not parent.is_dir():
        raise CalibrateError(f"{path}: cannot write the {what}: {parent} does not exist")
    if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise CalibrateError(f"{path}: cannot write the {what}: permission denied")


def run_check(calib: Path, frames: list[NDArray[np.uint8]], names: Sequence[str]) -> int:
    """Per frame, the measures and a verdict on stdout; fails (one line on stderr) if any frame
    lacks the evidence of rims at the calibration's circles or disagrees with them."""
    lens = load_calibration(calib)
    failed: list[str] = []
    for i, frame in enumerate(frames):
        Unwarper(lens).check_frame(frame)
        where = names[i] if len(frames) == len(names) else f"frame {i}"
        try:
            check = check_annulus(frame, lens.center_x_px, lens.center_y_px,
                                  lens.radius_inner_px, lens.radius_outer_px)
        except AnnulusNotFound as e:
            print(f"{where}: FAIL: {e}")
            failed.append(f"{where}: {e}")
            continue
        fields = " ".join(f"{k}={v:.3f}" for k, v in check.as_dict().items())
        problems = check.problems()
        print(f"{where}: {fields} {'FAIL: ' + '; '.join(problems) if problems else 'ok'}")
        if problems:
            failed.append(f"{where}: {'; '.join(problems)}")
    if failed:
        raise CalibrateError(f"{calib} does not match {len(failed)} of {len(frames)} frame(s): "
                             f"{failed[0]}" + (" (see stdout for the others)" if len(failed) > 1
                                               else ""))
    return ExitCode.OK


def run_calibrate(args: argparse.Namespace, frames: list[NDArray[np.uint8]]) -> int:
    fit, outcomes = fit_annulus_frames(frames)
    h, w = frames[0].shape[:2]
    lens = lens_from_fit(fit, (w, h), flip=args.flip, yaw_offset_deg=args.yaw_offset_deg,
                         elevation_deg=args.elevation_deg)
    try:
        save_calibration(lens, args.out, extra={
            "residuals": residuals_document(fit, outcomes),
            "source": [str(f) for f in args.frames],
        })
    except OSError as e:
        raise CalibrateError(f"{args.out}: cannot write the calibration ({e.strerror or e})"
                             ) from None
    if args.preview:
        best = min((o for o in outcomes if o.used and o.fit),
                   key=lambda o: o.fit.residuals.rms_outer_px)  # type: ignore[union-attr]
        write_png(args.preview, make_preview(frames[best.index], lens))
    r = fit.residuals
    print(f"centre ({fit.center_x_px:.2f}, {fit.center_y_px:.2f}) px, radii "
          f"{fit.radius_inner_px:.2f} / {fit.radius_outer_px:.2f} px, rms "
          f"{r.rms_inner_px:.2f} / {r.rms_outer_px:.2f} px, frames {r.frames_used} used "
          f"{r.frames_rejected} rejected -> {args.out}")
    for o in outcomes:
        if not o.used:
            print(f"  frame {o.index} rejected: {o.reason}")
    return ExitCode.OK


def run_known(args: argparse.Namespace, frames: list[NDArray[np.uint8]]) -> int:
    (cx, cy), (r_in, r_out), (w, h) = known_geometry(args.center, args.radii, args.image_size)
    if frames and frames[0].shape[:2] != (h, w):
        fh, fw = frames[0].shape[:2]
        raise CalibrateError(f"--image-size: {w} x {h}, but the frames are {fw} x {fh}")
    if args.preview is not None and not frames:
        raise CalibrateError("--preview needs a FRAME to draw the known geometry on")
    lens = lens_from_geometry((cx, cy), (r_in, r_out), (w, h), flip=args.flip,
                              yaw_offset_deg=args.yaw_offset_deg, elevation_deg=args.elevation_deg)
    try:
        save_calibration(lens, args.out, extra={"source": "known geometry (--center, --radii, "
                                                          "--image-size)"})
    except OSError as e:
        raise CalibrateError(f"{args.out}: cannot write the calibration ({e.strerror or e})"
                             ) from None
    if args.preview is not None:
        write_png(args.preview, make_preview(frames[0], lens))
    print(f"known geometry: centre ({cx:g}, {cy:g}) px, radii {r_in:g} / {r_out:g} px, "
          f"{w} x {h} -> {args.out}")
    return ExitCode.OK


def run_verify(flight_dir: Path, calib: Path | None) -> int:
    """The verification on stdout (JSON); fails (one line on stderr) on a mismatch."""
    flight = read_flight(flight_dir)
    lens = None if calib is None else load_calibration(calib)
    result = verify(flight, lens)
    print(json.dumps(result.as_dict()))
    name = calib if calib is not None else flight_dir / "meta.json"
    if result.verdict in ("mirrored", "offset"):
        raise VerifyFailed(f"{name}: {result.reason}")
    if result.verdict == "inconclusive":
        print(f"homing-calibrate: warning: {flight_dir}: {result.reason}", file=sys.stderr)
    return ExitCode.OK


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.verify is not None:
            if args.out is not None or args.check is not None or args.frames:
                raise CalibrateError("--verify FLIGHT takes no frames, --out or --check")
            return run_verify(args.verify, args.calib)
        if args.calib is not None:
            raise CalibrateError("--calib is for --verify FLIGHT")
        if args.check is None and args.out is None:
            raise CalibrateError("give --out calib.yaml (or --check calib.yaml)")
        if args.video_frames < 1:
            raise CalibrateError(f"--video-frames must be at least 1, got {args.video_frames}")
        if args.out is not None:
            _writable(args.out, "calibration")
        if args.preview is not None:
            _writable(args.preview, "preview")
        if args.check is not None and not args.check.is_file():
            raise CalibrateError(f"{args.check}: no such calibration file")
        known = [args.center, args.radii, args.image_size]
        if any(v is not None for v in known):
            if None in known:
                raise CalibrateError("a known geometry needs all of --center, --radii and "
                                     "--image-size")
            if args.check is not None or args.out is None:
                raise CalibrateError("a known geometry is written with --out calib.yaml "
                                     "(not with --check)")
            return run_known(args, read_frames(args.frames, args.video_frames))
        if not args.frames:
            raise CalibrateError("give at least one FRAME (or a known geometry: --center, "
                                 "--radii, --image-size)")
        frames = read_frames(args.frames, args.video_frames)
        if args.check is not None:
            return run_check(args.check, frames, args.frames)
        return run_calibrate(args, frames)
    except (CalibrateError, CalibrationError, LensError, FrameError, FlightError,
            VerifyFailed) as e:
        print(f"homing-calibrate: {e}", file=sys.stderr)
    except AnnulusNotFound as e:
        print(f"homing-calibrate: no annulus found: {e}", file=sys.stderr)
    return ExitCode.ERROR


if __name__ == "__main__":
    sys.exit(main())
