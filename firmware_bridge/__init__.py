"""The companion computer's MAVLink link to the flight controller (ArduPilot first, PX4 second).

    from homing.firmware_bridge import LinkConfig, MavlinkLink, PositionTarget, SafetyLimits
    with MavlinkLink.connect(LinkConfig(url="udpin:127.0.0.1:14550"),
                             limits=SafetyLimits()) as link:
        t = link.telemetry()
        link.goto(PositionTarget(t.north_m + 0.25, t.east_m, t.down_m, t.yaw_rad))

Modules: link.py (`MavlinkLink`: the state and the threads), clock.py (`LinkClock`: the
autopilot's time, read from time_boot_ms), commands.py (COMMAND_LONG and its
ack), streams.py (telemetry requests), safety.py (the setpoint rules), ownership.py (whose mode
change it was: the pilot-override latch), receive.py (parsing and the telemetry cache),
transport.py, codec.py, flavours.py, types.py, args.py (the shared link options).

Imports pymavlink and the standard library only (design.md allows numpy, but nothing here needs
it): never cv2, torch, deploy, train or sitl.
"""

from homing.firmware_bridge.clock import LinkClock
from homing.firmware_bridge.codec import TYPE_MASK_POSITION_YAW, load_signing_key
from homing.firmware_bridge.link import MavlinkLink
from homing.firmware_bridge.safety import FenceCentre, target_from_step
from homing.firmware_bridge.types import (
    BridgeError,
    CommandResult,
    ConnectTimeout,
    LinkConfig,
    LinkEvent,
    PositionStep,
    PositionTarget,
    SafetyLimits,
    SafetyRefusal,
    StatusText,
    Telemetry,
)

__all__ = [
    "TYPE_MASK_POSITION_YAW",
    "BridgeError",
    "CommandResult",
    "ConnectTimeout",
    "FenceCentre",
    "LinkConfig",
    "LinkClock",
    "LinkEvent",
    "MavlinkLink",
    "PositionStep",
    "PositionTarget",
    "SafetyLimits",
    "SafetyRefusal",
    "StatusText",
    "Telemetry",
    "load_signing_key",
    "target_from_step",
]
