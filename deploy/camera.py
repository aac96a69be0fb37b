"""Frame sources behind one small interface: a V4L2 device, a video file, an image folder or
glob, or a network stream (HTTP MJPEG read here, RTSP and others through cv2.VideoCapture).

    with open_source("http://127.0.0.1:5600/stream.mjpg") as cam:
        frame = cam.read_latest(max_age_s=0.3, newer_than_s=settled_at_s, timeout_s=1.0)

A grabber thread keeps only the newest frame, so a decision is never made on a stale view;
each `Frame` carries its capture time on the source's `clock`: this host's monotonic clock
(`time.monotonic()`) by default; onboard, the bridge's link clock (the autopilot's time,
firmware_bridge/clock.py), the clock of its telemetry, onto which `boot_clock` maps a stamp
on the autopilot's clock (the SITL's X-Capture-Time-Boot). Decoding is lazy: only the frames
that are read are decoded, straight to gray (and at reduced size where `decode_reduction` says
the calibration allows), so a 15 fps camera costs little CPU between homing steps. A source
that stops delivering for `stall_timeout_s` is closed and reopened.
"""

from __future__ import annotations

import glob
import http.client
import math
import os
import re
import socket
import threading
import time
import urllib.parse
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import cv2
import numpy as np
from numpy.typing import NDArray

from homing.deploy.lens import LensModel

IMAGE_SUFFIXES: Final = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
VIDEO_SUFFIXES: Final = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".mjpg", ".mjpeg", ".webm")
# An http(s) URL naming one of these is a progressive video file, not an MJPEG stream.
HTTP_VIDEO_SUFFIXES: Final = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm", ".m3u8")
REDUCTIONS: Final = (1, 2, 4, 8)
# Part header carrying the capture time of an MJPEG frame (docs/onboard.md, docs/sitl.md).
CAPTURE_TIME_HEADER: Final = "x-capture-time-monotonic"
_JPEG_COMMENT_TIME: Final = re.compile(rb"capture_time_monotonic=([0-9.eE+-]+)")
# the SITL's stamp on the autopilot's clock (seconds since its boot: its time_boot_ms / 1000)
CAPTURE_BOOT_HEADER: Final = "x-capture-time-boot"
_JPEG_COMMENT_BOOT: Final = re.compile(rb"capture_time_boot=([0-9.eE+-]+)")
BootClock = Callable[[float], "float | None"]   # the autopilot's seconds since boot -> clock
# An MJPEG part larger than this is refused unread: a 4K JPEG is a few MB; a length from a
# broken or hostile server must not make us allocate or wait for gigabytes.
MAX_PART_BYTES: Final = 64 << 20

_GRAY_FLAGS: Final = {1: cv2.IMREAD_GRAYSCALE, 2: cv2.IMREAD_REDUCED_GRAYSCALE_2,
                      4: cv2.IMREAD_REDUCED_GRAYSCALE_4, 8: cv2.IMREAD_REDUCED_GRAYSCALE_8}
_COLOR_FLAGS: Final = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2,
                       4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


class CameraError(RuntimeError):
    """A frame source cannot be opened or read; the message names the source."""


class StaleFrameError(CameraError):
    """No frame fresh enough (or captured late enough) was available in time."""


class EndOfSource(CameraError):
    """A finite source (file, folder) has delivered its last frame."""


@dataclass(frozen=True)
class Frame:
    image: NDArray[np.uint8]     # H x W gray (or H x W x 3 BGR with gray=False)
    t_capture_s: float           # time.monotonic() at capture (or arrival, see the source)
    seq: int                     # 1, 2, ... per source, across reopens
    decode_ms: float = 0.0       # time spent decoding this frame in read_latest


@dataclass(frozen=True)
class SourceStats:
    frames: int                  # frames delivered by the grabber
    opens: int                   # successful opens (1 + reopens)
    stalls: int                  # stalls detected (no frame for stall_timeout_s)
    last_error: str | None
    ended: bool


@dataclass(frozen=True)
class _Captured:
    payload: Any                 # JPEG bytes, a path, or an already-decoded image
    t_capture_s: float


# --- decoding at reduced size -----------------------------------------------------------------


