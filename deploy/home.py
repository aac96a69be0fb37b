"""`homing-onboard` without a subcommand: fly home visually (or, with --check, the pre-flight
check). The command of homing-onboard's table (deploy/onboard.py): `add_arguments(parser)`,
`run(args) -> int`; exit codes in docs/onboard.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import threading
import traceback
from collections.abc import Callable
from typing import Any, Final

from homing.deploy.controller import ControllerConfig, HomingController, Outcome
from homing.deploy.formats import cli
from homing.deploy.formats.calib import CalibrationError, calibration_hash, load_calibration
from homing.deploy.formats.cli import ExitCode, UsageError
from homing.deploy.formats.homing_log import FrameStore, HomingLog, HomingLogError
from homing.deploy.options import (
    add_flight_arguments,
    add_source_arguments,
    controller_config,
    gazes,
    homing_method,
    link_config,
    status_options,
)
from homing.deploy.pipeline import Pipeline
from homing.deploy.refine import ViewHoming
from homing.deploy.session import camera_for, connect, link_clock
from homing.deploy.status import StatusBoard, StatusReporter, StatusServer
from homing.deploy.vehicle_link import VehicleLink

PROG = "homing-onboard"
DESCRIPTION = ("Visual homing on the companion computer (see also: homing-onboard record "
               "--help).")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_source_arguments(p)
    add_flight_arguments(p)


def build_parser() -> argparse.ArgumentParser:
    """`homing-onboard`'s parser as the command line builds it (--config included)."""
    return cli.command_parser(PROG, sys.modules[__name__], config=True)


def run(args: argparse.Namespace) -> int:
    if args.check:
        from homing.deploy.preflight import run_checks

        return run_checks(args)
    from homing.deploy.engine import InferenceEngine, ModelError

    try:
        config = controller_config(args)
        k = gazes(args)
        link_config(args)
        address, rate_hz = status_options(args)
        lens = load_calibration(args.calib)
        method = homing_method(args, lens)
        engine = InferenceEngine(args.model, lens, threads=args.threads)
        if k > 1 and not engine.multi_gaze:
            raise UsageError(f"--gazes {k}: {args.model} was exported before multi-gaze looks "
                             f"(export it again, or --gazes 1)")
        frames = FrameStore(args.save_frames) if args.save_frames else None
        clock = link_clock()    # the frames and the telemetry on the autopilot's time
        camera, unwarp_lens = camera_for(args, lens, clock=clock)
        server = StatusServer(StatusBoard(), *address) if address else None
        log = HomingLog(args.log)
    except (UsageError, CalibrationError, ModelError, HomingLogError, ValueError) as e:
        raise UsageError(str(e)) from None
    board = server.board if server else StatusBoard()
    pipeline = Pipeline(lens, engine, unwarp_lens=unwarp_lens, gazes=k,
                        attitude_unwarp=bool(args.attitude_unwarp))
    log.write("start", argv=args.argv, model=str(args.model), calib=str(args.calib),
              model_path=str(args.model.resolve()), calib_path=str(args.calib.resolve()),
              calib_hash=calibration_hash(lens), camera=args.camera, dry_run=config.dry_run,
              step_m=config.step_m, threads=args.threads, gazes=pipeline.gazes,
              attitude_unwarp=pipeline.attitude_unwarp,
              method=method.name, memory=None if args.memory is None else str(args.memory),
              memory_path=None if args.memory is None else str(args.memory.resolve()),
              adaptive_step=bool(method.view and method.view.adaptive_step),
              save_frames=None if frames is None else str(frames.folder.resolve()),
              decode_reduction=camera.reduction, controller=_controller_fields(config),
              config_file=None if args.config is None else str(args.config),
              model_metadata=dict(engine.metadata))
    outcome: Outcome | None = None
    vehicle = None
    if server is not None:
        server.start()
        print(f"{PROG}: status page at {server.url}", file=sys.stderr, flush=True)
    with cli.stop_on_signals() as stop, camera, log:
        try:
            try:
                vehicle = connect(args, args.max_distance, clock=clock)
            except Exception as e:
                log.write("summary", outcome="no_link", reason=str(e), steps=0, looks=0,
                          exit_code=ExitCode.ERROR)
                print(f"{PROG}: cannot connect to {args.mavlink}: {e}", file=sys.stderr)
                return ExitCode.ERROR
            outcome = _fly(args, vehicle, camera, pipeline, log, config, stop, board, frames,
                           rate_hz, method.view, clock.now)
        finally:
            if server is not None:
                server.close()
        board.set_outcome(outcome.outcome)
        log.write("summary", outcome=outcome.outcome, reason=outcome.reason,
                  steps=outcome.steps, looks=outcome.looks,
                  exit_code=int(exit_code(outcome.outcome)))
    print(f"{PROG}: {outcome.outcome}: {outcome.reason} ({outcome.steps} steps)",
          file=sys.stderr)
    return exit_code(outcome.outcome)


