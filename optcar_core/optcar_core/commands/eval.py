"""``optcar eval``: evaluation of trained models, one sub-subcommand per kind of evaluation.

    optcar eval open-loop --model A.pt B.pt --data DIR     prediction errors on corpus windows
    optcar eval closed-loop --controller dbm --terrain road    MPPI along the figure-8 in simulated time

Each kind is a command module of its own (``commands.eval_open_loop``, ``commands.eval_closed_loop``)
with ``add_arguments(parser)`` and ``run(args) -> int``, listed in ``SUBCOMMANDS``; the evaluations
themselves are the library's ``eval`` package.
"""

from __future__ import annotations

import argparse
import importlib

__all__ = ["SUBCOMMANDS", "add_arguments", "run"]

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "open-loop": ("optcar_core.commands.eval_open_loop", "prediction errors of checkpoints on the same corpus windows"),
    "closed-loop": ("optcar_core.commands.eval_closed_loop", "MPPI (DBM, FKD or IKD) along the figure-8 on a plant"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="eval", required=True)
    for name, (module, help_text) in SUBCOMMANDS.items():
        importlib.import_module(module).add_arguments(sub.add_parser(name, help=help_text))


def run(args: argparse.Namespace) -> int:
    return importlib.import_module(SUBCOMMANDS[args.eval][0]).run(args)
