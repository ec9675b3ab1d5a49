"""What every OptCar node shares: QoS profiles, the diagnostics publisher and the process entry point."""

from __future__ import annotations

import math
import os
import signal
import socket
import sys
import threading
import time
from types import MappingProxyType
from typing import Callable, Mapping, Sequence

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from .params import ParameterError
from .params_files import ParamsFileError, check_files, params_files_in

__all__ = ["STACK_QOS", "REFERENCE_QOS", "SENSOR_QOS", "ODOM_QOS", "STATUS_TASKS", "HARDWARE_ID_ENV",
           "ThreadedReader", "Diagnostics", "default_hardware_id", "params_files_ok", "run_nodes", "status_name"]

STACK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
# References (/optcar/reference, mppi_controller's ~/reference): latched, so that a path published once,
# before its subscriber started, still arrives. A transient-local reader matches only transient-local
# writers; a transient-local writer serves volatile readers too (the recorder's, a plain echo).
REFERENCE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)
SENSOR_QOS = qos_profile_sensor_data
# /odom: sensor-data QoS (best effort, as odometry sources publish it) with room for bursts: the
# sensor-data depth of 5 lost real samples to a 1 kHz flood from a second publisher
ODOM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)


class ThreadedReader:
    """One raw subscription read by a thread of its own, off the executor.

    rclpy's executor costs a fraction of a millisecond of CPU per wake-up, one per message when idle: a
    1 kHz flood of bad odometry then took a third of a core in the composed process, and its queue lost
    real samples whenever an MPPI step held the executor. This thread waits on a wait set holding only
    this subscription and takes every message as it comes (several times cheaper), calling
    ``handle(raw_bytes)`` in the thread; the executor never wakes for the topic. The subscription
    belongs to a small node of its own (``<node>_reader``: no parameter services, no command-line
    arguments, so no /clock subscription that nobody reads), in the node's context and namespace.
    ``handle`` must be cheap and must only touch what this thread owns (its publishers, its state).
    When a message comes within ``BURST`` (5 ms: a flood, not a sensor) of the end of the last batch,
    the thread waits ``gather`` seconds before it takes what has come, so that a flood costs one
    wake-up and one hand-over of the GIL per batch instead of one per message; a sensor's samples are
    taken at once.
    ``close()`` stops and joins the thread.
    """

    BURST = 0.005

    def __init__(self, node: Node, msg_type: type, topic: str, qos: QoSProfile, handle: Callable[[bytes], None],
                 *, gather: float = 0.005):
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        self._rclpy = _rclpy
        self.topic = node.resolve_topic_name(topic)
        self._node: Node | None = rclpy.create_node(f"{node.get_name()}_reader", namespace=node.get_namespace(),
                                       context=node.context, start_parameter_services=False,
                                       use_global_arguments=False, enable_rosout=False)
        self.subscription = self._node.create_subscription(msg_type, self.topic, lambda _: None, qos, raw=True)
        self._wake = self._node.create_guard_condition(lambda: None)
        self._handle = handle
        self._gather = gather
        self._stop = False
        self.taken = 0
        self.error: BaseException | None = None
        self._thread: threading.Thread | None = threading.Thread(target=self._run, name=f"{node.get_name()}-reader",
                                                                 daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sub, context = self.subscription, self._node.context  # type: ignore[union-attr]  # set until close()
        wait_set = self._rclpy.WaitSet(1, 1, 0, 0, 0, 0, context.handle)
        done = -math.inf  # when the last batch was handled
        try:
            while not self._stop and context.ok():
                wait_set.clear_entities()
                wait_set.add_subscription(sub.handle)
                wait_set.add_guard_condition(self._wake.handle)
                wait_set.wait(200_000_000)  # ns; the guard condition wakes it for close()
                if time.monotonic() - done < self.BURST:  # a flood: let it gather, one wake-up (and GIL
                    time.sleep(self._gather)                 # hand-over) for the whole batch
                while not self._stop:
                    with sub.handle:
                        got = sub.handle.take_message(sub.msg_type, True)
                    if got is None:
                        break
                    self.taken += 1
                    self._handle(got[0])
                done = time.monotonic()
        except BaseException as exc:  # reported by the owner (diagnostics), never silent
            self.error = exc
            print(f"error: the {self.topic} reader stopped: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)

    def publisher_names(self) -> list[str]:
        """The nodes that publish the topic now (graph introspection: rclpy gives no publisher per
        message); empty once closed."""
        if self._node is None:
            return []
        return sorted(f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                      for i in self._node.get_publishers_info_by_topic(self.topic))

    def stop(self) -> None:
        """Stop and join the thread (idempotent); the subscription stays until ``close``."""
        if self._thread is not None:
            self._stop = True
            self._wake.trigger()
            self._thread.join(timeout=5.0)
            self._thread = None

    def close(self) -> None:
        """``stop``, then destroy the reader's node (idempotent)."""
        self.stop()
        if self._node is not None:
            self._node.destroy_node()
            self._node = None


# node -> the task its DiagnosticStatus reports on: the status is named "<node>: <task>" (status_name).
# The one place the names are made; config/diagnostic_aggregator.yaml, pwm_output's
# engage.controller_status, optcar_core.eval.sim_report.CONTROLLER_STATUS and the Foxglove layout
# name them too (tests/ros/test_diagnostics.py checks them against this table).
STATUS_TASKS: Mapping[str, str] = MappingProxyType({
    "odom_ingest": "odometry",
    "history_buffer": "history",
    "mppi_controller": "control loop",
    "pwm_output": "output",
    "teleop": "joystick",
    "mock_vehicle": "simulation",
})
HARDWARE_ID_ENV = "OPTCAR_HARDWARE_ID"


def status_name(node_name: str, task: str | None = None) -> str:
    """The DiagnosticStatus name of an OptCar node, diagnostic_updater's ``<node>: <task>``, e.g.
    ``mppi_controller: control loop``. ``task`` defaults to the node's entry in ``STATUS_TASKS``;
    a node without one must give it (ValueError otherwise)."""
    if task is None:
        try:
            task = STATUS_TASKS[node_name]
        except KeyError:
            raise ValueError(f"no diagnostics task for node {node_name!r}: add it to common.STATUS_TASKS "
                             "or pass task=") from None
    return f"{node_name}: {task}"


def default_hardware_id() -> str:
    """The ``hardware_id`` of every OptCar status: ``$OPTCAR_HARDWARE_ID`` (set one per car, e.g. the
    car's name) or else the host name, the computer the node runs on. diagnostic_updater's convention
    is one id per device, so that the aggregator and rqt_robot_monitor tell two cars apart."""
    return os.environ.get(HARDWARE_ID_ENV) or socket.gethostname()


class Diagnostics:
    """Publishes one node's DiagnosticStatus on ``/diagnostics``: named ``status_name(node, task)``
    (``<node>: <task>``; ``task`` defaults to the node's entry in ``STATUS_TASKS``), with the car's
    ``default_hardware_id()`` (or the ``hardware_id`` given, for a node whose status is about one device)."""

    def __init__(self, node: Node, *, task: str | None = None, hardware_id: str | None = None):
        self.node = node
        self.name = status_name(node.get_name(), task)
        self.hardware_id = hardware_id if hardware_id is not None else default_hardware_id()
        self._pub = node.create_publisher(DiagnosticArray, "/diagnostics", STACK_QOS)
        self.level = "OK"

    def publish(self, level: str, message: str, values: Mapping[str, object]) -> None:
        from .convert import diagnostics_to_message  # here: importing this module must not load torch

        self.level = level
        stamp = self.node.get_clock().now().to_msg()
        msg = diagnostics_to_message(stamp, self.name, level, message, values)
        for status in msg.status:
            status.hardware_id = self.hardware_id
        self._pub.publish(msg)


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
