"""`homing-onboard --check`: the pre-flight check, with the options (and --config) of a flight.

One line per check, `OK` with what was found or `FAIL` with the reason; exit 1 if any fails.
Nothing is sent to the vehicle but the bridge's telemetry requests: no setpoint, no mode.

    calibration  the calibration file loads
    model        the model loads and its metadata matches the calibration (the field named)
    parity       the model's parity from fp32 on this CPU, bounded from its reference set
                 (deploy/parity.py): the export's parity + this CPU's drift within the goal
    method       --method and --memory as homing takes them (the memory's calibration)
    camera       the source opens and delivers a frame within --check-timeout, of the
                 calibration's size, and the model infers on it
    autopilot    a heartbeat within --check-timeout (also: flavour, mode, armed, position)
    disk         the log's and the frames' folders are writable with --min-free-mb free
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from homing.deploy.camera import CameraError
from homing.deploy.formats.calib import CalibrationError, calibration_hash, load_calibration
from homing.deploy.formats.cli import ExitCode, UsageError
from homing.deploy.lens import LensModel
from homing.deploy.options import NETWORK, homing_method, link_config


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str            # what was found (OK) or the reason (FAIL)

    def line(self) -> str:
        return f"{self.name:<12} {'OK  ' if self.ok else 'FAIL'} {self.detail}"


def check_calibration(path: Path) -> tuple[Check, LensModel | None]:
    try:
        lens = load_calibration(path)
    except CalibrationError as e:
        return Check("calibration", False, str(e)), None
    return Check("calibration", True, f"{path}: {lens.image_width_px} x "
                 f"{lens.image_height_px} px, hash {calibration_hash(lens)[:12]}"), lens


def check_model(path: Path, lens: LensModel | None, threads: int) -> tuple[Check, Any]:
    from homing.deploy.engine import InferenceEngine, ModelError

    if lens is None:
        return Check("model", False, f"{path}: not checked against a calibration (the "
                     "calibration failed)"), None
    try:
        engine = InferenceEngine(path, lens, threads=threads)
    except (ModelError, OSError) as e:
        return Check("model", False, str(e)), None
    kind = "int8" if engine.int8 else "fp32"
    return Check("model", True, f"{path}: {kind}, matches the calibration"), engine


def check_parity(engine: Any) -> Check:
    """Reruns the model's stored reference panoramas on this CPU (deploy/parity.py)."""
    from homing.deploy.parity import (
        ReferenceError,
        measure_parity,
        reference_from_metadata,
        reference_panoramas,
    )

    if engine is None:
        return Check("parity", False, "not checked (the model failed)")
    where = str(engine.model_path)
    try:
        doc = reference_from_metadata(engine.metadata, where)
        export_cpu = json.loads(engine.metadata.get("parity", "{}")).get("cpu")
        report = measure_parity(doc, engine.outputs(reference_panoramas(tuple(doc["seeds"]))),
                                where, export_cpu if isinstance(export_cpu, dict) else None)
    except (ReferenceError, json.JSONDecodeError, AttributeError) as e:
        return Check("parity", False, str(e))
    return Check("parity", report.ok, f"{where}: {report.detail()}")


def check_method(args: argparse.Namespace, lens: LensModel | None) -> Check:
    """--method and --memory as homing will take them: the memory loaded, checked against the
    calibration and scaled."""
    if lens is None and args.memory is not None:
        return Check("method", False, f"{args.memory}: not checked against a calibration (the "
                                      "calibration failed)")
    try:
        method = homing_method(args, lens) if lens is not None else None
    except UsageError as e:
        return Check("method", False, str(e))
    if method is None or method.view is None:
        name = method.name if method is not None else (args.method or NETWORK)
        return Check("method", True, f"{name}: the network's bearing and arrival test")
    return Check("method", True, f"{method.name}: {args.memory}, {len(method.view.memory)} views, "
                                 f"matches the calibration")


