"""`homing-onboard`: visual homing on the companion computer, and its subcommands.

    homing-onboard --mavlink udp:127.0.0.1:14550 --camera SRC --model model.onnx \\
                   --calib calib.yaml [--log homing.jsonl] [--dry-run] ...
    homing-onboard --config onboard.toml [--print-config | --check]
    homing-onboard record --mavlink ... --camera SRC --calib calib.yaml --out flight/
    homing-onboard replay --log homing.jsonl [--frames DIR] [--model other.onnx] [--calib ..]
    homing-onboard memory flight/ --out memory.npz
    homing-onboard learn flight/ --out model.onnx [--int8] [--mavlink URL]
    homing-onboard install-service [--user] [--config onboard.toml]

Exit codes: 0 arrived, interrupted (SIGINT/SIGTERM) or the pilot took over; 1 unexpected error
(the vehicle was told to hold), or a failed --check; 2 bad input; 3 stopped without arriving.
docs/onboard.md, docs/fieldkit.md.

Only the command table: each command is a library module (homing.deploy.home without a
subcommand), so that nothing imports this entry point.
"""

from __future__ import annotations

import sys

from homing.deploy.formats.cli import Command, CommandTable, dispatch

TABLE = CommandTable(
    "homing-onboard", "Visual homing on the companion computer.",
    {
        "record": Command("homing.deploy.recorder", "record a learning flight (frames + poses)",
                          config=True),
        "replay": Command("homing.deploy.replay", "run the pipeline again on a flight's frames",
                          config=True),
        "memory": Command("homing.deploy.memory_cli",
                          "keep a learning flight's views for homing by view (memory.npz)"),
        "learn": Command("homing.deploy.learn_cli",
                         "train, quantize and export the network here, without torch"),
        "install-service": Command("homing.deploy.service",
                                   "write a systemd unit running homing-onboard --config FILE"),
    },
    default=Command("homing.deploy.home", "visual homing", config=True),
)


def main(argv: list[str] | None = None) -> int:
    return dispatch(TABLE, argv)


if __name__ == "__main__":
    sys.exit(main())
