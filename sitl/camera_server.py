"""The simulated camera as an IP camera does it: MJPEG over HTTP.

    GET /stream.mjpg    multipart/x-mixed-replace; one JPEG part per rendered frame
    GET /snapshot.jpg   the newest frame as a single JPEG

Each part carries its capture time (the moment the true pose was sampled) on this host's
time.monotonic() clock, which deploy's frame sources read (docs/sitl.md), and, from the SITL,
on the simulated autopilot's clock (seconds since its boot, the clock of its time_boot_ms;
at `--speedup N` that clock runs N times faster than the wall):
    X-Capture-Time-Monotonic: <s>        part header
    X-Capture-Time-Unix: <s>             part header (wall clock, for logs)
    X-Capture-Time-Boot: <s>             part header (the autopilot's clock; only with `times`)
    X-Frame-Seq: <n>                     part header
    COM segment "capture_time_monotonic=<s> capture_time_unix=<s> [capture_time_boot=<s>]
    seq=<n>" in the JPEG itself
so that the stamp survives a proxy that drops part headers. cv2.VideoCapture(url) (FFmpeg's
mpjpeg demuxer) opens the stream as it opens a real camera's.

Frames are rendered only while someone is watching, at `fps` (0: as fast as rendering allows).
The frame function is anything returning (BGR or gray uint8 image, capture time); the SITL
passes the renderer at the vehicle's true pose. A frame function with nothing true to show
(the follow camera without a fresh pose) raises FrameUnavailable after waiting a little: the
stream then sends nothing, and /snapshot.jpg answers 503 with the reason.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Final, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

BOUNDARY: Final = "homingframe"
FrameFunction = Callable[[], tuple[NDArray[np.uint8], float]]


class FrameTimes(Protocol):
    """The clock of a frame function's capture times (the SITL's simulated clock)."""

    def wall_s(self, t_s: float) -> float:
        """This host's time.monotonic() at capture time `t_s`."""
        ...

    def boot_s(self, t_s: float) -> float:
        """The autopilot's time since boot at capture time `t_s`."""
        ...


class FrameUnavailable(Exception):
    """No frame now (the reason is the message); the frame function waited before raising."""


@dataclass(frozen=True)
class EncodedFrame:
    seq: int
    t_capture_s: float       # time.monotonic() when the pose was sampled
    t_unix_s: float
    jpeg: bytes
    t_boot_s: float | None = None   # the autopilot's time since boot then (with `times`)


