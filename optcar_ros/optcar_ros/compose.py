"""The vehicle stack in one process: odom_ingest, history_buffer, mppi_controller and pwm_output
composed in one executor (lowest latency on the car; intra-process DDS between them).

``optcar_compose --ros-args --params-file config/vehicle.yaml`` runs the same nodes, with the same
parameters, as the four separate processes of the launch file. The executor is multi-threaded, so the
pwm_output watchdog keeps running while an MPPI step is in progress.
"""

from __future__ import annotations

from .common import run_nodes
from .history_buffer import HistoryBufferNode
from .mppi_controller import MppiControllerNode
from .odom_ingest import OdomIngestNode
from .pwm_output import PwmOutputNode

__all__ = ["STACK", "main"]

STACK = (OdomIngestNode, HistoryBufferNode, MppiControllerNode, PwmOutputNode)


def main(args: list[str] | None = None) -> int:
    return run_nodes(STACK, args, multithreaded=True)


if __name__ == "__main__":
    raise SystemExit(main())
