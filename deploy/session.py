"""What the onboard programs open from their options: the camera (at the decode reduction the
calibration allows) and the link to the autopilot.

    clock = LinkClock()                              # the autopilot's time, read from the link
    camera, unwarp_lens = camera_for(args, lens, clock=clock)  # UsageError naming the flag
    vehicle = connect(args, max_distance_m=15.0, clock=clock)  # the bridge's errors as they come

The camera's frames and the link's telemetry are timed on one clock, the link clock
(firmware_bridge/clock.py): the autopilot's time, which a SITL at --speedup N runs N times
faster than the wall; without one the camera times on the wall (time.monotonic()).
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

from homing.deploy.camera import (
    CameraError,
    CaptureSource,
    ImageFolderSource,
    decode_reduction,
    open_source,
    reduced_lens,
)
from homing.deploy.formats.cli import UsageError
from homing.deploy.lens import LensModel
from homing.deploy.options import camera_playback, link_config

if TYPE_CHECKING:
    from homing.firmware_bridge import LinkClock, MavlinkLink


def camera_for(args: argparse.Namespace, lens: LensModel, gray: bool = True,
               clock: LinkClock | None = None) -> tuple[Any, LensModel]:
    """The frame source and the calibration of the frames it delivers (reduced or not),
    timed on `clock` (the link clock) when given."""
    factor = decode_reduction(lens) if args.decode_reduce == "auto" else int(args.decode_reduce)
    try:
        unwarp_lens = reduced_lens(lens, factor)
    except ValueError as e:
        raise UsageError(f"--decode-reduce: {e}") from None
    fps, loop = camera_playback(args)
    try:
        timing: dict[str, Any] = ({} if clock is None else
                                  {"clock": clock.now, "boot_clock": clock.at_boot})
        source = open_source(args.camera, gray=gray, reduction=factor,
                             stall_timeout_s=args.camera_stall, fps=fps, loop=loop, **timing)
    except (CameraError, ValueError) as e:
        raise UsageError(f"--camera: {e}") from None
    if (fps is not None or loop) and not _played_back(source):
        flag = "--camera-fps" if fps is not None else "--camera-loop"
        raise UsageError(f"{flag}: only for an image folder or a video file, not the live "
                         f"camera {args.camera!r}")
    return source, unwarp_lens


def link_clock() -> LinkClock:
    """A new link clock, for the camera (opened first) and the link (connected later)."""
    from homing.firmware_bridge import LinkClock

    return LinkClock()


def _played_back(source: Any) -> bool:
    """A source we play at our own pace (a folder, a video file), not a live camera."""
    return isinstance(source, ImageFolderSource) or (isinstance(source, CaptureSource)
                                                     and source.kind == "file")


def connect(args: argparse.Namespace, max_distance_m: float = 15.0,
            clock: LinkClock | None = None) -> MavlinkLink:
    """The bridge's link from the link options, with the geofence radius, keeping `clock`."""
    from homing.firmware_bridge import MavlinkLink, SafetyLimits

    return MavlinkLink.connect(link_config(args),
                               limits=SafetyLimits(max_distance_m=max_distance_m), clock=clock)
