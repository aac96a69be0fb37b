"""The follow camera from Python (tests, benchmarks): `homing-sitl camera --follow` in a
subprocess, and a UDP relay that shares one ground station's MAVLink link with listeners.

The follow camera never asks for telemetry, so it must hear a link whose rates someone else
set: on a real setup MAVProxy's --out or mavlink-router, here `MavlinkRelay`:

    with SitlProcess(peers=1) as sitl, MavlinkRelay(sitl.mavlink_urls[0]) as relay:
        gcs_url = relay.add_output(talks_back=True)      # the ground station: udpin:...
        cam_url = relay.add_output()                     # a listener: udpin:...
        with CameraFollowProcess(cam_url, world="landmarks") as camera:
            ...   # camera.camera_url, camera.status_lines(), camera.stderr

The relay forwards everything the autopilot sends (datagrams of a udpout: endpoint, or the
byte stream of a tcp: server) to each output (muted ones excepted) and what the talking-back
outputs send to the autopilot, as mavlink-router does.
"""

from __future__ import annotations

import json
import os
import queue
import selectors
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from homing.sitl.process import ChildProcess, SitlError, free_port


class MavlinkRelay:
    """Shares one autopilot link with several peers on loopback UDP, as mavlink-router does.

    `udpout:HOST:PORT`: binds the port an autopilot's udpout endpoint sends to (the autopilot
    is whoever sends there). `tcp:HOST:PORT`: connects to an autopilot's TCP server (ArduPilot
    SITL's 5760, which takes one client) and relays its byte stream; pymavlink's parser joins
    frames split across datagrams, so the stream is forwarded in the chunks it arrives in."""

    def __init__(self, autopilot_url: str, connect_timeout_s: float = 10.0) -> None:
        scheme, host, port = autopilot_url.split(":")
        if scheme not in ("udpout", "tcp"):
            raise ValueError(f"the relay needs the autopilot's udpout: endpoint or tcp: server, "
                             f"got {autopilot_url!r}")
        self._tcp: socket.socket | None = None
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if scheme == "tcp":
            try:
                self._tcp = socket.create_connection((host, int(port)),
                                                     timeout=connect_timeout_s)
            except OSError as e:
                self._sock.close()
                raise SitlError(f"cannot connect to the autopilot at {autopilot_url}: {e}"
                                ) from None
            self._tcp.setblocking(False)
            self._sock.bind(("127.0.0.1", 0))   # the peers' datagrams come back here
        else:
            self._sock.bind((host, int(port)))
        self._sock.setblocking(False)
        self._autopilot: tuple[str, int] | None = None
        self._outputs: dict[tuple[str, int], bool] = {}   # address -> talks back
        self.muted: set[str] = set()
        self.forwarded = 0
        self.autopilot_closed = False   # tcp: the server ended the connection
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="mavlink-relay", daemon=True)

    def add_output(self, talks_back: bool = False) -> str:
        """A new output on a free loopback port; returns the URL its peer listens on."""
        address = ("127.0.0.1", free_port(socket.SOCK_DGRAM))
        self._outputs[address] = talks_back
        return f"udpin:{address[0]}:{address[1]}"

    def start(self) -> MavlinkRelay:
        self._thread.start()
        return self

    def _loop(self) -> None:
        with selectors.DefaultSelector() as sel:
            sel.register(self._sock, selectors.EVENT_READ)
            if self._tcp is not None:
                sel.register(self._tcp, selectors.EVENT_READ)
            while not self._stop.is_set():
                for key, _ in sel.select(0.1):
                    if key.fileobj is self._tcp:
                        self._read_tcp(sel)
                    else:
                        self._read_udp()

    def _read_udp(self) -> None:
        while True:
            try:
                data, sender = self._sock.recvfrom(65535)
            except (BlockingIOError, ConnectionRefusedError):
                return
            self._route(data, sender)

    def _read_tcp(self, sel: selectors.BaseSelector) -> None:
        assert self._tcp is not None
        try:
            data = self._tcp.recv(65507)   # at most one UDP datagram
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            self.autopilot_closed = True
            sel.unregister(self._tcp)
            return
        self._fan_out(data)

    def _route(self, data: bytes, sender: tuple[str, int]) -> None:
        if sender in self._outputs:
            if self._outputs.get(sender):
                self._to_autopilot(data)
            return
        if self._tcp is not None:
            return   # a stranger on the relay's own port: the autopilot is on TCP
        self._autopilot = sender  # anyone else is the autopilot's endpoint
        self._fan_out(data)

    def _fan_out(self, data: bytes) -> None:
        for address in list(self._outputs):
            if f"udpin:{address[0]}:{address[1]}" not in self.muted:
                self._send(data, address)
                self.forwarded += 1

    def _to_autopilot(self, data: bytes) -> None:
        if self._tcp is not None:
            if not self.autopilot_closed:
                try:
                    self._tcp.setblocking(True)   # a datagram is small: sendall finishes
                    self._tcp.sendall(data)
                except OSError:
                    self.autopilot_closed = True
                finally:
                    self._tcp.setblocking(False)
        elif self._autopilot is not None:
            self._send(data, self._autopilot)

    def _send(self, data: bytes, address: tuple[str, int]) -> None:
        try:
            self._sock.sendto(data, address)
        except (BlockingIOError, ConnectionRefusedError):
            pass  # a listener that is not there yet loses the datagram, as on a radio

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._sock.close()
        if self._tcp is not None:
            self._tcp.close()

    def __enter__(self) -> MavlinkRelay:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


