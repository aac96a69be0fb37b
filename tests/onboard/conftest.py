"""Fixtures of the onboard tests: an MJPEG server on 127.0.0.1, small calibrations (and the
fake vehicle's folder on sys.path: onboard_fakes.py)."""

from __future__ import annotations

import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

BOUNDARY = "homingframe"


def jpeg_of(value: int, size: tuple[int, int] = (64, 48)) -> bytes:
    image = np.full((size[1], size[0], 3), value, np.uint8)
    ok, buf = cv2.imencode(".jpg", image)
    assert ok
    return buf.tobytes()


class MjpegServer:
    """Serves frames of increasing brightness at `fps`; `stall` freezes every connection
    without closing it; `connections` counts the clients that connected."""

    def __init__(self, fps: float = 30.0, stamp_offset_s: float | None = 0.0,
                 header: str = "X-Capture-Time-Monotonic") -> None:
        self.fps = fps
        self.stall = threading.Event()
        self.connections = 0
        self.sent = 0
        self.stamp_offset_s = stamp_offset_s   # capture time = send time - offset; None: no stamp
        self.header = header
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: object) -> None:
                pass

            def do_GET(self) -> None:  # noqa: N802 (http.server's name)
                server.connections += 1
                self.send_response(200)
                self.send_header("Content-Type",
                                 f"multipart/x-mixed-replace; boundary={BOUNDARY}")
                self.end_headers()
                try:
                    while not server.closed.is_set():
                        if server.stall.is_set():
                            time.sleep(0.02)
                            continue
                        data = jpeg_of(server.sent % 256)
                        head = (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                                f"Content-Length: {len(data)}\r\n")
                        if server.stamp_offset_s is not None:
                            stamp = time.monotonic() - server.stamp_offset_s
                            head += f"{server.header}: {stamp:.6f}\r\n"
                        self.wfile.write(head.encode() + b"\r\n" + data + b"\r\n")
                        self.wfile.flush()
                        server.sent += 1
                        time.sleep(1.0 / server.fps)
                except (BrokenPipeError, ConnectionResetError):
                    pass

        self.closed = threading.Event()
        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/stream.mjpg"
        self._thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self) -> MjpegServer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.closed.set()
        self.httpd.shutdown()
        self.httpd.server_close()
        self._thread.join(timeout=5)


@pytest.fixture
def mjpeg_server():
    with MjpegServer() as server:
        yield server


@pytest.fixture
def mjpeg_factory():
    return MjpegServer


class TcpRelay:
    """A byte relay on 127.0.0.1 in front of a TCP server (e.g. a camera stream); `cut` stops
    forwarding the server's bytes without closing anything, as a camera that freezes."""

    def __init__(self, upstream_host: str, upstream_port: int) -> None:
        import socket

        self.upstream = (upstream_host, upstream_port)
        self.cut = threading.Event()
        self.closed = threading.Event()
        self._socket = socket
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(0.2)
        self.port = self.listener.getsockname()[1]
        self._threads: list[threading.Thread] = []
        self._conns: list = []

    def _pump(self, src, dst, cuttable: bool) -> None:
        try:
            while not self.closed.is_set():
                try:
                    data = src.recv(65536)
                except TimeoutError:
                    continue
                if not data:
                    break
                while cuttable and self.cut.is_set() and not self.closed.is_set():
                    time.sleep(0.02)     # hold the bytes back: the stream freezes
                dst.sendall(data)
        except OSError:
            pass

    def _serve(self) -> None:
        while not self.closed.is_set():
            try:
                client, _ = self.listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            upstream = self._socket.create_connection(self.upstream, timeout=5)
            for s in (client, upstream):
                s.settimeout(0.2)
                self._conns.append(s)
            for src, dst, cuttable in ((client, upstream, False), (upstream, client, True)):
                t = threading.Thread(target=self._pump, args=(src, dst, cuttable), daemon=True)
                t.start()
                self._threads.append(t)

    def __enter__(self) -> TcpRelay:
        t = threading.Thread(target=self._serve, daemon=True)
        t.start()
        self._threads.append(t)
        return self

    def __exit__(self, *exc: object) -> None:
        self.closed.set()
        self.listener.close()
        for t in self._threads:
            t.join(timeout=2)
        for s in self._conns:
            s.close()


@pytest.fixture
def tcp_relay():
    return TcpRelay


@pytest.fixture(scope="session")
def small_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A model trained once per session for the SITL tests (onboard_sitl_support)."""
    from onboard_sitl_support import train_small_model

    return train_small_model(tmp_path_factory.mktemp("model"))
