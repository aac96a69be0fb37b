"""The link clock (firmware_bridge/clock.py): the autopilot's time read from time_boot_ms, and
the bridge's ages and waits on it, never looser than on the wall. A fake wall clock throughout:
nothing here depends on the machine's speed."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav
from test_bridge_receive_path import frames, heartbeat

from homing.firmware_bridge import LinkClock, LinkConfig, MavlinkLink, SafetyLimits
from homing.firmware_bridge.safety import link_refusal


class FakeWall:
    def __init__(self, t: float = 500.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def fed(rate: float, wall_s: float = 4.0, period_s: float = 0.05,
        boot0_s: float = 100.0) -> tuple[LinkClock, FakeWall]:
    """A clock that has seen time_boot_ms advance `rate` times the wall for `wall_s`."""
    wall = FakeWall()
    clock = LinkClock(wall)
    for i in range(int(wall_s / period_s) + 1):
        wall.t = 500.0 + i * period_s
        clock.observe(round((boot0_s + rate * i * period_s) * 1000), wall.t)
    return clock, wall


def test_without_time_boot_ms_the_link_clock_is_the_wall() -> None:
    wall = FakeWall(123.25)
    clock = LinkClock(wall)
    assert clock.now() == 123.25 and clock.rate == 1.0 and not clock.synced
    assert clock.at_boot(5.0) is None


@pytest.mark.parametrize("rate", [1.0, 4.0, 0.5])
def test_link_time_advances_with_time_boot_ms(rate: float) -> None:
    clock, wall = fed(rate)
    assert clock.rate == pytest.approx(rate, rel=1e-3)
    # anchored at the wall of the first observation, then the autopilot's seconds
    assert clock.now() == pytest.approx(500.0 + rate * 4.0, abs=1e-3)
    wall.t += 0.1                                   # between messages: extrapolated
    assert clock.now() == pytest.approx(500.0 + rate * 4.1, abs=1e-3)
    # a stamp on the autopilot's clock (a SITL frame) maps onto the same line
    assert clock.at_boot(100.0 + rate * 2.0) == pytest.approx(500.0 + rate * 2.0, abs=1e-6)
    assert clock.to_wall(clock.at_wall(501.5)) == pytest.approx(501.5, abs=1e-6)


def test_a_reboot_re_anchors_and_link_time_never_goes_back() -> None:
    clock, wall = fed(4.0)
    before = clock.now()
    wall.t += 0.05
    clock.observe(200, wall.t)                       # time_boot_ms back to 0.2 s: a new boot
    after = clock.now()
    assert after >= before
    assert clock.at_boot(0.2) == pytest.approx(after, abs=0.25)
    wall.t += 0.05
    clock.observe(250, wall.t)
    assert clock.at_boot(0.25) - clock.at_boot(0.2) == pytest.approx(0.05)


def _vehicle(clock: LinkClock) -> MavlinkLink:
    return MavlinkLink(LinkConfig(url="udpin:127.0.0.1:9"), SafetyLimits(link_timeout_s=1.5),
                       None, clock=clock)


def _position(boot_ms: int) -> mav.MAVLink_message:
    return mav.MAVLink_local_position_ned_message(boot_ms, 1.0, 2.0, -2.0, 0, 0, 0)


@pytest.mark.parametrize(("rate", "stale"), [(1.0, False), (4.0, True)])
def test_ages_are_the_autopilots_time(rate: float, stale: bool) -> None:
    """0.5 s of wall since the last position: 0.5 s at speedup 1 (fresh), 2 s at 4 (stale for
    a 1.5 s limit): a sped-up vehicle has flown on for 2 s."""
    wall = FakeWall()
    clock = LinkClock(wall)
    vehicle = _vehicle(clock)
    for i in range(41):                               # 4 s of wall, 20 Hz
        wall.t = 500.0 + 0.1 * i
        vehicle._ingest(frames(heartbeat(4), _position(round(1000 * rate * 0.1 * i))), wall.t)
    wall.t += 0.5
    t = vehicle.telemetry()
    assert t.position_age_s == pytest.approx(0.5 * rate, abs=1e-6)
    assert t.heard_age_s == pytest.approx(0.5 * rate, abs=1e-6)
    assert t.t_s - t.position_t_s == pytest.approx(0.5 * rate, abs=1e-6)
    refusal = link_refusal(t, "GUIDED", vehicle.limits)
    assert (refusal is not None and refusal.code == "stale_link") is stale


def test_a_slow_or_frozen_autopilot_clock_is_still_stale_on_the_wall() -> None:
    """time_boot_ms that stops advancing (or runs slow) never makes old telemetry look fresh:
    an age is at least its wall age."""
    wall = FakeWall()
    vehicle = _vehicle(LinkClock(wall))
    for i in range(41):
        wall.t = 500.0 + 0.1 * i
        vehicle._ingest(frames(heartbeat(4), _position(7000)), wall.t)   # a frozen clock
    wall.t += 2.0
    t = vehicle.telemetry()
    assert t.position_age_s == pytest.approx(2.0) and t.heard_age_s == pytest.approx(2.0)
    assert link_refusal(t, "GUIDED", vehicle.limits).code == "stale_link"


def test_waits_end_at_the_earlier_of_the_link_and_the_wall_deadline() -> None:
    """wait_settled's timeout on a sped-up vehicle ends after timeout / rate of wall; on one
    whose clock is frozen, after the timeout of wall (never later than at speedup 1)."""
    for rate, expected_wall_s in ((4.0, 0.25), (0.0, 1.0)):
        wall = FakeWall()
        clock = LinkClock(wall)
        vehicle = _vehicle(clock)
        for i in range(41):
            wall.t = 500.0 + 0.1 * i
            vehicle._ingest(frames(heartbeat(4), _position(round(1000 * (7 + rate * 0.1 * i)))),
                            wall.t)
        start = wall.t

        def wait(timeout: float, wall: FakeWall = wall) -> None:   # time passes, nothing comes
            wall.t += timeout

        vehicle._changed.wait = wait  # type: ignore[method-assign]
        never = vehicle._wait_for(lambda t: False, 1.0)
        assert not never
        assert wall.t - start == pytest.approx(expected_wall_s, abs=0.11)