class CameraFollowProcess(ChildProcess):
    """`homing-sitl camera --follow URL` in a subprocess on a free port; its JSON lines kept."""

    def __init__(self, follow_url: str, *extra_args: str, world: str = "landmarks",
                 seed: int = 1, origin: tuple[float, float] | None = None,
                 camera_size: int = 240, camera_fps: float = 15.0, calib: bool = True,
                 ready_timeout_s: float = 60.0) -> None:
        self.tmp = Path(tempfile.mkdtemp(prefix="homing-camera-"))
        self.calib_path = self.tmp / "calib.yaml" if calib else None
        args = [sys.executable, "-m", "homing.sitl.cli", "camera", "--follow", follow_url,
                "--world", world, "--seed", str(seed), "--camera-port", str(free_port()),
                "--camera-size", str(camera_size), "--camera-fps", str(camera_fps)]
        if origin is not None:
            args += ["--origin", f"{origin[0]},{origin[1]}"]
        if self.calib_path:
            args += ["--calib-out", str(self.calib_path)]
        self.args = args + list(extra_args)
        self.ready_timeout_s = ready_timeout_s
        self.process: subprocess.Popen[str] | None = None
        self.ready: dict[str, Any] = {}
        self.lines: list[dict[str, Any]] = []     # every JSON line of its stdout
        self._stderr: list[str] = []
        self._ready_q: queue.Queue[dict[str, Any] | None] = queue.Queue()

    @property
    def camera_url(self) -> str:
        return str(self.ready["camera_url"])

    @property
    def stderr(self) -> str:
        return "".join(self._stderr)

    def status_lines(self) -> list[dict[str, Any]]:
        return [x for x in self.lines if x.get("event") == "status"]

    def start(self) -> CameraFollowProcess:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.process = subprocess.Popen(self.args, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True, env=env)
        threading.Thread(target=self._stdout, daemon=True).start()
        threading.Thread(target=lambda: self._stderr.extend(iter(
            self.process.stderr.readline, "")), daemon=True).start()  # type: ignore[union-attr]
        try:
            doc = self._ready_q.get(timeout=self.ready_timeout_s)
        except queue.Empty:
            doc = None
        if doc is None:
            self.stop()
            raise SitlError(f"homing-sitl camera not ready in {self.ready_timeout_s:g} s: "
                            f"{self.stderr[-2000:]}")
        self.ready = doc
        return self

    def _stdout(self) -> None:
        assert self.process is not None and self.process.stdout is not None
        for line in self.process.stdout:
            try:
                doc = json.loads(line)
            except json.JSONDecodeError:
                continue
            self.lines.append(doc)
            if doc.get("event") == "ready":
                self._ready_q.put(doc)
        self._ready_q.put(None)

    def wait_status(self, probe: Any, timeout_s: float) -> dict[str, Any]:
        """The first status line (after now) for which `probe(line)` is true."""
        seen = len(self.lines)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in self.lines[seen:]:
                if line.get("event") == "status" and probe(line):
                    return line
            time.sleep(0.05)
        raise SitlError(f"no such status line within {timeout_s:g} s; last: "
                        f"{self.status_lines()[-1:]}")