def jpeg_with_comment(image: NDArray[np.uint8], comment: str, quality: int = 90) -> bytes:
    """JPEG-encode and put `comment` in a COM segment right after the JFIF header."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"JPEG encoding failed for an image of shape {image.shape}")
    data = buf.tobytes()
    text = comment.encode("ascii")
    segment = b"\xff\xfe" + (len(text) + 2).to_bytes(2, "big") + text
    at = 2
    if data[2:4] == b"\xff\xe0":  # keep APP0 (JFIF) first, as the standard wants
        at = 4 + int.from_bytes(data[4:6], "big")
    return data[:at] + segment + data[at:]


class CameraServer:
    """Serves frames from `frame_function` on http://HOST:PORT/stream.mjpg."""

    def __init__(self, frame_function: FrameFunction, *, host: str = "127.0.0.1",
                 port: int = 5600, fps: float = 15.0, jpeg_quality: int = 90,
                 times: FrameTimes | None = None) -> None:
        """`fps` on the wall; `times`: the clock of the frame function's capture times (None:
        time.monotonic(), and no X-Capture-Time-Boot)."""
        if not fps >= 0:
            raise ValueError(f"camera fps must be >= 0, got {fps}")
        self._frame_function = frame_function
        self._times = times
        self.fps = float(fps)
        self.jpeg_quality = int(jpeg_quality)
        self._latest: EncodedFrame | None = None
        self._cond = threading.Condition()
        self._render_lock = threading.Lock()  # the stream and /snapshot.jpg render in turn
        self._viewers = 0
        self._stop = threading.Event()
        self.frames_rendered = 0
        self.render_seconds = 0.0
        self.error: str | None = None
        self._httpd = ThreadingHTTPServer((host, port), self._handler_class())
        self._httpd.daemon_threads = True
        self._threads: list[threading.Thread] = []

    @property
    def port(self) -> int:
        return int(self._httpd.server_address[1])

    @property
    def url(self) -> str:
        return f"http://{self._httpd.server_address[0]}:{self.port}/stream.mjpg"

    def start(self) -> CameraServer:
        for target, name in ((self._httpd.serve_forever, "camera-http"),
                             (self._render_loop, "camera-render")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._threads:  # shutdown() waits for serve_forever, which must have started
            self._httpd.shutdown()
        self._httpd.server_close()
        for t in self._threads:
            t.join(timeout=5.0)

    def __enter__(self) -> CameraServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- rendering -----------------------------------------------------------------------

    def render_one(self) -> EncodedFrame:
        """Render, stamp and encode one frame now; it becomes the newest frame."""
        with self._render_lock:
            return self._render_locked()

    def _render_locked(self) -> EncodedFrame:
        t0 = time.perf_counter()
        image, t_frame = self._frame_function()
        t_capture, t_boot = t_frame, None
        if self._times is not None:
            t_capture, t_boot = self._times.wall_s(t_frame), self._times.boot_s(t_frame)
        t_unix = time.time() - (time.monotonic() - t_capture)
        seq = (self._latest.seq + 1) if self._latest else 0
        boot = "" if t_boot is None else f"capture_time_boot={t_boot:.6f} "
        comment = (f"capture_time_monotonic={t_capture:.6f} capture_time_unix={t_unix:.6f} "
                   f"{boot}seq={seq}")
        frame = EncodedFrame(seq, t_capture, t_unix,
                             jpeg_with_comment(image, comment, self.jpeg_quality), t_boot)
        with self._cond:
            self._latest = frame
            self.frames_rendered += 1
            self.render_seconds += time.perf_counter() - t0
            self._cond.notify_all()
        return frame

    def _render_loop(self) -> None:
        period = 1.0 / self.fps if self.fps > 0 else 0.0
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self._cond:
                while self._viewers == 0 and not self._stop.is_set():
                    self._cond.wait(0.5)
                    next_t = time.monotonic()
            if self._stop.is_set():
                return
            try:
                self.render_one()
            except FrameUnavailable:
                next_t = time.monotonic()
                continue
            except Exception as e:  # a broken frame function must not kill the stream silently
                self.error = f"{type(e).__name__}: {e}"
                self._stop.wait(0.5)
                continue
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()  # slower than the rate: as fast as rendering allows

    def _wait_frame(self, after_seq: int, timeout_s: float) -> EncodedFrame | None:
        with self._cond:
            self._cond.wait_for(lambda: self._stop.is_set() or (
                self._latest is not None and self._latest.seq > after_seq), timeout_s)
            latest = self._latest
        return latest if latest is not None and latest.seq > after_seq else None

    def _viewer(self, delta: int) -> None:
        with self._cond:
            self._viewers += delta
            self._cond.notify_all()

    # --- HTTP ----------------------------------------------------------------------------

    def _handler_class(self) -> type[BaseHTTPRequestHandler]:
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.0"
            server_version = "homing-sitl-camera/1"

            def log_message(self, format: str, *args: Any) -> None:  # quiet
                pass

            def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
                path = self.path.split("?", 1)[0]
                if path == "/stream.mjpg":
                    self._stream()
                elif path in ("/snapshot.jpg", "/image.jpg"):
                    self._snapshot()
                else:
                    body = b"homing-sitl camera: GET /stream.mjpg or /snapshot.jpg\n"
                    self.send_response(404)
                    self.send_header("Content-Type", "text/plain")
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)

            def _snapshot(self) -> None:
                try:
                    frame = server.render_one()
                except FrameUnavailable as e:
                    body = f"homing-sitl camera: no frame: {e}\n".encode()
                    self.send_response(503)
                    self.send_header("Content-Type", "text/plain")
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                    return
                self.send_response(200)
                self.send_header("Content-Type", "image/jpeg")
                self.send_header("Content-Length", str(len(frame.jpeg)))
                self._stamp_headers(frame)
                self.end_headers()
                self.wfile.write(frame.jpeg)

            def _stamp_headers(self, frame: EncodedFrame) -> None:
                self.send_header("X-Capture-Time-Monotonic", f"{frame.t_capture_s:.6f}")
                self.send_header("X-Capture-Time-Unix", f"{frame.t_unix_s:.6f}")
                if frame.t_boot_s is not None:
                    self.send_header("X-Capture-Time-Boot", f"{frame.t_boot_s:.6f}")
                self.send_header("X-Frame-Seq", str(frame.seq))

            def _stream(self) -> None:
                self.connection.settimeout(10.0)  # a client that stops reading is dropped
                self.send_response(200)
                self.send_header("Content-Type",
                                 f"multipart/x-mixed-replace; boundary={BOUNDARY}")
                self.send_header("Cache-Control", "no-cache, no-store")
                self.send_header("Pragma", "no-cache")
                self.end_headers()
                server._viewer(+1)
                last = server._latest.seq if server._latest else -1
                try:
                    while not server._stop.is_set():
                        frame = server._wait_frame(last, 1.0)
                        if frame is None:
                            continue
                        last = frame.seq
                        boot = ("" if frame.t_boot_s is None
                                else f"X-Capture-Time-Boot: {frame.t_boot_s:.6f}\r\n")
                        head = (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                                f"Content-Length: {len(frame.jpeg)}\r\n"
                                f"X-Capture-Time-Monotonic: {frame.t_capture_s:.6f}\r\n"
                                f"X-Capture-Time-Unix: {frame.t_unix_s:.6f}\r\n{boot}"
                                f"X-Frame-Seq: {frame.seq}\r\n\r\n")
                        self.wfile.write(head.encode() + frame.jpeg + b"\r\n")
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError, TimeoutError, OSError):
                    pass
                finally:
                    server._viewer(-1)

        return Handler