def check_camera(args: argparse.Namespace, lens: LensModel | None, engine: Any,
                 timeout_s: float) -> Check:
    from homing.deploy.pipeline import Pipeline
    from homing.deploy.session import camera_for

    spec = args.camera
    try:
        if lens is not None:
            source, unwarp_lens = camera_for(args, lens)
        else:
            from homing.deploy.camera import open_source

            source, unwarp_lens = open_source(spec, stall_timeout_s=args.camera_stall), None
    except (UsageError, CameraError, ValueError) as e:
        return Check("camera", False, str(e))
    t0 = time.monotonic()
    with source:
        frame = None
        while frame is None:
            try:
                frame = source.read_latest(max(args.max_frame_age, 0.5), timeout_s=0.5)
            except CameraError as e:
                waited = time.monotonic() - t0
                if waited >= timeout_s:
                    why = source.stats.last_error or str(e)
                    return Check("camera", False, f"{spec}: no frame in {waited:.1f} s ({why})")
        waited = time.monotonic() - t0
    h, w = frame.image.shape[:2]
    detail = f"{spec}: {w} x {h} px frame after {waited:.1f} s"
    if lens is None or engine is None:
        return Check("camera", True, detail + " (not unwarped: no calibration or model)")
    try:
        look = Pipeline(lens, engine, unwarp_lens=unwarp_lens).look(frame.image, 0.0)
    except Exception as e:  # FrameError (size), InferenceRefused (blank view)
        return Check("camera", False, f"{spec}: {e}")
    return Check("camera", True, f"{detail}, inference confidence {look.confidence:.2f}")


def check_autopilot(args: argparse.Namespace, timeout_s: float) -> Check:
    from homing.firmware_bridge import BridgeError, MavlinkLink

    try:
        config = link_config(args)
    except UsageError as e:
        return Check("autopilot", False, str(e))
    import dataclasses

    config = dataclasses.replace(config, heartbeat_timeout_s=min(config.heartbeat_timeout_s,
                                                                 timeout_s))
    try:
        vehicle = MavlinkLink.connect(config)
    except (BridgeError, OSError, ValueError) as e:
        return Check("autopilot", False, f"{args.mavlink}: {e}")
    with vehicle:
        deadline = time.monotonic() + min(2.0, timeout_s)
        tel = vehicle.telemetry()
        while tel.north_m is None and time.monotonic() < deadline:
            time.sleep(0.1)
            tel = vehicle.telemetry()
    where = "local position known" if tel.north_m is not None else "no local position yet"
    return Check("autopilot", True, f"{args.mavlink}: {tel.autopilot} system "
                 f"{tel.system_id}, mode {tel.mode}, {'armed' if tel.armed else 'disarmed'}, "
                 f"{where}")


def _existing_parent(path: Path) -> Path:
    path = path.resolve()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_disk(folders: list[Path], min_free_mb: float,
               usage: Callable[[Path], Any] = shutil.disk_usage) -> Check:
    """Each folder (or the first existing parent, where it would be created) is writable
    and has `min_free_mb` free."""
    found = []
    for folder in folders:
        base = _existing_parent(folder)
        if not os.access(base, os.W_OK):
            return Check("disk", False, f"{folder}: {base} is not writable")
        free_mb = usage(base).free / 1e6
        if free_mb < min_free_mb:
            return Check("disk", False, f"{folder}: only {free_mb:.0f} MB free on {base}, "
                         f"need {min_free_mb:g} MB (--min-free-mb)")
        found.append(f"{free_mb / 1e3:.1f} GB free for {folder}")
    return Check("disk", True, ", ".join(found))


def checks(args: argparse.Namespace) -> list[Check]:
    timeout_s = args.check_timeout
    calibration, lens = check_calibration(args.calib)
    model, engine = check_model(args.model, lens, args.threads)
    folders = [args.log.parent if str(args.log.parent) else Path(".")]
    if args.save_frames is not None:
        folders.append(args.save_frames)
    return [calibration, model, check_parity(engine), check_method(args, lens),
            check_camera(args, lens, engine, timeout_s),
            check_autopilot(args, timeout_s), check_disk(folders, args.min_free_mb)]


def run_checks(args: argparse.Namespace) -> int:
    """Prints one line per check; 0 when all pass, 1 otherwise."""
    if not (args.check_timeout > 0 and args.min_free_mb >= 0):
        raise UsageError("--check-timeout must be > 0 and --min-free-mb >= 0")
    results = checks(args)
    for c in results:
        print(c.line(), flush=True)
    failed = [c.name for c in results if not c.ok]
    print(f"pre-flight: {'FAIL (' + ', '.join(failed) + ')' if failed else 'all OK'}",
          flush=True)
    return ExitCode.ERROR if failed else ExitCode.OK
