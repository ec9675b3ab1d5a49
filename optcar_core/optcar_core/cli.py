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

Every long-running subcommand shows a progress bar on stderr and ends with a summary; with
``--json`` the summary is one JSON object on stdout. Each subcommand lives in its own module with
``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from . import __version__

__all__ = ["COMMANDS", "main", "build_parser"]

COMMANDS: dict[str, tuple[str, str]] = {
    "generate": ("optcar_core.data.generate", "simulate the pretraining corpus of randomised vehicles"),
    "pretrain": ("optcar_core.train", "train a model on a corpus (also fine-tuning with --init)"),
    "bench": ("optcar_core.bench", "benchmarks (results go in docs/benchmarks.md)"),
    "demo": ("optcar_core.eval.world_demo", "figure-8 in the hardware-free world, with a plot"),
    "eval": ("optcar_core.eval.cli", "evaluate trained models (open-loop prediction errors)"),
    "bag": ("optcar_core.bag_cli", "rosbag2 bags: to-dataset (recorded driving -> corpus), info"),
    "replay": ("optcar_core.eval.replay", "offline evaluation along a recorded bag: open-loop errors, would-be commands"),
    "collect": ("optcar_core.collect", "drive the terrain plant with a data-collection policy into a bag"),
    "sysid": ("optcar_core.sysid", "identify the DBM's terrain parameters from recorded driving"),
    "synth": ("optcar_core.synth", "targeted synthetic rollouts of identified DBMs -> a corpus"),
    "finetune": ("optcar_core.finetune", "fine-tune a pretrained model with a named recipe"),
    "adapt": ("optcar_core.adapt", "bags -> sysid -> synthetic data -> fine-tuning -> report, in one command"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="optcar", description="OptCar control stack tools")
    parser.add_argument("--version", action="version", version=f"optcar {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text) in COMMANDS.items():
        importlib.import_module(module).add_arguments(sub.add_parser(name, help=help_text))
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return importlib.import_module(COMMANDS[args.command][0]).run(args)
    except KeyboardInterrupt:
        print("optcar: interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileExistsError) as exc:  # bad input: the message names the file and field
        print(f"optcar {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
