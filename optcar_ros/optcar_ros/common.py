"""What every OptCar node shares: QoS profiles, the diagnostics publisher and the process entry point."""

from __future__ import annotations

import signal
import sys
from typing import Callable, Mapping, Sequence

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from .params import ParameterError
from .params_files import ParamsFileError, check_files, params_files_in

__all__ = ["STACK_QOS", "SENSOR_QOS", "Diagnostics", "params_files_ok", "run_nodes"]

STACK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
SENSOR_QOS = qos_profile_sensor_data


class Diagnostics:
    """Publishes one node's DiagnosticStatus (name ``optcar/<node>``) on ``/diagnostics``."""

    def __init__(self, node: Node):
        self.node = node
        self.name = f"optcar/{node.get_name()}"
        self._pub = node.create_publisher(DiagnosticArray, "/diagnostics", STACK_QOS)
        self.level = "OK"

    def publish(self, level: str, message: str, values: Mapping[str, object]) -> None:
        from .convert import diagnostics_to_message  # here: importing this module must not load torch

        self.level = level
        stamp = self.node.get_clock().now().to_msg()
        self._pub.publish(diagnostics_to_message(stamp, self.name, level, message, values))


def params_files_ok(args: Sequence[str] | None = None) -> bool:
    """Check the ``--params-file`` arguments of ``args`` (default ``sys.argv``) with
    ``params_files.check_files``; print each problem on stderr and return False if there is one."""
    try:
        check_files(params_files_in(list(sys.argv if args is None else args)))
    except ParamsFileError as exc:
        for problem in exc.problems:
            print(f"error: parameters: {problem}", file=sys.stderr)
        return False
    return True


def run_nodes(factories: Sequence[Callable[[], Node]], args: list[str] | None = None, *,
              on_spin: Callable[[], int | None] | None = None) -> int:
    """Create the nodes, spin them in one executor until SIGINT/SIGTERM, and clean up.

    A node whose parameters are refused (``ParameterError``) or whose configuration fails
    (``ValueError``) ends the process with status 2 and the message on stderr: fail fast.
    ``on_spin`` is called between callbacks (at least every 0.1 s); a status it returns ends the
    process with that status (``optcar_compose``: a child process that refused its parameters).
    The ``--params-file`` arguments are checked first (``params_files.check_files``: unknown node
    sections, layered overrides that rcl would drop); a problem ends the process with status 2.
    """
    if not params_files_ok(args):
        return 2
    rclpy.init(args=args)
    nodes: list[Node] = []
    executor = SingleThreadedExecutor()  # compose.py says why not the multi-threaded one
    stop = {"flag": False}

    def on_signal(signum, frame):  # stop spinning; the finally block closes everything
        stop["flag"] = True
        executor.wake()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    status = 0
    try:
        for make in factories:
            node = make()
            nodes.append(node)
            executor.add_node(node)
        while rclpy.ok() and not stop["flag"] and not any(getattr(n, "finished", False) for n in nodes):
            executor.spin_once(timeout_sec=0.1)
            if on_spin is not None and (code := on_spin()) is not None:
                status = code
                break
    except (ParameterError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        status = 2
    except Exception as exc:  # e.g. a hardware backend that cannot open: fail fast, with the cause
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
        status = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for node in reversed(nodes):
            close = getattr(node, "close", None)
            if close is not None:
                try:
                    close()
                except Exception as exc:  # closing must reach every node
                    print(f"error while closing {node.get_name()}: {exc}", file=sys.stderr)
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        if rclpy.ok():
            rclpy.shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    if status == 0:
        status = max((getattr(n, "exit_status", 0) for n in nodes), default=0)
    return status