def decode_reduction(lens: LensModel) -> int:
    """The largest JPEG DCT reduction (1, 2, 4, 8) that is exact for this calibration and
    loses nothing the panorama resolves.

    Exact: the raw size divides by the factor, so pixel centres map as x = f * x' + (f-1)/2.
    Lossless enough: the reduced annulus still has at least one pixel per panorama row
    radially and one per column around the inner rim (the densest sampling).
    """
    best = 1
    for f in REDUCTIONS[1:]:
        if lens.image_width_px % f or lens.image_height_px % f:
            break
        radial_px = (lens.radius_outer_px - lens.radius_inner_px) / f
        inner_px = 2 * math.pi * lens.radius_inner_px / f
        if radial_px < lens.output_rows - 1 or inner_px < lens.output_cols:
            break
        best = f
    return best


def reduced_lens(lens: LensModel, factor: int) -> LensModel:
    """The calibration of the same lens seen in a frame decoded at 1/factor size."""
    if factor not in REDUCTIONS:
        raise ValueError(f"decode reduction must be one of {REDUCTIONS}, got {factor}")
    if lens.image_width_px % factor or lens.image_height_px % factor:
        raise ValueError(f"a {lens.image_width_px} x {lens.image_height_px} calibration does "
                         f"not reduce exactly by {factor}")
    if factor == 1:
        return lens
    shift = (factor - 1) / 2.0
    return lens.with_changes(
        image_width_px=lens.image_width_px // factor,
        image_height_px=lens.image_height_px // factor,
        center_x_px=(lens.center_x_px - shift) / factor,
        center_y_px=(lens.center_y_px - shift) / factor,
        radius_inner_px=lens.radius_inner_px / factor,
        radius_outer_px=lens.radius_outer_px / factor,
    )


def decode_jpeg(data: bytes | NDArray, *, gray: bool = True, reduction: int = 1) -> NDArray:
    flags = (_GRAY_FLAGS if gray else _COLOR_FLAGS)[reduction]
    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, bytes | bytearray) else data
    image = _imdecode(buf, flags)
    if image is None:
        raise CameraError(f"a frame of {len(buf)} bytes is not a decodable image")
    return image


def _imdecode(buf: NDArray, flags: int) -> NDArray | None:
    """cv2.imdecode, None for what it cannot decode (it raises on an empty buffer)."""
    if buf.size == 0:
        return None
    try:
        return cv2.imdecode(buf, flags)
    except cv2.error:
        return None


