"""`homing-sitl SUBCOMMAND ...`: one console script, one module per subcommand.

Each subcommand module exposes `add_arguments(parser)` and `run(args) -> int`
(homing.deploy.formats.cli, shared with every console script); it is imported only when its
subcommand is used, so `homing-sitl render` does not pay for the autopilot. Every subcommand
also takes `--config FILE` (TOML, its options as keys; the command line overrides it) and
`--print-config` (homing.deploy.formats.config, shared with homing-onboard).
"""

from __future__ import annotations

import sys

from homing.deploy.formats.cli import Command, CommandTable, dispatch


def _command(module: str, help_text: str) -> Command:
    return Command(f"homing.sitl.{module}", help_text, config=True)


TABLE = CommandTable("homing-sitl", __doc__.splitlines()[0], {
    "render": _command("render_cli", "render one raw frame or panorama, or a contact sheet"),
    "learning-flight": _command("learning_flight",
                                "render a learning flight folder (grid or spiral)"),
    "recording": _command("recording", "a learning flight as a video and a tlog, on their own "
                                        "clocks, with the truth (homing-train import)"),
    "run": _command("run", "run the simulated vehicle: MAVLink autopilot stub + camera stream"),
    "camera": _command("camera_follow", "the camera alone, following any MAVLink vehicle "
                                        "(--follow URL)"),
    "mission": _command("mission", "one whole mission: learn, train, export, fly out, home"),
    "campaign": _command("campaign", "homing campaigns as in the paper (many missions)"),
    "soak": _command("soak", "homing missions under random, seeded faults (make soak)"),
    "demo": _command("demo", "one spiral mission end to end on embedded defaults (make demo)"),
})


def main(argv: list[str] | None = None) -> int:
    return dispatch(TABLE, argv)


if __name__ == "__main__":
    sys.exit(main())