# The controller's outcome names (controller.Outcome), and this command's own: error (an
# unexpected exception in the loop) and no_link (no autopilot to connect to).
_EXIT_CODE_OF_OUTCOME: Final = {
    "arrived": ExitCode.OK, "interrupted": ExitCode.OK, "pilot_override": ExitCode.OK,
    "error": ExitCode.ERROR, "no_link": ExitCode.ERROR,
    "max_steps": ExitCode.NOT_HOME, "camera_lost": ExitCode.NOT_HOME,
    "refused": ExitCode.NOT_HOME, "safety": ExitCode.NOT_HOME,
}


def exit_code(outcome: str) -> ExitCode:
    """The exit code of a homing run's outcome: 0 home, interrupted or the pilot took over; 1
    an unexpected error; 3 stopped without arriving. ValueError for an unknown outcome."""
    try:
        return _EXIT_CODE_OF_OUTCOME[outcome]
    except KeyError:
        raise ValueError(f"no exit code for the outcome {outcome!r}") from None


def _controller_fields(config: ControllerConfig) -> dict[str, Any]:
    """The controller's settings for the start line (what replay needs to decide again)."""
    return dataclasses.asdict(config)


def _hold_quietly(vehicle: VehicleLink, log: HomingLog) -> None:
    try:
        vehicle.hold()
    except Exception as e:  # the link may be what failed
        log.write("warning", text=f"hold after error failed: {e}")


def _fly(args: argparse.Namespace, vehicle: VehicleLink, camera: Any, pipeline: Pipeline,
         log: HomingLog, config: ControllerConfig, stop: threading.Event, board: StatusBoard,
         frames: FrameStore | None, rate_hz: float, view: ViewHoming | None,
         clock: Callable[[], float]) -> Outcome:
    """The controller over a connected vehicle, timing the vehicle's durations (settling,
    frame ages and waits) on `clock`, the link clock; an unexpected error holds, is logged and
    becomes the `error` outcome (exit 1)."""
    reporter = None
    if rate_hz > 0:
        reporter = StatusReporter(board, vehicle, rate_hz,
                                  on_error=lambda text: log.write("warning", text=text)).start()
    controller = HomingController(vehicle, camera, pipeline, log, config, stop, clock=clock,
                                  status=board, frames=frames, view=view)
    try:
        return controller.run()
    except Exception as e:
        log.write("error", error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc())
        if not config.dry_run:
            _hold_quietly(vehicle, log)
        try:
            vehicle.status_text(f"homing: error {type(e).__name__}"[:50], 3)
        except Exception:
            pass
        print(f"{PROG}: {type(e).__name__}: {e} (vehicle told to hold; see {args.log})",
              file=sys.stderr)
        return Outcome("error", f"{type(e).__name__}: {e}", controller.steps, controller.looks)
    finally:
        if reporter is not None:
            reporter.close()
        vehicle.close()
