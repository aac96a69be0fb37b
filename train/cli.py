"""Console scripts of `homing.train`: `homing-train` (train_main) and `homing-eval` (eval_main),
each only its command table (homing.deploy.formats.cli); the commands are train_cli.py,
import_cli.py (homing-train import), eval_cli.py (homing-eval without a subcommand),
eval_table.py, flight_report.py and reproduce.py."""

from __future__ import annotations

from homing.deploy.formats.cli import Command, CommandTable, dispatch

TRAIN = CommandTable(
    "homing-train", "Train the paper's BearingNet on a learning flight.",
    {"import": Command("homing.train.import_cli",
                       "outside data (images + positions CSV) -> a learning-flight folder")},
    default=Command("homing.train.train_cli", "train a run"),
)

EVAL = CommandTable(
    "homing-eval", "Evaluate a trained run as in the paper.",
    {
        "table": Command("homing.train.eval_table", "the paper's table, averaged over seeds"),
        "flight": Command("homing.train.flight_report",
                          "the field kit's report of a flight log (homing.jsonl)"),
        "closed-loop": Command("homing.train.closed_loop",
                               "home from a ring of starts in the flight's world (no SITL)"),
        "baselines": Command("homing.train.baselines_cli",
                             "perfect memory and RIDF descent beside the CNN, same views"),
        "reproduce": Command("homing.train.reproduce",
                             "the paper's experiments in one command"),
    },
    default=Command("homing.train.eval_cli", "evaluate a run"),
)


def train_main(argv: list[str] | None = None) -> int:
    return dispatch(TRAIN, argv)


def eval_main(argv: list[str] | None = None) -> int:
    return dispatch(EVAL, argv)
