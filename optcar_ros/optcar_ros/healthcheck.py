"""optcar_healthcheck: exit 0 while a stack node reports an OK diagnostics status, else 1.

    optcar_healthcheck [--node mppi_controller] [--timeout 5]

Listens on ``/diagnostics`` for the node's status, named ``<node>: <task>`` (``common.status_name``,
e.g. ``mppi_controller: control loop``), for at most ``--timeout`` seconds. OK gives status 0 at
once. WARN, ERROR, or nothing heard within the timeout gives 1, with the reason on stderr. The
container's HEALTHCHECK and the deployment guide's pre-drive check run it.
"""

from __future__ import annotations

import argparse
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor

from .common import STACK_QOS
from .convert import ConversionError, DiagnosticEntry, message_to_diagnostics

__all__ = ["check_health", "main"]


def check_health(node_name: str, timeout: float, *, context=None) -> tuple[bool, str]:
    """``(healthy, reason)`` from the first status of node ``node_name`` heard within ``timeout`` s: a
    status whose name is ``<node_name>: <task>`` (``common.status_name``), whatever the task."""
    prefix = f"{node_name}: "
    node = rclpy.create_node("optcar_healthcheck", context=context, start_parameter_services=False)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    heard: list[DiagnosticEntry] = []

    def on_diagnostics(msg: DiagnosticArray) -> None:
        try:
            heard.extend(e for e in message_to_diagnostics(msg) if e.name.startswith(prefix))
        except ConversionError:
            pass  # another publisher's malformed status says nothing about ours

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, STACK_QOS)
    try:
        deadline = time.monotonic() + timeout
        while not heard and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.remove_node(node)
        node.destroy_node()
        executor.shutdown()
    if not heard:
        return False, f"no diagnostics status of node {node_name} (named '{prefix}<task>') within {timeout:g} s"
    entry = heard[-1]
    return entry.level == "OK", f"'{entry.name}' is {entry.level}: {entry.message}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="optcar_healthcheck", description=__doc__.splitlines()[0])
    parser.add_argument("--node", default="mppi_controller", help="the stack node whose status counts")
    parser.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for a status")
    args = parser.parse_args(rclpy.utilities.remove_ros_args(sys.argv if argv is None else ["x", *argv])[1:])
    rclpy.init()
    try:
        healthy, reason = check_health(args.node, args.timeout)
    finally:
        rclpy.shutdown()
    print(reason, file=sys.stdout if healthy else sys.stderr)
    return 0 if healthy else 1


if __name__ == "__main__":
    sys.exit(main())
