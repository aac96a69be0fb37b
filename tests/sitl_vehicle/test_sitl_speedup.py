"""`homing-sitl run --speedup N` (sitl/sim_clock.py): the stub's simulated time runs N times the
wall, its streams are per simulated second, a loop that falls behind slows simulated time down
rather than skip it, and the camera stamps frames on the autopilot's clock. The wall is a fake
clock throughout: nothing here depends on the machine's speed."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest

from homing.sitl.autopilot import serve
from homing.sitl.camera_server import CameraServer
from homing.sitl.process import LoopbackPeer, make_autopilot
from homing.sitl.run import SimFrameTimes
from homing.sitl.sim_clock import MAX_WALL_STEP_S, SimClock


class FakeWall:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_speedup_1_is_the_wall_exactly() -> None:
    wall = FakeWall()
    clock = SimClock(1.0, wall)
    wall.t += 12.345
    assert clock.now() == clock.advance() == wall.t == clock.wall_at(wall.t)


@pytest.mark.parametrize("speedup", [2.0, 4.0, 8.0])
def test_simulated_time_runs_n_times_the_wall(speedup: float) -> None:
    wall = FakeWall()
    clock = SimClock(speedup, wall)
    start = clock.now()
    for _ in range(1000):                     # 10 s of wall in 10 ms loop iterations
        wall.t += 0.01
        clock.advance()
    assert clock.now() - start == pytest.approx(10.0 * speedup)
    assert clock.behind_s == 0.0
    assert clock.wall_at(clock.now()) == pytest.approx(wall.t)


def test_a_loop_that_falls_behind_slows_simulated_time_down() -> None:
    """ArduPilot's SITL rule: physics is never skipped. A 0.2 s stall of the loop advances
    simulated time by one capped step, not by 0.2 * N."""
    wall = FakeWall()
    clock = SimClock(4.0, wall)
    start = clock.now()
    wall.t += 0.2
    assert clock.now() - start == pytest.approx(4.0 * MAX_WALL_STEP_S)   # a reader: capped too
    clock.advance()
    assert clock.now() - start == pytest.approx(4.0 * MAX_WALL_STEP_S)
    assert clock.behind_s == pytest.approx(0.2 - MAX_WALL_STEP_S)


def test_the_camera_holds_simulated_time_until_its_frame_or_the_hold_lapses() -> None:
    """A camera slower than N times its rate: simulated time waits at the hold (a frame and a
    half past the frame being rendered) instead of running away from the camera; a hold that
    is never renewed (nobody watching, a stalled renderer) lapses after HOLD_WALL_S."""
    wall = FakeWall()
    clock = SimClock(4.0, wall)
    start = clock.now()
    clock.hold_at(start + 0.1)
    for _ in range(20):                        # 0.2 s of wall: 0.8 s unheld
        wall.t += 0.01
        clock.advance()
    assert clock.now() == pytest.approx(start + 0.1)
    clock.hold_at(start + 0.3)                 # the next frame: on to its hold
    for _ in range(20):
        wall.t += 0.01
        clock.advance()
    assert clock.now() == pytest.approx(start + 0.3)
    for _ in range(60):                        # no frame for 0.6 s of wall: the hold lapses
        wall.t += 0.01
        clock.advance()
    assert clock.now() > start + 0.3
    assert SimClock(1.0, wall).exact           # speedup 1: the wall never waits
    exact = SimClock(1.0, wall)
    exact.hold_at(0.0)
    assert exact.now() == wall.t


class FakeHub:
    """The hub `serve` polls: each poll lets the fake wall run on by its timeout (or
    `stall_s`); stops after `wall_s`."""

    def __init__(self, wall: FakeWall, stop: threading.Event, wall_s: float,
                 stall_s: float = 0.0) -> None:
        self.wall, self.stop, self.end = wall, stop, wall.t + wall_s
        self.stall_s = stall_s

    def poll(self, timeout_s: float) -> list[Any]:
        self.wall.t += max(timeout_s, self.stall_s, 1e-4)
        if self.wall.t >= self.end:
            self.stop.set()
        return []

    def flush(self) -> None:
        pass


def served(speedup: float, wall_s: float, stall_s: float = 0.0
           ) -> tuple[LoopbackPeer, SimClock, FakeWall]:
    wall = FakeWall()
    clock = SimClock(speedup, wall)
    peer = LoopbackPeer(make_autopilot(seed=2, boot_s=clock.now()))
    stop = threading.Event()
    hub: Any = FakeHub(wall, stop, wall_s, stall_s)
    serve(hub, peer.autopilot, stop, clock=clock)
    return peer, clock, wall


@pytest.mark.parametrize("speedup", [1.0, 4.0])
def test_time_boot_ms_and_streams_are_per_simulated_second(speedup: float) -> None:
    peer, clock, wall = served(speedup, wall_s=5.0)
    sim_s = 5.0 * speedup
    boot_ms = [m.time_boot_ms for m in peer.of_type("ATTITUDE")]
    assert boot_ms[-1] / 1000.0 == pytest.approx(sim_s, abs=0.05)
    # HEARTBEAT 1 Hz and ATTITUDE 4 Hz of simulated time: N times as many per wall second
    assert len(peer.of_type("HEARTBEAT")) == pytest.approx(sim_s, abs=1.5)
    assert len(boot_ms) == pytest.approx(4 * sim_s, abs=1.5)
    steps = np.diff(boot_ms)
    assert np.all(np.abs(steps - 250) <= 10 * speedup + 1)
    # the EKF origin (1 s after boot) is simulated time too
    origin_t = next(e.t_s for e in peer.autopilot.events if e.kind == "origin")
    assert origin_t - peer.autopilot.boot_s == pytest.approx(1.0, abs=0.01 * speedup + 1e-6)


def test_a_stalling_loop_keeps_the_streams_whole() -> None:
    """Every poll stalls 0.1 s of wall at speedup 4: simulated time advances one capped step
    per loop (0.1 s), so no ATTITUDE slot (0.25 s) is skipped; the run is slower, not worse."""
    peer, clock, wall = served(4.0, wall_s=5.0, stall_s=0.1)
    boot_ms = [m.time_boot_ms for m in peer.of_type("ATTITUDE")]
    sim_s = boot_ms[-1] / 1000.0
    assert sim_s < 4.0 * 5.0 * 0.5                     # slowed down
    assert np.max(np.diff(boot_ms)) <= 301             # but no gap in the stream
    assert clock.behind_s > 0


def test_the_camera_stamps_frames_on_the_wall_and_on_the_autopilots_clock() -> None:
    wall = FakeWall()
    clock = SimClock(4.0, wall)
    ap = make_autopilot(boot_s=clock.now())
    for _ in range(100):
        wall.t += 0.01
        ap.tick(clock.advance())                        # 1 s of wall, 4 s simulated
    t_sim = ap.vehicle.t_s
    server = CameraServer(lambda: (np.zeros((16, 16), np.uint8), t_sim), port=0, fps=60,
                          times=SimFrameTimes(clock, ap))
    try:
        frame = server.render_one()
    finally:
        server.stop()
    assert frame.t_boot_s == pytest.approx(4.0)
    assert frame.t_capture_s == pytest.approx(wall.t)
    assert b"capture_time_boot=4.000000" in frame.jpeg[:200]


def test_speedup_is_checked() -> None:
    with pytest.raises(ValueError, match="speedup"):
        SimClock(0.0)


@pytest.mark.parametrize(("argv", "message"), [
    (["--speedup", "0"], "--speedup 0: must be > 0"),
    (["--speedup", "nan"], "--speedup nan: must be > 0"),
    (["--speedup", "4", "--fault-log", "f.jsonl"], "not with --speedup"),
])
def test_bad_speedup_is_one_line_naming_the_option(argv: list[str], message: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    from homing.sitl import run

    p = argparse.ArgumentParser()
    run.add_arguments(p)
    assert run.run(p.parse_args(["--no-camera", "--start", "0,0", *argv])) == 2
    assert message in capsys.readouterr().err
