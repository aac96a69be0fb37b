"""`homing-sitl recording`: a learning flight recorded as a field team records one, a camera
video and the autopilot's telemetry log, each on its own clock, with the truth beside them.

    homing-sitl recording --pattern spiral --out rec/ [--size 480] [--fps 10] [--speed 0.5]
        [--video-start 7.3] [--seed 1] [--conditions clear]

The simulated vehicle flies the pattern's points in order at `--speed`, turning towards the
next point as it goes (its yaw follows the path, smoothly). Written to `rec/`:

- `video.mp4`: raw donut frames at `--fps` (mp4v), the first at boot time `--video-start` s
  after the log's first message (the importer is not told: `homing-train import
  --sync-offset auto` finds it);
- `flight.tlog`: LOCAL_POSITION_NED at 10 Hz and ATTITUDE at 20 Hz, on the autopilot's boot
  clock (`time_boot_ms`), as a ground station logs them, from 2 s before the video to 2 s
  after it;
- `calib.yaml`: the simulated lens;
- `truth.json`: the video's start on the boot clock, the nest (local NED), the world.

Positions are local NED metres from the EKF origin at the nest; yaw is NED.
"""

from __future__ import annotations

import argparse
import json
import math
import struct
import sys
from pathlib import Path
from typing import Final

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.formats.calib import save_calibration
from homing.deploy.formats.progress import Progress
from homing.sitl.conditions import add_conditions_argument, load_conditions
from homing.sitl.learning_flight import add_pattern_arguments, pattern_offsets
from homing.sitl.render import DEFAULT_HEIGHT_M, CameraPose, Renderer, default_lens
from homing.sitl.world import WorldError, build_world

POSITION_HZ: Final = 10.0
ATTITUDE_HZ: Final = 20.0
LOG_MARGIN_S: Final = 2.0
TURN_RATE: Final = math.radians(90.0)  # the yaw's largest rate while it follows the path
UNIX_AT_BOOT_S: Final = 1.8e9           # the ground station's clock in the tlog's stamps


def path_times(offsets: NDArray[np.float64], speed_m_s: float) -> NDArray[np.float64]:
    """Arrival time at each point, flying the legs at `speed_m_s` from t = 0."""
    legs = np.hypot(*np.diff(offsets, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(legs / speed_m_s)])


