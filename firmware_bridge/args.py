"""Command-line options for the link, shared by every program that talks to the autopilot
(`homing-onboard`, `python -m homing.firmware_bridge`), and a link check.

    parser = argparse.ArgumentParser()
    add_link_arguments(parser)
    config = link_config_from_args(parser.parse_args())   # ValueError names the flag
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time

from homing.firmware_bridge.codec import load_signing_key
from homing.firmware_bridge.types import (
    BridgeError,
    LinkConfig,
    parse_host_port,
    transport_kind,
)


def add_link_arguments(parser: argparse.ArgumentParser, default_url: str | None = None,
                       required: bool = True) -> None:
    """The link options; `required=False` leaves --mavlink out unless given (None)."""
    g = parser.add_argument_group("MAVLink link")
    g.add_argument("--mavlink", default=default_url, required=required and default_url is None,
                   metavar="URL", help="pymavlink connection string: udpin:HOST:PORT, "
                   "udpout:HOST:PORT, tcp:HOST:PORT, or a serial device /dev/ttyAMA0,921600")
    g.add_argument("--heartbeat-timeout", type=float, default=10.0, metavar="S",
                   help="how long to wait for the autopilot's heartbeat (default 10)")
    g.add_argument("--system-id", type=int, default=None, metavar="N",
                   help="our MAVLink system id (default: the autopilot's)")
    g.add_argument("--signing-key-file", default=None, metavar="FILE",
                   help="MAVLink 2 signing key: 32 raw bytes, 64 hex digits or a passphrase")
    g.add_argument("--require-signed", action="store_true",
                   help="drop unsigned incoming messages (needs --signing-key-file)")
    g.add_argument("--tlog", default=None, metavar="FILE",
                   help="log every MAVLink message sent and received (pymavlink tlog)")
    g.add_argument("--peer", default=None, metavar="HOST:PORT",
                   help="udpin/udp only: hear and answer only this address (default: the "
                        "address of the autopilot's first heartbeat)")


def link_config_from_args(args: argparse.Namespace) -> LinkConfig:
    """LinkConfig from add_link_arguments' options; ValueError naming the flag."""
    key = None
    if args.signing_key_file:
        try:
            key = load_signing_key(args.signing_key_file)
        except ValueError as e:
            raise ValueError(f"--signing-key-file: {e}") from None
    if args.require_signed and key is None:
        raise ValueError("--require-signed needs --signing-key-file")
    if not (math.isfinite(args.heartbeat_timeout) and args.heartbeat_timeout > 0):
        raise ValueError(f"--heartbeat-timeout must be positive, got {args.heartbeat_timeout}")
    if args.system_id is not None and not 1 <= args.system_id <= 255:
        raise ValueError(f"--system-id must be in 1..255, got {args.system_id}")
    if args.peer is not None:
        try:
            parse_host_port(args.peer)
        except ValueError as e:
            raise ValueError(f"--peer: {e}") from None
        if transport_kind(args.mavlink) != "udpin":
            raise ValueError(f"--peer applies to a udpin:/udp: listening endpoint, not to "
                             f"{args.mavlink}")
    return LinkConfig(url=args.mavlink, heartbeat_timeout_s=args.heartbeat_timeout,
                      signing_key=key, require_signed=args.require_signed,
                      tlog_path=args.tlog, system_id=args.system_id, peer=args.peer)


def main(argv: list[str] | None = None) -> int:
    """`python -m homing.firmware_bridge --mavlink URL`: connect, print the telemetry as JSON
    lines for a few seconds (a link check before flight; sends no command but the telemetry
    requests)."""
    parser = argparse.ArgumentParser(prog="python -m homing.firmware_bridge",
                                     description=main.__doc__)
    add_link_arguments(parser)
    parser.add_argument("--seconds", type=float, default=3.0, help="how long to watch")
    parser.add_argument("-v", "--verbose", action="store_true", help="log link events")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(message)s")
    from homing.firmware_bridge.link import MavlinkLink

    prog = parser.prog
    try:
        config = link_config_from_args(args)
        vehicle = MavlinkLink.connect(config)
    except (ValueError, BridgeError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2 if isinstance(e, ValueError) else 1
    with vehicle:
        deadline = time.monotonic() + args.seconds
        while True:
            t = vehicle.telemetry()
            print(json.dumps({"autopilot": t.autopilot, "system_id": t.system_id,
                              "mode": t.mode, "armed": t.armed, "north_m": t.north_m,
                              "east_m": t.east_m, "down_m": t.down_m, "yaw_rad": t.yaw_rad,
                              "origin_known": t.origin_known, "link_ok": t.link_ok,
                              "heartbeat_age_s": round(t.heartbeat_age_s, 3),
                              "streams": vehicle.streams_requested_with,
                              "udp_peer": t.udp_peer,
                              "ignored_other_peers": t.ignored_other_peers}), flush=True)
            if time.monotonic() >= deadline:
                return 0
            time.sleep(1.0)