def _reduce_decoded(image: NDArray, *, gray: bool, reduction: int) -> NDArray:
    """An already-decoded frame brought to the same form as `decode_jpeg` gives."""
    if gray and image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if reduction > 1:
        h, w = image.shape[:2]
        image = cv2.resize(image, (w // reduction, h // reduction), interpolation=cv2.INTER_AREA)
    return image


def jpeg_comment_time(data: bytes, pattern: re.Pattern[bytes] = _JPEG_COMMENT_TIME
                      ) -> float | None:
    """`capture_time_monotonic=<s>` (or another `pattern`) from a JPEG COM segment before the
    scan, if present."""
    i = 2
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if marker == 0xDA:  # start of scan: no more header segments
            return None
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if marker == 0xFE:
            m = pattern.search(data[i + 4:i + 2 + length])
            if m:
                return float(m.group(1))
        i += 2 + length
    return None


def capture_time(headers: dict[str, str], jpeg: bytes, arrival_s: float,
                 boot_clock: BootClock | None = None) -> float:
    """The capture time of an MJPEG part: its header, its JPEG comment, else its arrival.

    With `boot_clock` (the link clock's at_boot: the source's clock is then the link clock),
    a stamp on the autopilot's clock (X-Capture-Time-Boot, the SITL's) comes first, mapped
    onto it. A stamp later than the arrival or older than 10 s is not on our clock (another
    host's monotonic clock): arrival time is the honest answer then.
    """
    stamps: list[float | None] = []
    if boot_clock is not None:
        for boot in (headers.get(CAPTURE_BOOT_HEADER), jpeg_comment_time(jpeg, _JPEG_COMMENT_BOOT)):
            t_boot = _number(boot)
            stamps.append(None if t_boot is None else boot_clock(t_boot))
    stamps += [_number(headers.get(CAPTURE_TIME_HEADER)), jpeg_comment_time(jpeg)]
    for t in stamps:
        if t is not None and arrival_s - 10.0 <= t <= arrival_s + 1e-3:
            return t
    return arrival_s


def _number(stamp: str | float | None) -> float | None:
    try:
        t = float(stamp) if stamp is not None else None
    except ValueError:
        return None
    return t if t is not None and math.isfinite(t) else None


# --- the interface ----------------------------------------------------------------------------


class FrameSource(ABC):
    """Base of every source: a grabber thread, the newest frame, stall detection, reopening."""

    def __init__(self, name: str, *, gray: bool = True, reduction: int = 1,
                 stall_timeout_s: float = 2.0, reopen_delay_s: float = 0.2,
                 clock: Callable[[], float] = time.monotonic,
                 boot_clock: BootClock | None = None) -> None:
        if reduction not in REDUCTIONS:
            raise ValueError(f"decode reduction must be one of {REDUCTIONS}, got {reduction}")
        if not stall_timeout_s > 0:
            raise ValueError(f"stall_timeout_s must be positive, got {stall_timeout_s}")
        self.name = name
        self.gray = gray
        self.reduction = reduction
        self.stall_timeout_s = stall_timeout_s
        self.reopen_delay_s = reopen_delay_s
        self.clock = clock            # the frames' times (the link clock, onboard)
        self.boot_clock = boot_clock  # the autopilot's time since boot -> `clock` (or None)
        self._cond = threading.Condition()
        self._latest: tuple[_Captured, int] | None = None
        self._decoded: Frame | None = None
        self._seq = 0
        self._opens = 0
        self._stalls = 0
        self._last_error: str | None = None
        self._ended = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # hooks -----------------------------------------------------------------------------------
    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _grab(self) -> _Captured | None:
        """The next frame, None if none came within a short wait; EndOfSource at the end;
        TimeoutError for a stall that the source itself noticed."""

    def _decode(self, payload: Any) -> NDArray:
        if isinstance(payload, bytes | bytearray):
            return decode_jpeg(payload, gray=self.gray, reduction=self.reduction)
        return _reduce_decoded(payload, gray=self.gray, reduction=self.reduction)

    def _close(self) -> None:  # noqa: B027 (optional hook)
        pass

    # lifecycle -------------------------------------------------------------------------------
    def start(self) -> FrameSource:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"grab:{self.name}",
                                            daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._interrupt()
        if self._thread is not None:
            self._thread.join(timeout=max(2.0, self.stall_timeout_s + 1.0))
            self._thread = None
        self._close()
        with self._cond:
            self._cond.notify_all()

    def _interrupt(self) -> None:  # noqa: B027 (optional hook: unblock a blocking _grab)
        pass

    def __enter__(self) -> FrameSource:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def stats(self) -> SourceStats:
        with self._cond:
            return SourceStats(self._seq, self._opens, self._stalls, self._last_error,
                               self._ended)

    # the grabber -----------------------------------------------------------------------------
    def _run(self) -> None:
        is_open = False
        last_frame_s = self.clock()
        while not self._stop.is_set():
            if not is_open:
                try:
                    self._open()
                    is_open = True
                    last_frame_s = self.clock()
                    with self._cond:
                        self._opens += 1
                except Exception as e:  # a camera that is not there yet: try again
                    self._note_error(f"open failed: {e}")
                    self._stop.wait(self.reopen_delay_s)
                    continue
            try:
                captured = self._grab()
            except EndOfSource:
                with self._cond:
                    self._ended = True
                    self._cond.notify_all()
                return
            except Exception as e:
                if self._stop.is_set():
                    return
                stalled = isinstance(e, TimeoutError | socket.timeout)
                self._note_error(f"{'stalled' if stalled else 'read failed'}: {e}", stalled)
                is_open = self._reopen()
                continue
            now = self.clock()
            if captured is None:
                if now - last_frame_s > self.stall_timeout_s:
                    self._note_error(f"no frame for {now - last_frame_s:.1f} s", stall=True)
                    is_open = self._reopen()
                continue
            last_frame_s = now
            with self._cond:
                self._seq += 1
                self._latest = (captured, self._seq)
                self._cond.notify_all()

    def _reopen(self) -> bool:
        try:
            self._close()
        except Exception as e:
            self._note_error(f"close failed: {e}")
        self._stop.wait(self.reopen_delay_s)
        return False

    def _note_error(self, text: str, stall: bool = False) -> None:
        with self._cond:
            self._last_error = text
            self._stalls += int(stall)

    # the reader ------------------------------------------------------------------------------
    def read_latest(self, max_age_s: float, *, newer_than_s: float | None = None,
                    timeout_s: float = 0.0) -> Frame:
        """The newest frame if it is at most `max_age_s` old (and captured after
        `newer_than_s`), waiting up to `timeout_s` for one; else StaleFrameError."""
        deadline = self.clock() + timeout_s
        with self._cond:
            while True:
                now = self.clock()
                latest = self._latest
                reason = frame_refusal(latest[0].t_capture_s if latest else None, now,
                                       max_age_s, newer_than_s)
                if reason is None:
                    break
                if self._ended:
                    raise EndOfSource(f"camera {self.name}: source ended ({reason})")
                if now >= deadline:
                    detail = f"; last error: {self._last_error}" if self._last_error else ""
                    raise StaleFrameError(f"camera {self.name}: {reason}{detail}")
                self._cond.wait(min(0.05, deadline - now))
            captured, seq = latest  # type: ignore[misc]
            cached = self._decoded
        if cached is not None and cached.seq == seq:
            return cached
        t0 = time.perf_counter()
        image = self._decode(captured.payload)
        frame = Frame(image, captured.t_capture_s, seq, (time.perf_counter() - t0) * 1e3)
        self._decoded = frame
        return frame


def identical_images(a: NDArray, b: NDArray) -> bool:
    """The same pixels: what a frozen stream repeats. A live camera's sensor noise (or, in
    SITL, the hovering vehicle's wobble) always changes some pixel between two captures. A
    sparse sample first, so that different frames cost microseconds."""
    return (a.shape == b.shape and a.dtype == b.dtype
            and np.array_equal(a[::16, ::16], b[::16, ::16]) and np.array_equal(a, b))


def frame_refusal(t_capture_s: float | None, now_s: float, max_age_s: float,
                  newer_than_s: float | None) -> str | None:
    """Why a frame captured at `t_capture_s` must not be used now (None: it may be): too old,
    or not captured after `newer_than_s` (e.g. the moment the vehicle settled)."""
    if t_capture_s is None:
        return "no frame yet"
    if newer_than_s is not None and t_capture_s <= newer_than_s:
        return f"newest frame was captured {newer_than_s - t_capture_s:.3f} s before it may be"
    if now_s - t_capture_s > max_age_s:
        return f"newest frame is {now_s - t_capture_s:.2f} s old (limit {max_age_s:g} s)"
    return None


# --- the sources ------------------------------------------------------------------------------


class _Paced:
    """Plays a finite source at a frame rate, as a camera would deliver it."""

    def __init__(self, fps: float, clock: Callable[[], float]) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.period_s = 1.0 / fps
        self.clock = clock
        self.next_s: float | None = None

    def wait(self, stop: threading.Event) -> None:
        now = self.clock()
        if self.next_s is None or self.next_s < now - self.period_s:
            self.next_s = now
        if self.next_s > now:
            stop.wait(self.next_s - now)
        self.next_s += self.period_s


class ImageFolderSource(FrameSource):
    """Images of a folder (sorted by name) or a glob, delivered at `fps`; capture time is the
    time of delivery."""

    def __init__(self, pattern: str, *, fps: float = 15.0, loop: bool = False,
                 **kwargs: Any) -> None:
        super().__init__(pattern, **kwargs)
        path = Path(pattern)
        if path.is_dir():
            files = [p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES]
        else:
            files = [Path(p) for p in glob.glob(pattern)
                     if Path(p).suffix.lower() in IMAGE_SUFFIXES]
        if not files:
            raise CameraError(f"camera {pattern}: no images ({', '.join(IMAGE_SUFFIXES)})")
        self.files = sorted(files)
        self.loop = loop
        self._pace = _Paced(fps, self.clock)
        self._index = 0

    def _open(self) -> None:
        pass

    def _grab(self) -> _Captured | None:
        if self._index >= len(self.files):
            if not self.loop:
                raise EndOfSource(self.name)
            self._index = 0
        self._pace.wait(self._stop)
        path = self.files[self._index]
        self._index += 1
        return _Captured(path, self.clock())

    def _decode(self, payload: Any) -> NDArray:
        data = np.fromfile(payload, dtype=np.uint8)
        if data.size >= 2 and data[0] == 0xFF and data[1] == 0xD8:  # JPEG: DCT reduction
            return decode_jpeg(data, gray=self.gray, reduction=self.reduction)
        image = _imdecode(data, cv2.IMREAD_GRAYSCALE if self.gray else cv2.IMREAD_COLOR)
        if image is None:
            raise CameraError(f"camera {self.name}: {payload} is not a readable image")
        return _reduce_decoded(image, gray=self.gray, reduction=self.reduction)


class CaptureSource(FrameSource):
    """cv2.VideoCapture: V4L2 devices, video files, RTSP and other stream URLs.

    The thread reads (grabs and decodes) every frame: the capture handle is not shared with the
    reader, so a frame and its capture time always belong together and a read never waits for
    the next grab. Capture time: a V4L2 buffer timestamp when it is on our monotonic clock,
    else the time the read returned.
    """

    def __init__(self, target: int | str, *, kind: str, fps: float | None = None,
                 loop: bool = False, **kwargs: Any) -> None:
        super().__init__(str(target), **kwargs)
        self.target = target
        self.kind = kind          # "device", "file" or "stream"
        self.loop = loop
        self._fps = fps
        self._pace: _Paced | None = None
        self._cap: cv2.VideoCapture | None = None

    def _open(self) -> None:
        params: list[int] = []
        if self.kind == "stream":
            ms = int(self.stall_timeout_s * 1000)
            params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
        api = cv2.CAP_V4L2 if self.kind == "device" else cv2.CAP_ANY
        cap = cv2.VideoCapture(self.target, api, params)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"camera {self.name}: cv2.VideoCapture cannot open it")
        if self.kind == "device":
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the driver queue is latency
        if self.kind == "file":
            fps = self._fps or cap.get(cv2.CAP_PROP_FPS) or 15.0
            self._pace = _Paced(fps if 0 < fps < 1000 else 15.0, self.clock)
        self._cap = cap

    def _grab(self) -> _Captured | None:
        assert self._cap is not None
        if self._pace is not None:
            self._pace.wait(self._stop)
        ok, image = self._cap.read()
        if not ok or image is None:
            if self.kind == "file":
                if not self.loop:
                    raise EndOfSource(self.name)
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                return None
            raise CameraError(f"camera {self.name}: read failed")
        now = self.clock()
        t = now
        if self.kind == "device":
            stamp_s = self._cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            if now - 1.0 <= stamp_s <= now:  # the kernel's CLOCK_MONOTONIC buffer stamp
                t = stamp_s
        return _Captured(image, t)

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class MjpegHttpSource(FrameSource):
    """HTTP multipart/x-mixed-replace (MJPEG) read here: the JPEG bytes are kept undecoded and
    the part header's capture time is used (see `capture_time`)."""

    def __init__(self, url: str, **kwargs: Any) -> None:
        super().__init__(url, **kwargs)
        parts = urllib.parse.urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise CameraError(f"camera {url}: not an http(s) URL")
        self.url = parts
        self._conn: http.client.HTTPConnection | None = None
        self._fp: Any = None
        self._boundary = b""

    def _open(self) -> None:
        cls = http.client.HTTPSConnection if self.url.scheme == "https" else \
            http.client.HTTPConnection
        conn = cls(self.url.hostname, self.url.port, timeout=self.stall_timeout_s)
        path = self.url.path or "/"
        if self.url.query:
            path += "?" + self.url.query
        try:
            conn.request("GET", path)
            resp = conn.getresponse()
        except (OSError, http.client.HTTPException) as e:
            conn.close()
            raise CameraError(f"camera {self.name}: {e}") from None
        ctype = resp.getheader("Content-Type", "")
        m = re.search(r"boundary=\"?([^\";]+)\"?", ctype)
        if resp.status != 200 or "multipart" not in ctype or not m:
            conn.close()
            raise CameraError(f"camera {self.name}: HTTP {resp.status} {ctype!r} is not an "
                              "MJPEG (multipart/x-mixed-replace) stream")
        boundary = m.group(1).encode()
        self._boundary = boundary if boundary.startswith(b"--") else b"--" + boundary
        self._conn, self._fp = conn, resp

    def _interrupt(self) -> None:
        conn = self._conn
        if conn is not None and conn.sock is not None:
            try:
                conn.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def _grab(self) -> _Captured | None:
        fp = self._fp
        line = b""
        while line.strip() != self._boundary:  # skip the preamble / trailing CRLF
            line = fp.readline(4096)
            if not line:
                raise CameraError(f"camera {self.name}: stream closed by the server")
            if line.strip() == self._boundary + b"--":
                raise CameraError(f"camera {self.name}: stream ended by the server")
        headers: dict[str, str] = {}
        while True:
            line = fp.readline(4096)
            if not line:
                raise CameraError(f"camera {self.name}: stream closed inside a part header")
            if not line.strip():
                break
            key, _, value = line.decode("latin-1").partition(":")
            headers[key.strip().lower()] = value.strip()
        if "content-length" not in headers:
            raise CameraError(f"camera {self.name}: MJPEG part without Content-Length")
        try:
            length = int(headers["content-length"])
        except ValueError:
            length = -1
        if not 0 < length <= MAX_PART_BYTES:
            raise CameraError(f"camera {self.name}: MJPEG part Content-Length "
                              f"{headers['content-length']!r} is not 1..{MAX_PART_BYTES}")
        data = fp.read(length)
        if len(data) < length:
            raise CameraError(f"camera {self.name}: stream closed inside a frame")
        arrival = self.clock()
        return _Captured(bytes(data), capture_time(headers, data, arrival, self.boot_clock))

    def _close(self) -> None:
        if self._conn is not None:
            self._conn.close()
        self._conn, self._fp = None, None


# --- opening a spec ---------------------------------------------------------------------------


def open_source(spec: str, *, gray: bool = True, reduction: int = 1,
                stall_timeout_s: float = 2.0, fps: float | None = None, loop: bool = False,
                clock: Callable[[], float] = time.monotonic,
                boot_clock: BootClock | None = None) -> FrameSource:
    """A started-on-enter frame source for a camera spec:
    `0` or `/dev/video0` (V4L2), a video file, an image folder or glob, or a URL
    (http(s) MJPEG read here; rtsp:// and others through cv2.VideoCapture)."""
    common: dict[str, Any] = dict(gray=gray, reduction=reduction,
                                  stall_timeout_s=stall_timeout_s, clock=clock,
                                  boot_clock=boot_clock)
    spec = spec.strip()
    if not spec:
        raise CameraError("camera: empty source")
    if "://" in spec:
        scheme = spec.split("://", 1)[0].lower()
        path_part = urllib.parse.urlsplit(spec).path.lower()
        if scheme in ("http", "https") and not path_part.endswith(HTTP_VIDEO_SUFFIXES):
            return MjpegHttpSource(spec, **common)
        return CaptureSource(spec, kind="stream", **common)
    if spec.isdigit():
        return CaptureSource(int(spec), kind="device", **common)
    if spec.startswith("/dev/"):
        if not os.path.exists(spec):
            raise CameraError(f"camera {spec}: no such device")
        return CaptureSource(spec, kind="device", **common)
    path = Path(spec)
    if path.is_dir() or any(c in spec for c in "*?["):
        return ImageFolderSource(spec, fps=fps or 15.0, loop=loop, **common)
    if path.is_file():
        if path.suffix.lower() in IMAGE_SUFFIXES:
            return ImageFolderSource(spec, fps=fps or 15.0, loop=loop, **common)
        return CaptureSource(spec, kind="file", fps=fps, loop=loop, **common)
    raise CameraError(f"camera {spec}: no such device, file, folder or URL")
