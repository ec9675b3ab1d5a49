"""The ``optcar`` command: one subcommand per pipeline stage.

    optcar generate --out DIR ...       simulate the pretraining corpus of randomised vehicles
    optcar pretrain --data DIR ...      train an FKD/IKD model (torchrun for several processes)
    optcar bench dynamics               throughput of the batched DBM / plant step
    optcar demo                         drive the figure-8 in the hardware-free world and plot it
    optcar eval open-loop --model CKPT  prediction errors of checkpoints on corpus windows, side by side
    optcar bag to-dataset BAG --out DIR recorded driving (rosbag2) -> a corpus; optcar bag info BAG
    optcar collect --terrain T --out BAG  drive the terrain plant with a data-collection policy
    optcar sysid --data BAG|DIR --out P   identify the DBM's terrain parameters (least squares)
    optcar synth --params P --out DIR     targeted synthetic rollouts of identified DBMs
    optcar finetune --init CKPT --data DIR... --recipe R --out CKPT   fine-tuning recipes
    optcar adapt --bags DIR --init CKPT --out DIR   the whole specialisation chain, with a report
    optcar experiments train --scale S --work DIR   every model of the experiments, resumable

Every long-running subcommand shows a progress bar on stderr and ends with a summary; with
``--json`` the summary is one JSON object on stdout. Each subcommand lives in its own module of the
``commands`` package with ``add_arguments(parser)`` and ``run(args) -> int`` (``COMMANDS``); a module
is imported only when its command is chosen. The library imports no command.

Errors: an error is one line on stderr, ``optcar CMD: error: ...``, without a traceback. Bad input
(``ValueError``: every error naming a file and field derives from it; ``OSError``: a file that
cannot be read or written) exits 2; anything else exits 1 and says it is unexpected. A subcommand
may answer for itself with 1 (``optcar bag``: nothing usable). ``optcar --debug CMD ...`` (or
``OPTCAR_DEBUG=1``) prints the traceback as well, with the same line and exit status.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback

from . import __version__

__all__ = ["COMMANDS", "main", "build_parser", "debugging", "print_error"]

COMMANDS: dict[str, tuple[str, str]] = {
    "generate": ("optcar_core.commands.generate", "simulate the pretraining corpus of randomised vehicles"),
    "pretrain": ("optcar_core.commands.pretrain", "train a model on a corpus (also fine-tuning with --init)"),
    "bench": ("optcar_core.commands.bench", "benchmarks (results go in docs/benchmarks.md)"),
    "demo": ("optcar_core.commands.demo", "figure-8 in the hardware-free world, with a plot"),
    "eval": ("optcar_core.commands.eval", "evaluate trained models (open-loop prediction errors)"),
    "bag": ("optcar_core.commands.bag", "rosbag2 bags: to-dataset (recorded driving -> corpus), info"),
    "replay": ("optcar_core.commands.replay",
               "offline evaluation along a recorded bag: open-loop errors, would-be commands"),
    "collect": ("optcar_core.commands.collect", "drive the terrain plant with a data-collection policy into a bag"),
    "sysid": ("optcar_core.commands.sysid", "identify the DBM's terrain parameters from recorded driving"),
    "synth": ("optcar_core.commands.synth", "targeted synthetic rollouts of identified DBMs -> a corpus"),
    "finetune": ("optcar_core.commands.finetune", "fine-tune a pretrained model with a named recipe"),
    "adapt": ("optcar_core.commands.adapt", "bags -> sysid -> synthetic data -> fine-tuning -> report, in one command"),
    "experiments": ("optcar_core.commands.experiments", "the paper's experiments at a named scale: train every model"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser, with the arguments of ``command`` only (None: of every command).

    Only the chosen command's module is imported: the others (and torch, which most of them load)
    stay out of ``optcar --help`` and of every other command's start-up."""
    parser = argparse.ArgumentParser(prog="optcar", description="OptCar control stack tools")
    parser.add_argument("--version", action="version", version=f"optcar {__version__}")
    parser.add_argument("--debug", action="store_true",
                        help="print the traceback of an error as well (also OPTCAR_DEBUG=1)")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        if command is None or name == command:
            importlib.import_module(module).add_arguments(p)
    return parser


def _command_of(argv: list[str]) -> str:
    """The subcommand named in ``argv`` (its first word that is not an option), or ``""``."""
    return next((a for a in argv if not a.startswith("-")), "")


def _one_line(exc: BaseException) -> str:
    """The exception's message on one line (continuation lines joined with '; ')."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return "; ".join(lines) or type(exc).__name__


def debugging(args: argparse.Namespace | None = None) -> bool:
    """Whether tracebacks are wanted: ``--debug`` or ``OPTCAR_DEBUG`` set (and not ``0``)."""
    return bool(getattr(args, "debug", False)) or os.environ.get("OPTCAR_DEBUG", "") not in ("", "0")


def print_error(name: str, exc: BaseException, args: argparse.Namespace | None = None, *,
                unexpected: bool = False) -> None:
    """The one error line ``NAME: error: ...`` on stderr, after the traceback when ``debugging``.

    For the subcommands that answer an error with their own exit status (``optcar bag``)."""
    debug = debugging(args)
    if debug:
        traceback.print_exception(exc)
    if unexpected:
        hint = "" if debug else " (optcar --debug ... prints the traceback)"
        print(f"{name}: error: unexpected {type(exc).__name__}: {_one_line(exc)}{hint}", file=sys.stderr)
    else:
        print(f"{name}: error: {_one_line(exc)}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(_command_of(argv)).parse_args(argv)
    name = f"optcar {args.command}"
    try:
        return importlib.import_module(COMMANDS[args.command][0]).run(args)
    except KeyboardInterrupt:
        print("optcar: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as exc:  # bad input: the message names the file and field
        print_error(name, exc, args)
        return 2
    except Exception as exc:  # noqa: BLE001 - a bug or an environment failure: still one line
        print_error(name, exc, args, unexpected=True)
        return 1


if __name__ == "__main__":
    sys.exit(main())
