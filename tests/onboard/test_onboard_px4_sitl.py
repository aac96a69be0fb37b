"""Acceptance (issue 18, PX4): `homing-onboard --takeoff` against the stub in its PX4
personality (`homing-sitl run --autopilot px4`), in its own order: OFFBOARD on the ground,
arm, take off, steps. The bridge keeps the OFFBOARD stream alive while disarmed (PX4 arms in
OFFBOARD only with it) and takes off with an OFFBOARD setpoint, so the mode is OFFBOARD from the
request to the end; a pilot's change to Hold during the steps is still an override. Without
--takeoff, homing-onboard stands by (a hold stream, no mode command) so that PX4 takes the
pilot's own switch to OFFBOARD.

The model is a seeded untrained BearingNet (steps in reproducible directions, not a good model);
the arrival test is switched off (a window longer than the flight). Nothing is asserted on
wall-clock durations: the flights are bounded by their step count and generous timeouts.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from onboard_sitl_support import finish, steps_sent, truth, untrained_model
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from homing.deploy.formats.homing_log import read_log
from homing.firmware_bridge import LinkConfig, MavlinkLink
from homing.sitl.process import SitlProcess
from homing.sitl.world import build_world

pytestmark = pytest.mark.slow

WORLD, SEED, SIZE, ALT_M, STEP_M = "landmarks", 1, 240, 1.89, 0.25
NEST_ENU = tuple(build_world(WORLD, seed=SEED).nest_enu_m)


@contextmanager
def px4_vehicle(tmp: Path) -> Iterator[tuple[SitlProcess, Path]]:
    """A fresh PX4 stub on the ground 2.5 m from the nest (two MAVLink peers: homing-onboard
    and the pilot), and the untrained model for its calibration."""
    start = (NEST_ENU[0] - 2.0, NEST_ENU[1] - 1.5)
    with SitlProcess("--autopilot", "px4", world=WORLD, seed=SEED, start=start,
                     camera_size=SIZE, peers=2) as sitl:
        relax_offboard_loss(sitl.peer_urls[1])
        calib = tmp / "calib.yaml"
        calib.write_bytes(sitl.calib_path.read_bytes())
        yield sitl, untrained_model(calib, tmp / "model.onnx")


def relax_offboard_loss(url: str, seconds: float = 5.0) -> None:
    """COM_OF_LOSS_T (PX4's 1 s) raised for these tests, which are about who selects OFFBOARD
    and when, not about the loss timer (tests/sitl_vehicle/test_sitl_px4_protocol.py is): on a
    machine at load 9 homing-onboard's setpoint stream once paused for over a second and the
    stub returned home, as PX4 would. Set through the pilot's port before the pilot uses it."""
    link = mavutil.mavlink_connection(url, source_system=254, dialect="ardupilotmega")
    try:
        assert link.wait_heartbeat(timeout=30) is not None, "no heartbeat from the PX4 stub"
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            link.mav.param_set_send(link.target_system, link.target_component, b"COM_OF_LOSS_T",
                                    seconds, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            echo = link.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
            if echo is not None and echo.param_id == "COM_OF_LOSS_T":
                assert echo.param_value == pytest.approx(seconds)
                return
        pytest.fail("the PX4 stub did not confirm COM_OF_LOSS_T")
    finally:
        link.close()


def onboard(sitl: SitlProcess, model: Path, tmp: Path, *extra: str,
            takeoff: bool = True) -> subprocess.Popen:
    argv = [sys.executable, "-m", "homing.deploy.onboard", "--mavlink", sitl.peer_urls[0],
            "--camera", sitl.camera_url, "--model", str(model),
            "--calib", str(tmp / "calib.yaml"), "--log", str(tmp / "homing.jsonl"),
            "--tlog", str(tmp / "onboard.tlog"), *(["--takeoff", str(ALT_M)] if takeoff else []),
            "--step-m", str(STEP_M), "--min-confidence", "0", "--arrival-window", "50",
            # the first frames of a fresh SITL camera can take seconds on a loaded machine
            "--camera-lost", "60", *extra]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def sent_by_onboard(tlog: Path, kind: str) -> list:
    """What homing-onboard's bridge (component 191) sent, by message type."""
    log = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    out = []
    while (m := log.recv_match()) is not None:
        if m.get_srcComponent() == 191 and m.get_type() == kind:
            out.append(m)
    return out


def test_takeoff_offboard_first_then_steps(tmp_path: Path) -> None:
    steps = 4
    with px4_vehicle(tmp_path) as (sitl, model):
        code, err = finish(onboard(sitl, model, tmp_path, "--max-steps", str(steps)), 240)
        t_exit = time.time()
        records = truth(sitl)
    log = read_log(tmp_path / "homing.jsonl")
    assert code == 3 and log[-1]["outcome"] == "max_steps", err[-2000:]   # all steps flown
    sent = steps_sent(tmp_path / "homing.jsonl")
    assert len(sent) == steps and all(r["refusal"] is None for r in sent)
    # from our OFFBOARD request to the exit: OFFBOARD only (no AUTO.TAKEOFF, no Hold, no
    # offboard loss while disarmed), armed on the ground first, then the climb and the steps
    first = next(i for i, r in enumerate(records) if r["mode"] == "OFFBOARD")
    flight = [r for r in records[first:] if r["t_unix_s"] <= t_exit]
    assert {r["mode"] for r in flight} == {"OFFBOARD"}
    assert not flight[0]["armed"] and flight[-1]["armed"]
    assert max(r["up_m"] for r in flight) == pytest.approx(ALT_M, abs=0.15)
    path = sum(math.dist((a["east_m"], a["north_m"]), (b["east_m"], b["north_m"]))
               for a, b in zip(flight, flight[1:], strict=False))
    # every look waits until settled: all steps but the last are flown (the stop's hold may
    # cut the last one short)
    assert path > 0.8 * (steps - 1) * STEP_M
    commands = sent_by_onboard(tmp_path / "onboard.tlog", "COMMAND_LONG")
    assert [m.command for m in commands if m.command in (
        mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_NAV_TAKEOFF)
    ] == [mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_COMPONENT_ARM_DISARM]   # no NAV_TAKEOFF


def test_a_pilots_hold_during_the_steps_is_an_override(tmp_path: Path) -> None:
    with px4_vehicle(tmp_path) as (sitl, model):
        pilot = MavlinkLink.connect(LinkConfig(url=sitl.peer_urls[1]))
        proc = onboard(sitl, model, tmp_path, "--max-steps", "40")
        try:
            deadline = time.monotonic() + 120
            while len(steps_sent(tmp_path / "homing.jsonl")) < 2:
                if proc.poll() is not None or time.monotonic() > deadline:
                    pytest.fail(f"homing-onboard did not fly two steps: {finish(proc, 5)}")
                time.sleep(0.1)
            assert pilot.set_mode("LOITER").accepted     # the pilot's Hold (AUTO.LOITER)
            t_override = time.monotonic()
            code, err = finish(proc, 20)
            still = truth(sitl)[-1]
            time.sleep(1.5)      # longer than COM_OF_LOSS_T: Hold needs no stream
            last = truth(sitl)[-1]
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            pilot.close()
    log = read_log(tmp_path / "homing.jsonl")
    assert code == 0 and log[-1]["outcome"] == "pilot_override", err[-2000:]
    assert [r for r in steps_sent(tmp_path / "homing.jsonl") if r["t_s"] > t_override] == []
    assert last["mode"] == "AUTO.LOITER" and last["armed"]
    assert math.dist((last["east_m"], last["north_m"]),
                     (still["east_m"], still["north_m"])) < 0.05
    # the bridge asked for OFFBOARD once, and never again after the pilot's Hold
    modes = [m for m in sent_by_onboard(tmp_path / "onboard.tlog", "COMMAND_LONG")
             if m.command == mav.MAV_CMD_DO_SET_MODE]
    assert len(modes) == 1 and modes[0].param2 == 6


def test_the_pilots_hand_over_to_offboard_without_takeoff(tmp_path: Path) -> None:
    """Without --takeoff homing-onboard waits for the pilot's OFFBOARD and armed. PX4 takes the
    pilot's OFFBOARD only while setpoints stream, so homing-onboard stands by with a hold
    stream; it never selects a mode or arms itself."""
    steps = 3
    with px4_vehicle(tmp_path) as (sitl, model):
        pilot = MavlinkLink.connect(LinkConfig(url=sitl.peer_urls[1]))
        proc = None
        try:
            deadline = time.monotonic() + 30
            while not pilot.telemetry().position_known:
                assert time.monotonic() < deadline, "no position from the SITL"
                time.sleep(0.1)
            # MAVSDK's order: arm in Hold, NAV_TAKEOFF (AUTO.TAKEOFF, then Hold)
            assert pilot.arm().accepted and pilot.takeoff(ALT_M).accepted
            while not (pilot.telemetry().mode == "LOITER" and -pilot.telemetry().down_m > 2.0):
                assert time.monotonic() < deadline, "takeoff did not complete"
                time.sleep(0.1)
            # nothing streams yet: PX4 refuses OFFBOARD
            offboard = (mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
            assert pilot._command_long(*offboard).result_name == "TEMPORARILY_REJECTED"
            proc = onboard(sitl, model, tmp_path, "--max-steps", str(steps), takeoff=False)
            log_path = tmp_path / "homing.jsonl"
            while not (log_path.exists() and any(r["event"] == "waiting"
                                                 for r in read_log(log_path))):
                if proc.poll() is not None or time.monotonic() > deadline + 60:
                    pytest.fail(f"homing-onboard did not wait: {finish(proc, 5)}")
                time.sleep(0.1)
            time.sleep(1.5)      # PX4's docs: the signal for more than a second before
            t_switch = time.time()
            assert pilot._command_long(*offboard).accepted      # the pilot's switch
            code, err = finish(proc, 120)
            t_exit = time.time()
            records = truth(sitl)
        finally:
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
            pilot.close()
    log = read_log(tmp_path / "homing.jsonl")
    assert code == 3 and log[-1]["outcome"] == "max_steps", err[-2000:]
    assert len(steps_sent(tmp_path / "homing.jsonl")) == steps
    flight = [r for r in records if t_switch + 1.0 <= r["t_unix_s"] <= t_exit]
    assert {r["mode"] for r in flight} == {"OFFBOARD"}
    commands = sent_by_onboard(tmp_path / "onboard.tlog", "COMMAND_LONG")
    assert not [m for m in commands if m.command in (
        mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_NAV_TAKEOFF)]
