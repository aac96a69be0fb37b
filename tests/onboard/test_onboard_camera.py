"""Frame sources: image folder, video file, HTTP MJPEG, stalls and reopening, reduced decode."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from homing.deploy.camera import (
    CameraError,
    EndOfSource,
    MjpegHttpSource,
    StaleFrameError,
    capture_time,
    decode_jpeg,
    decode_reduction,
    jpeg_comment_time,
    open_source,
    reduced_lens,
)
from homing.deploy.lens import LensModel
from homing.deploy.unwarp import Unwarper


def _write_images(folder: Path, n: int, ext: str = ".png") -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(folder / f"f{i:03d}{ext}"), np.full((24, 32, 3), 10 * (i + 1), np.uint8))


def test_image_folder_delivers_in_name_order_as_gray_then_ends(tmp_path: Path) -> None:
    _write_images(tmp_path / "imgs", 3)
    seen = []
    with open_source(str(tmp_path / "imgs"), fps=50) as cam:
        last = None
        while True:
            try:
                frame = cam.read_latest(1.0, newer_than_s=last, timeout_s=1.0)
            except EndOfSource:
                break
            last = frame.t_capture_s
            seen.append((frame.seq, int(frame.image[0, 0]), frame.image.shape))
    assert [s[0] for s in seen] == sorted(s[0] for s in seen)
    assert seen[-1][0] == 3 and seen[-1][1] == 30      # the last image, as gray
    assert all(shape == (24, 32) for _, _, shape in seen)


def test_glob_source_and_color_mode(tmp_path: Path) -> None:
    _write_images(tmp_path, 2, ".jpg")
    with open_source(str(tmp_path / "*.jpg"), fps=50, gray=False) as cam:
        frame = cam.read_latest(1.0, timeout_s=1.0)
    assert frame.image.shape == (24, 32, 3)


def test_video_file_written_with_videowriter(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (32, 24))
    for i in range(6):
        writer.write(np.full((24, 32, 3), 40 * i, np.uint8))
    writer.release()
    values = []
    with open_source(str(path), fps=100) as cam:
        last = None
        while True:
            try:
                frame = cam.read_latest(1.0, newer_than_s=last, timeout_s=1.0)
            except EndOfSource:
                break
            last = frame.t_capture_s
            values.append(int(frame.image[12, 16]))
            assert frame.image.shape == (24, 32)
    assert values and values == sorted(values)          # brightness rose frame by frame
    assert abs(values[-1] - 200) <= 6                   # the last frame (JPEG loss)


def test_bad_specs_name_the_source(tmp_path: Path) -> None:
    with pytest.raises(CameraError, match="nope.avi"):
        open_source(str(tmp_path / "nope.avi"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(CameraError, match="no images"):
        open_source(str(tmp_path / "empty"))
    with pytest.raises(CameraError, match="/dev/video99"):
        open_source("/dev/video99")


def test_mjpeg_stream_carries_the_capture_time(mjpeg_server) -> None:
    mjpeg_server.stamp_offset_s = 0.25   # frames "captured" 250 ms before they are sent
    with open_source(mjpeg_server.url) as cam:
        assert isinstance(cam, MjpegHttpSource)
        frame = cam.read_latest(1.0, timeout_s=3.0)
        age = time.monotonic() - frame.t_capture_s
        later = cam.read_latest(1.0, newer_than_s=frame.t_capture_s, timeout_s=1.0)
    assert 0.25 <= age < 0.6
    assert later.seq > frame.seq and later.t_capture_s > frame.t_capture_s
    assert frame.image.ndim == 2 and frame.image.shape == (48, 64)
    assert frame.decode_ms > 0


def test_mjpeg_stale_refusal_then_stall_detected_and_reopened(mjpeg_factory) -> None:
    with mjpeg_factory(fps=40) as server, open_source(server.url, stall_timeout_s=0.5) as cam:
        first = cam.read_latest(0.5, timeout_s=3.0)
        server.stall.set()
        time.sleep(0.3)
        with pytest.raises(StaleFrameError, match="old"):
            cam.read_latest(0.2)
        t0 = time.monotonic()
        while cam.stats.stalls == 0 and time.monotonic() - t0 < 3.0:
            time.sleep(0.02)
        detected_s = time.monotonic() - t0
        server.stall.clear()
        resumed = cam.read_latest(0.5, newer_than_s=first.t_capture_s + 0.5, timeout_s=3.0)
        stats = cam.stats
    assert stats.stalls >= 1 and detected_s < 1.0      # within the stall timeout (+ slack)
    assert server.connections >= 2 and stats.opens >= 2
    assert resumed.seq > first.seq


def test_camera_that_is_not_there_yet_is_retried(mjpeg_factory) -> None:
    with mjpeg_factory() as server:
        url = server.url
    # nothing listens on that port now: opening fails, the grabber keeps trying
    with open_source(url, stall_timeout_s=0.3) as cam:
        with pytest.raises(StaleFrameError, match="no frame yet.*open failed"):
            cam.read_latest(1.0, timeout_s=0.5)


def test_capture_time_falls_back_to_arrival_off_our_clock() -> None:
    now = 1000.0
    assert capture_time({"x-capture-time-monotonic": "999.9"}, b"\xff\xd8", now) == 999.9
    assert capture_time({"x-capture-time-monotonic": "5.0"}, b"\xff\xd8", now) == now
    assert capture_time({"x-capture-time-monotonic": "1001"}, b"\xff\xd8", now) == now
    assert capture_time({}, b"\xff\xd8", now) == now


def test_a_stamp_on_the_autopilots_clock_maps_through_the_link_clock() -> None:
    """The SITL's X-Capture-Time-Boot (or its JPEG comment) at --speedup 4: onto the link
    clock, which the telemetry is on too; the wall stamp (another rate) is not used then."""
    from homing.firmware_bridge import LinkClock

    wall = [500.0]
    clock = LinkClock(lambda: wall[0])
    for i in range(41):                                  # time_boot_ms at 4x the wall
        wall[0] = 500.0 + 0.1 * i
        clock.observe(round(1000 * (20.0 + 0.4 * i)), wall[0])
    arrival = clock.now()                                # link time 516.0 (boot 36.0)
    headers = {"x-capture-time-boot": "35.8", "x-capture-time-monotonic": "503.95"}
    assert capture_time(headers, b"\xff\xd8", arrival, clock.at_boot) == pytest.approx(515.8)
    comment = b"capture_time_monotonic=503.95 capture_time_boot=35.6 seq=3"
    jpeg = b"\xff\xd8\xff\xfe" + (len(comment) + 2).to_bytes(2, "big") + comment
    assert capture_time({}, jpeg, arrival, clock.at_boot) == pytest.approx(515.6)
    # without a boot clock (a plain camera reader) the wall stamp, as before
    assert capture_time(headers, b"\xff\xd8", 504.0) == 503.95


def test_jpeg_comment_time_is_read_before_the_scan() -> None:
    ok, buf = cv2.imencode(".jpg", np.zeros((8, 8), np.uint8))
    data = buf.tobytes()
    comment = b"capture_time_monotonic=123.5"
    com = b"\xff\xfe" + (len(comment) + 2).to_bytes(2, "big") + comment
    stamped = data[:2] + com + data[2:]
    assert jpeg_comment_time(stamped) == 123.5
    assert jpeg_comment_time(data) is None
    assert decode_jpeg(stamped).shape == (8, 8)


def test_reduced_decode_is_exact_for_the_calibration() -> None:
    lens = LensModel(1024, 1024, 511.5, 511.5, 200.0, 400.0)
    assert decode_reduction(lens) == 1   # 200 px radially for 201 rows: nothing to spare
    big = LensModel(2048, 2048, 1023.5, 1023.5, 600.0, 1000.0)
    assert decode_reduction(big) == 2
    half = reduced_lens(big, 2)
    assert (half.image_width_px, half.center_x_px, half.radius_inner_px) == (1024, 511.5, 300.0)
    # A smooth image: the reduced frame through the reduced calibration gives the same panorama.
    yy, xx = np.mgrid[0:2048, 0:2048]
    image = (127 + 100 * np.sin(xx / 97.0) * np.cos(yy / 131.0)).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 98])
    full = Unwarper(big)(decode_jpeg(buf.tobytes()))
    reduced = Unwarper(half)(decode_jpeg(buf.tobytes(), reduction=2))
    assert np.abs(full.astype(int) - reduced.astype(int)).mean() < 1.5
    with pytest.raises(ValueError, match="reduce exactly"):
        reduced_lens(LensModel(1025, 1024, 511.5, 511.5, 200.0, 400.0), 2)