def yaw_track(offsets: NDArray[np.float64], times: NDArray[np.float64], t_s: NDArray
              ) -> NDArray[np.float64]:
    """NED yaw at times t_s: towards the current leg's end, reached at TURN_RATE at most
    (integrated on a 0.01 s grid, so the yaw is smooth and its rate uneven)."""
    d = np.diff(offsets, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    grid = np.arange(times[0], times[-1] + 0.01, 0.01)
    leg = np.clip(np.searchsorted(times, grid, side="right") - 1, 0, len(heading) - 1)
    yaw = np.empty(len(grid))
    yaw[0] = heading[0]
    for i in range(1, len(grid)):
        err = heading[leg[i]] - yaw[i - 1]
        yaw[i] = yaw[i - 1] + float(np.clip(err, -TURN_RATE * 0.01, TURN_RATE * 0.01))
    return np.asarray(cv.wrap_angle(np.interp(t_s, grid, yaw)))


def position_at(offsets: NDArray[np.float64], times: NDArray[np.float64], t_s: NDArray
                ) -> NDArray[np.float64]:
    """(north, east) at times t_s along the legs (held at the ends)."""
    return np.stack([np.interp(t_s, times, offsets[:, 0]), np.interp(t_s, times, offsets[:, 1])],
                    axis=-1)


def tlog_record(mav: object, message: object, unix_s: float) -> bytes:
    """One tlog record: a big-endian uint64 of the logger's Unix microseconds, the frame."""
    return struct.pack(">Q", int(unix_s * 1e6)) + bytes(message.pack(mav))  # type: ignore[attr-defined]


def write_tlog(path: Path, t_boot: NDArray, north_east: NDArray, down: NDArray,
               pos_times: NDArray, att_times: NDArray) -> None:
    """The points `north_east` reached at boot times `t_boot` (down interpolated between
    them), logged at `pos_times` and, with the yaw of `yaw_track`, at `att_times`."""
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    records: list[tuple[float, bytes]] = []
    pos = position_at(north_east, t_boot, pos_times)
    for t, (n, e), d in zip(pos_times, pos, np.interp(pos_times, t_boot, down), strict=True):
        msg = mav2.MAVLink_local_position_ned_message(int(round(t * 1000)), float(n), float(e),
                                                      float(d), 0.0, 0.0, 0.0)
        records.append((float(t), tlog_record(mav, msg, UNIX_AT_BOOT_S + t)))
    for t, yaw in zip(att_times, yaw_track(north_east, t_boot, att_times), strict=True):
        msg = mav2.MAVLink_attitude_message(int(round(t * 1000)), 0.0, 0.0, float(yaw), 0.0,
                                            0.0, 0.0)
        records.append((float(t), tlog_record(mav, msg, UNIX_AT_BOOT_S + t)))
    records.sort(key=lambda r: r[0])
    path.write_bytes(b"".join(r for _, r in records))


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_pattern_arguments(p, "spiral")
    p.add_argument("--size", type=int, default=480, help="raw frame size, px (default 480)")
    p.add_argument("--fps", type=float, default=10.0, help="video frame rate (default 10)")
    p.add_argument("--speed", type=float, default=0.5, help="flight speed, m/s (default 0.5)")
    p.add_argument("--video-start", type=float, default=7.3, metavar="S",
                   help="boot time of the first video frame, s (the log starts "
                        f"{LOG_MARGIN_S} s earlier; default 7.3)")
    add_conditions_argument(p)
    p.add_argument("--out", type=Path, required=True, help="folder to write")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def record(args: argparse.Namespace) -> dict[str, object]:
    if not (args.fps > 0 and args.speed > 0 and args.size >= 64):
        raise ValueError("--fps and --speed must be positive and --size at least 64 px")
    if not args.video_start >= LOG_MARGIN_S:
        raise ValueError(f"--video-start must be at least {LOG_MARGIN_S} s (the log starts "
                         f"{LOG_MARGIN_S} s before the video)")
    world = build_world(args.world, args.seed)
    offsets = pattern_offsets(args.pattern, args.spacing, args.grid_size)
    lens = default_lens(args.size)
    t_path = path_times(offsets, args.speed) + args.video_start  # the video starts the path
    frame_t = np.arange(args.video_start, t_path[-1], 1.0 / args.fps)
    nest_enu = np.asarray(world.nest_enu_m, dtype=np.float64)
    ground0 = float(world.terrain_height_m(*nest_enu))
    renderer = Renderer(world, lens, conditions=load_conditions(args.conditions))
    args.out.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(args.out / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                             args.fps, (lens.image_width_px, lens.image_height_px))
    if not writer.isOpened():
        raise OSError(f"{args.out / 'video.mp4'}: OpenCV cannot write an mp4v video here")
    ne = position_at(offsets, t_path, frame_t)
    yaws = yaw_track(offsets, t_path, frame_t)
    down = np.empty(len(frame_t))
    try:
        with Progress(len(frame_t), "recording", unit="frames", enabled=not args.quiet) as bar:
            for i, ((n, e), yaw, t) in enumerate(zip(ne, yaws, frame_t, strict=True)):
                east, north = nest_enu + cv.enu_from_ned(np.array([n, e]))
                pose = CameraPose(float(east), float(north), float(yaw), DEFAULT_HEIGHT_M)
                writer.write(renderer.raw(pose, frame_index=i, time_s=float(t)))
                down[i] = -(renderer.camera_height_m(pose) - ground0)
                bar.update()
    finally:
        writer.release()
    t_end = frame_t[-1] + LOG_MARGIN_S
    write_tlog(args.out / "flight.tlog", t_path, offsets, np.interp(t_path, frame_t, down),
               np.arange(args.video_start - LOG_MARGIN_S, t_end, 1 / POSITION_HZ),
               np.arange(args.video_start - LOG_MARGIN_S, t_end, 1 / ATTITUDE_HZ))
    save_calibration(lens, args.out / "calib.yaml")
    truth = {"video_start_boot_s": args.video_start, "fps": args.fps, "frames": len(frame_t),
             "nest_ned_m": [0.0, 0.0], "speed_m_s": args.speed, "pattern": args.pattern,
             "world": {"kind": args.world, "seed": args.seed}, "conditions": args.conditions}
    (args.out / "truth.json").write_text(json.dumps(truth, indent=1) + "\n", encoding="utf-8")
    return truth


def run(args: argparse.Namespace) -> int:
    try:
        truth = record(args)
    except (WorldError, ValueError, OSError) as e:
        print(f"homing-sitl recording: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"out": str(args.out), "frames": truth["frames"],
                      "video_start_boot_s": truth["video_start_boot_s"]}))
    return 0
