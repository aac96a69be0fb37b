"""homing-onboard: frame available -> setpoint sent, per stage, against the SITL vehicle, and
the CPU use of the whole `homing-onboard` process while it homes at 15 fps camera input.

    .venv/bin/python bench/run.py onboard

Setup: `homing-sitl run` with the 1080 x 1080 camera (the SITL's default size) streaming MJPEG
at 15 fps on loopback; an untrained BearingNet exported with `homing-export --from-state-dict`
for that calibration (the speed does not depend on the weights); one inference thread.

Figures (median and p99 over STEPS frames, ms unless named):
  onboard_decode_ms        JPEG -> gray (cv2.IMREAD_GRAYSCALE: straight to gray; the 1080 px
                           calibration does not allow a reduced decode, see docs/onboard.md)
  onboard_gray_ms          to_gray + frame check (a no-op copy-free pass for gray frames)
  onboard_unwarp_ms        fixed-point remap to 201 x 1800
  onboard_infer_ms         normalise + ONNX inference (InferenceEngine, 1 thread)
  onboard_send_ms          bearing + homing_step + MavlinkLink.goto (safety rules, encode, send)
  onboard_step_sitl_ms     the frame in memory, decoded -> setpoint sent (gray + unwarp +
                           infer + send) of a gray SITL frame (named onboard_step_ms before
                           issue 14: that name is now bench_step.py's figure, a 1080 px BGR
                           frame -> StepPlan in memory)
  onboard_step_with_decode_ms   the same from the JPEG bytes
  onboard_frame_age_ms     capture (the SITL's stamp) -> setpoint sent: includes the SITL's
                           JPEG encoding and the HTTP stream
  onboard_cpu_pct          CPU of the homing-onboard process (user + system, % of one core)
                           over CPU_SECONDS of homing at 15 fps camera input (an untrained
                           model with --min-confidence 0, so that every look is a step; a
                           dry run at a fixed pose is refused as a frozen camera)
  onboard_looks_per_s      looks (log lines) per second in that run
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from _timing import figure

from homing.deploy.camera import open_source
from homing.deploy.decisions import plan_step
from homing.deploy.engine import InferenceEngine
from homing.deploy.formats.calib import load_calibration
from homing.deploy.pipeline import Pipeline
from homing.firmware_bridge import LinkConfig, MavlinkLink, PositionTarget
from homing.sitl.process import SitlProcess

STEPS = 300
CAMERA_SIZE = 1080
CPU_SECONDS = 20.0


def _export_untrained(calib: Path, folder: Path) -> Path:
    import torch

    from homing.train.model import BearingNet

    torch.manual_seed(0)
    state = folder / "bearing_net.pth"
    torch.save(BearingNet().state_dict(), state)
    out = folder / "model.onnx"
    code = ("import sys; from homing.train.export_cli import main; "
            f"sys.exit(main(['--from-state-dict', {str(state)!r}, '--calib', {str(calib)!r}, "
            f"'--out', {str(out)!r}]))")
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, timeout=300)
    return out


def _airborne(vehicle: MavlinkLink) -> None:
    deadline = time.monotonic() + 30
    while vehicle.telemetry().north_m is None:
        if time.monotonic() > deadline:
            raise RuntimeError("no position from the SITL")
        time.sleep(0.1)
    for result in (vehicle.set_mode("GUIDED"), vehicle.arm(), vehicle.takeoff(1.89)):
        if not result.accepted:
            raise RuntimeError(f"SITL refused: {result}")
    while -(vehicle.telemetry().down_m or 0.0) < 1.8:
        if time.monotonic() > deadline:
            raise RuntimeError("takeoff did not complete")
        time.sleep(0.05)


def _stages(sitl: SitlProcess, model: Path, vehicle: MavlinkLink) -> dict[str, list[float]]:
    lens = load_calibration(sitl.calib_path)
    pipeline = Pipeline(lens, InferenceEngine(model, lens, threads=1))
    stages: dict[str, list[float]] = {k: [] for k in (
        "decode", "gray", "unwarp", "infer", "send", "step", "step_with_decode", "frame_age")}
    vehicle.begin_homing()
    t0 = vehicle.telemetry()
    with open_source(sitl.camera_url) as cam:
        last = None
        for _ in range(STEPS + 5):
            frame = cam.read_latest(1.0, newer_than_s=last, timeout_s=5.0)
            last = frame.t_capture_s
            start = time.perf_counter()
            tel = vehicle.telemetry()
            look = pipeline.look(frame.image, tel.yaw_rad)
            t_look = time.perf_counter()
            plan = plan_step(tel.north_m, tel.east_m, look, 0.25)
            # The computed step is real; the vehicle is held where it started so that STEPS
            # setpoints do not fly it out of the geofence.
            vehicle.goto(PositionTarget(t0.north_m, t0.east_m, t0.down_m, plan.yaw_rad))
            end = time.perf_counter()
            t = look.timings_ms
            stages["decode"].append(frame.decode_ms)
            stages["gray"].append(t["gray"])
            stages["unwarp"].append(t["unwarp"])
            stages["infer"].append(t["infer"])
            stages["send"].append((end - t_look) * 1e3)
            stages["step"].append((end - start) * 1e3)
            stages["step_with_decode"].append((end - start) * 1e3 + frame.decode_ms)
            stages["frame_age"].append((time.monotonic() - frame.t_capture_s) * 1e3)
    vehicle.end_homing()
    return {k: v[5:] for k, v in stages.items()}   # the first frames warm the caches


def _poll(url: str, stop: threading.Event) -> None:
    """A browser on the status page: status.json and the panorama once a second."""
    while not stop.wait(1.0):
        for path in ("status.json", "panorama.png"):
            try:
                with urllib.request.urlopen(url + path, timeout=2) as r:
                    r.read()
            except OSError:
                pass


def run_onboard(sitl: SitlProcess, model: Path, folder: Path, name: str, *extra: str,
                 status_port: int | None = None) -> dict[str, float]:
    """CPU %, looks per second and peak RSS of homing-onboard over CPU_SECONDS of homing."""
    log = folder / f"{name}.jsonl"
    args = [sys.executable, "-m", "homing.deploy.onboard", "--mavlink", sitl.peer_urls[0],
            "--camera", sitl.camera_url, "--model", str(model), "--calib",
            str(sitl.calib_path), "--log", str(log), "--max-steps", "100000",
            # an untrained model: every look a step, never "home", never out of the fence
            "--min-confidence", "0", "--arrival-vector", "0", "--max-distance", "50", *extra]
    if status_port is not None:
        args += ["--status-http", f"127.0.0.1:{status_port}"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stop = threading.Event()
    try:
        deadline = time.monotonic() + 60
        while not (log.exists() and '"phase":"homing"' in log.read_text()):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"homing-onboard did not start homing (exit {proc.poll()})")
            time.sleep(0.1)
        if status_port is not None:
            threading.Thread(target=_poll, args=(f"http://127.0.0.1:{status_port}/", stop),
                             daemon=True).start()
        tick = os.sysconf("SC_CLK_TCK")

        def cpu_s() -> float:
            fields = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / tick

        def looks() -> int:
            return log.read_text().count('"event":"step"')

        c0, w0, n0 = cpu_s(), time.monotonic(), looks()
        time.sleep(CPU_SECONDS)
        c1, w1, n1 = cpu_s(), time.monotonic(), looks()
        if proc.poll() is not None:
            raise RuntimeError(f"homing-onboard stopped while measured (exit {proc.poll()}, "
                               f"see {log})")
        status = Path(f"/proc/{proc.pid}/status").read_text()
        hwm_kb = int(next(ln for ln in status.splitlines() if ln.startswith("VmHWM")).split()[1])
        return {"cpu_pct": 100.0 * (c1 - c0) / (w1 - w0), "looks_per_s": (n1 - n0) / (w1 - w0),
                "rss_peak_mb": hwm_kb / 1024.0}
    finally:
        stop.set()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextmanager
def homing_setup(prefix: str) -> Iterator[tuple[SitlProcess, Path, Path, MavlinkLink]]:
    """The SITL vehicle (camera at CAMERA_SIZE, 15 fps) airborne in GUIDED through its second
    link, a scratch folder, and an untrained model exported for the SITL calibration."""
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp, \
            SitlProcess(world="landmarks", camera_size=CAMERA_SIZE, camera_fps=15.0,
                        peers=2) as sitl:
        folder = Path(tmp)
        model = _export_untrained(sitl.calib_path, folder)
        with MavlinkLink.connect(LinkConfig(url=sitl.peer_urls[1])) as vehicle:
            _airborne(vehicle)
            yield sitl, folder, model, vehicle


def run() -> dict[str, dict]:
    with homing_setup("bench-onboard-") as (sitl, folder, model, vehicle):
        stages = _stages(sitl, model, vehicle)
        cpu = run_onboard(sitl, model, folder, "cpu", "--status-rate", "0")
    figures = {f"onboard_{'step_sitl' if k == 'step' else k}_ms": figure(v)
               for k, v in stages.items()}
    figures["onboard_cpu_pct"] = figure([cpu["cpu_pct"]], unit="%")
    figures["onboard_looks_per_s"] = figure([cpu["looks_per_s"]], unit="1/s")
    return figures
