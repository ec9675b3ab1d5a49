"""Several stack nodes in one process with one executor: ``optcar_compose [--nodes a,b,...] --ros-args ...``.

By default all four (odom_ingest, history_buffer, mppi_controller, pwm_output) are composed, which is
what the simulation runs. On the car, ``launch_scripts/vehicle.sh`` and ``vehicle_launch.py`` compose
the first three and run pwm_output as its own process, so that its watchdog keeps running whatever
happens to the controller's process.

The executor is single-threaded. rclpy's multi-threaded executor keeps its waiting thread busy while
a callback runs, and under the GIL that slowed each MPPI step several times over (measured: about
450 ms per lockstep step instead of about 50 ms).
"""

from __future__ import annotations

import argparse
import sys

from .common import run_nodes
from .history_buffer import HistoryBufferNode
from .mppi_controller import MppiControllerNode
from .odom_ingest import OdomIngestNode
from .pwm_output import PwmOutputNode

__all__ = ["NODES", "main"]

NODES = {"odom_ingest": OdomIngestNode, "history_buffer": HistoryBufferNode,
         "mppi_controller": MppiControllerNode, "pwm_output": PwmOutputNode}


def main(args: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if args is None else args)
    split = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    parser = argparse.ArgumentParser(prog="optcar_compose", description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", default=",".join(NODES),
                        help=f"comma-separated, from {', '.join(NODES)} (default: all)")
    own = parser.parse_args(argv[:split])
    names = [n.strip() for n in own.nodes.split(",") if n.strip()]
    unknown = [n for n in names if n not in NODES]
    if unknown or not names:
        parser.error(f"unknown node(s) {', '.join(unknown) or '(none given)'}; choose from {', '.join(NODES)}")
    return run_nodes([NODES[n] for n in names], ["optcar_compose", *argv[split:]])


if __name__ == "__main__":
    raise SystemExit(main())
