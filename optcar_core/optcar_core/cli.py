"""The ``optcar`` command: one subcommand per pipeline stage.

    optcar bench dynamics [--json]      throughput of the batched DBM / plant step
    optcar demo [--json]                drive the figure-8 in the hardware-free world and plot it

Every long-running subcommand shows a progress bar on stderr and ends with a summary; with
``--json`` the summary is one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import sys

from . import __version__

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    from . import bench
    from .eval import world_demo

    parser = argparse.ArgumentParser(prog="optcar", description="OptCar control stack tools")
    parser.add_argument("--version", action="version", version=f"optcar {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    bench.add_arguments(sub.add_parser("bench", help="benchmarks (results go in docs/benchmarks.md)"))
    world_demo.add_arguments(sub.add_parser("demo", help="figure-8 in the hardware-free world, with a plot"))
    parser.set_defaults()
    return parser


def main(argv: list[str] | None = None) -> int:
    from . import bench
    from .eval import world_demo

    args = build_parser().parse_args(argv)
    handlers = {"bench": bench.run, "demo": world_demo.run}
    try:
        return handlers[args.command](args)
    except KeyboardInterrupt:
        print("optcar: interrupted", file=sys.stderr)
        return 130
    except ValueError as exc:  # configuration errors name the file and field; no traceback needed
        print(f"optcar {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
