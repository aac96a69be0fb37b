"""The mission against an autopilot it did not start: `homing-sitl mission --autopilot URL`.

    homing-sitl mission --autopilot udpin:127.0.0.1:14551 --world forest --out mission/

URL is where the autopilot's MAVLink arrives (udpin:HOST:PORT, or udp:HOST:PORT): the port
that MAVProxy's or mavlink-router's `--out`, PX4's onboard link (14540) or `homing-sitl run
--mavlink udpout:HOST:PORT` sends to; or an autopilot's TCP server, tcp:HOST:PORT (ArduPilot
SITL's SERIAL0 on 5760, no MAVProxy needed). The mission binds it (or connects) and shares
the link as
mavlink-router does (sitl/follow_process.py `MavlinkRelay`): the ground-station script and
the onboard tool talk through it; the follow camera (`homing-sitl camera --follow`) and the
truth recorder only listen. Per stage (learning flight, homing) a fresh camera and truth file,
as `start_sitl` gives per SITL session; the vehicle is the same and is not rebooted.

The truth (`truth.jsonl`, the same records as `homing-sitl run --truth`) is the autopilot's
own simulator state where it streams it (SIMSTATE of ArduPilot SITL, HIL_STATE_QUATERNION,
SIM_STATE: sitl/pose_follow.py), else its estimate LOCAL_POSITION_NED, which is the truth only
when no drift is simulated; `truth_info()` says which was used, and the summary carries it.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from homing.deploy.conventions import enu_from_ned
from homing.deploy.formats.truth import TruthRecord, TruthWriter
from homing.sitl.follow_process import CameraFollowProcess, MavlinkRelay
from homing.sitl.gcs_driver import MODE_NAMES
from homing.sitl.pose_follow import ESTIMATE, PoseTracker, PoseUnavailable

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402  (after MAVLINK20: MAVLink 2 framing)

TRUTH_HZ: Final = 20.0          # as homing-sitl run --truth writes at most
TRUTH_MAX_AGE_S: Final = 0.3    # no truth line from a pose older than this
SOURCE_NOTES: Final = {
    ESTIMATE: "the autopilot's estimate (LOCAL_POSITION_NED): the truth only when no "
              "odometry drift is simulated",
    "SIMSTATE": "ArduPilot SITL's simulator state (SIMSTATE)",
    "SIM_STATE": "the simulator state (SIM_STATE)",
    "HIL_STATE_QUATERNION": "the simulator's ground truth (HIL_STATE_QUATERNION)",
}


def relay_url(url: str) -> str:
    """The relay's end of an --autopilot URL: udpin:/udp:HOST:PORT (where the autopilot's
    datagrams arrive) -> udpout:HOST:PORT, tcp:HOST:PORT (an autopilot's TCP server) as it is;
    anything else is a ValueError saying what serves."""
    scheme, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in ("udpin", "udp", "tcp") or not host or not port.isdigit():
        raise ValueError(
            f"--autopilot {url!r}: give the UDP port the autopilot's MAVLink arrives at, "
            "udpin:HOST:PORT (e.g. MAVProxy --out udp:127.0.0.1:14551 -> "
            "udpin:127.0.0.1:14551; PX4's onboard link -> udpin:0.0.0.0:14540), or its TCP "
            "server, tcp:HOST:PORT (ArduPilot SITL: tcp:127.0.0.1:5760, which takes one client)")
    return f"tcp:{host}:{port}" if scheme == "tcp" else f"udpout:{host}:{port}"


class LinkTruth:
    """Listens on one relay output and writes truth.jsonl from what the autopilot says."""

    def __init__(self, url: str, path: Path, origin_enu_m: tuple[float, float]) -> None:
        self.path = path
        self.origin = origin_enu_m
        self.tracker = PoseTracker()
        self.sources: Counter[str] = Counter()
        self.mode: str | None = None
        self.armed: bool | None = None
        self._master = mavutil.mavlink_connection(url, dialect="ardupilotmega")
        self._writer = TruthWriter(path)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="link-truth", daemon=True)

    def start(self) -> LinkTruth:
        self._thread.start()
        return self

    def _loop(self) -> None:
        next_write = time.monotonic()
        while not self._stop.is_set():
            try:
                msg = self._master.recv_match(blocking=True, timeout=0.02)
            except (OSError, ValueError):
                msg = None
            now = time.monotonic()
            if msg is not None and msg.get_type() != "BAD_DATA":
                self._observe(msg, now)
            if now >= next_write:
                next_write = now + 1.0 / TRUTH_HZ
                self._write(now)

    def _observe(self, msg: Any, now: float) -> None:
        self.tracker.observe(msg, now)
        if (msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == self.tracker.system_id
                and msg.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID):
            self.mode = MODE_NAMES.get(msg.custom_mode, str(msg.custom_mode))
            self.armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def _write(self, now: float) -> None:
        try:
            pose = self.tracker.pose_at(now, TRUTH_MAX_AGE_S)
        except PoseUnavailable:
            return
        est = self.tracker.position.samples[-1][1]
        d_east, d_north = enu_from_ned([pose.north_m, pose.east_m])
        self.sources[pose.source] += 1
        self._writer.write(TruthRecord(
            t_s=round(now, 6), t_unix_s=round(time.time(), 6),
            east_m=round(self.origin[0] + float(d_east), 4),
            north_m=round(self.origin[1] + float(d_north), 4),
            up_m=round(-pose.down_m, 4) + 0.0, yaw_deg=round(math.degrees(pose.yaw_rad), 3),
            est_north_m=round(est[0], 4), est_east_m=round(est[1], 4),
            est_down_m=round(est[2], 4), armed=self.armed, mode=self.mode))

    def info(self) -> dict[str, Any]:
        """Which source the truth came from (the most used), with the counts of each."""
        source = self.sources.most_common(1)[0][0] if self.sources else None
        return {"source": source, "note": SOURCE_NOTES.get(source or "", "no pose heard"),
                "records_by_source": dict(self.sources), "file": str(self.path)}

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._writer.close()
        self._master.close()


@dataclass
class ExternalVehicle:
    """What a stage needs of the vehicle, as `SitlProcess` gives it for the stub."""

    peer_urls: list[str]          # [ground station, onboard tool]: talking relay outputs
    camera_url: str
    truth_path: Path
    truth: LinkTruth
    camera: CameraFollowProcess
    autopilot_url: str
    extra: dict[str, Any] = field(default_factory=dict)

    def truth_info(self) -> dict[str, Any]:
        return {**self.truth.info(), "autopilot": self.autopilot_url}


@contextmanager
def start_external(url: str, folder: Path, *, world: str, seed: int,
                   origin_enu_m: tuple[float, float], camera_size: int, camera_fps: float,
                   conditions: str = "clear") -> Iterator[ExternalVehicle]:
    """The relay on the autopilot's port, the follow camera (calibration in
    folder/calib.yaml, stderr in folder/camera.log) and the truth (folder/truth.jsonl)."""
    endpoint = relay_url(url)
    folder.mkdir(parents=True, exist_ok=True)
    with MavlinkRelay(endpoint) as relay:
        peers = [relay.add_output(talks_back=True), relay.add_output(talks_back=True)]
        camera_link, truth_link = relay.add_output(), relay.add_output()
        truth = LinkTruth(truth_link, folder / "truth.jsonl", origin_enu_m).start()
        camera = CameraFollowProcess(
            camera_link, "--calib-out", str(folder / "calib.yaml"),
            *(["--conditions", conditions] if conditions != "clear" else []),
            world=world, seed=seed, origin=origin_enu_m, camera_size=camera_size,
            camera_fps=camera_fps, calib=False, ready_timeout_s=240.0)
        try:
            with camera:
                yield ExternalVehicle(peers, camera.camera_url, truth.path, truth, camera, url)
        finally:
            truth.close()
            (folder / "camera.log").write_text(camera.stderr, encoding="utf-8")
