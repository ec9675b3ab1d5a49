"""rosbag2 MCAP recording over DDS, without rosbag2: rclpy raw subscriptions into a rosbags Writer.

A raw subscription hands over the CDR bytes exactly as they came off the wire, which is what rosbag2
stores, so messages are written without a deserialise/serialise round trip. Each topic becomes one
bag connection whose message definition and type hash come from the rosbags ROS 2 Jazzy typestore,
so ``ros2 bag`` and Foxglove read the bag. A message's bag timestamp is the node clock's ``now()``
in ns at receipt (simulated time under ``use_sim_time``).

QoS: every subscription is keep-last 100. It is reliable unless some publisher of the topic only
offers best effort (a reliable reader never matches a best-effort writer, e.g. sensor-data
odometry), and transient-local only if every publisher is (late-joiner latching), as rosbag2 does.
"""

from __future__ import annotations

import importlib
import signal
import sys
import threading
from collections.abc import Iterable
from functools import partial
from pathlib import Path

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.typesys import Stores, get_typestore

__all__ = ["BagRecorder", "DEPTH", "POLL_PERIOD", "main"]

DEPTH = 100  # keep-last depth of every recording subscription
POLL_PERIOD = 1.0  # s, steady (wall) clock: topic discovery runs even while sim time stands still
_NS = 1_000_000_000
_ROSOUT = "/rosout"


def _message_class(msgtype: str):
    """The rclpy message class of ``"pkg/msg/Name"``."""
    pkg, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def _is_hidden(topic: str) -> bool:
    return any(part.startswith("_") for part in topic.split("/"))


def _qos_time(duration) -> QosTime:
    sec, nsec = divmod(int(duration.nanoseconds), _NS)
    return QosTime(sec, nsec)


def _offered_qos(profile) -> Qos:
    """rclpy's view of a publisher's QoS as the rosbags record for ``offered_qos_profiles``."""
    return Qos(
        history=QosHistory(int(profile.history)),
        depth=int(profile.depth),
        reliability=QosReliability(int(profile.reliability)),
        durability=QosDurability(int(profile.durability)),
        deadline=_qos_time(profile.deadline),
        lifespan=_qos_time(profile.lifespan),
        liveliness=QosLiveliness(int(profile.liveliness)),
        liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def _reader_qos(offered: Iterable) -> QoSProfile:
    offered = list(offered)
    best_effort = any(p.reliability == ReliabilityPolicy.BEST_EFFORT for p in offered)
    latched = bool(offered) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=DEPTH,
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


class BagRecorder:
    """Records topics seen by ``node`` into a new rosbag2 MCAP bag at the directory ``out_dir``.

    ``topics=None`` records every topic that has a publisher, except hidden ones and those ``node``
    publishes itself (so also ``/rosout`` and ``/parameter_events``); a list records those topics
    (resolved against the node's namespace) once each has a publisher. Topics are looked up at
    construction and then every ``POLL_PERIOD`` s. ``compression=True`` zstd-compresses the MCAP
    chunks. Call ``close()`` to finish the bag; callbacks may come from any executor thread.
    """

    def __init__(self, node: Node, out_dir: Path, *, topics: list[str] | None = None,
                 compression: bool = False) -> None:
        self.path = Path(out_dir)
        if self.path.exists():
            raise FileExistsError(f"bag directory {self.path} exists already; BagRecorder writes a new bag")
        self._node = node
        self._wanted = None if topics is None else {node.resolve_topic_name(t) for t in topics}
        self._typestore = get_typestore(Stores.ROS2_JAZZY)
        self._writer = Writer(self.path, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP)
        if compression:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.open()
        self._lock = threading.Lock()
        self._closed = False
        self._clock = node.get_clock()
        self._types: dict[str, str] = {}
        self._connections: dict[str, object] = {}
        self._subscriptions: dict[str, object] = {}
        self._counts: dict[str, int] = {}
        self._skipped: set[str] = set()
        self._timer = node.create_timer(POLL_PERIOD, self.poll, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.poll()

    # ------------------------------------------------------------------ state

    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far, per topic (a copy)."""
        with self._lock:
            return dict(self._counts)

    @property
    def topics(self) -> dict[str, str]:
        """The recorded topics and their types, e.g. ``{"/odom": "nav_msgs/msg/Odometry"}``."""
        return dict(self._types)

    @property
    def missing(self) -> list[str]:
        """Requested topics that have no publisher yet (empty when recording all topics)."""
        if self._wanted is None:
            return []
        return sorted(self._wanted - set(self._types) - self._skipped)

    @property
    def closed(self) -> bool:
        return self._closed

    # -------------------------------------------------------------- discovery

    def poll(self) -> None:
        """Subscribe to the topics that appeared since the last poll."""
        if self._closed:
            return
        node = self._node
        own: set[str] = set()
        if self._wanted is None:
            # The local list is complete at once (the graph learns of our own publishers by discovery,
            # so it may lag); /rosout's publisher lives in rcl, outside rclpy's list.
            own = {p.topic_name for p in node.publishers} | {_ROSOUT} | {
                name for name, _ in node.get_publisher_names_and_types_by_node(node.get_name(), node.get_namespace())}
        for name, types in node.get_topic_names_and_types():
            if name in self._types or name in self._skipped:
                continue
            if self._wanted is not None:
                if name not in self._wanted:
                    continue
            elif name in own or _is_hidden(name):
                continue
            publishers = node.get_publishers_info_by_topic(name)
            if publishers:
                self._subscribe(name, types, [p.qos_profile for p in publishers])

    def _skip(self, topic: str, why: str) -> None:
        self._skipped.add(topic)
        self._node.get_logger().warning(f"bag {self.path}: not recording {topic}: {why}")

    def _subscribe(self, topic: str, types: list[str], offered: list) -> None:
        msgtype = types[0]
        if len(types) > 1:
            self._node.get_logger().warning(f"bag {self.path}: {topic} has several types {types}; recording {msgtype}")
        if msgtype not in self._typestore.fielddefs:
            self._skip(topic, f"type {msgtype} is not in the rosbags ROS 2 Jazzy typestore")
            return
        try:
            cls = _message_class(msgtype)
        except (ImportError, AttributeError, ValueError) as exc:
            self._skip(topic, f"no Python message class for {msgtype} ({exc})")
            return
        with self._lock:
            if self._closed:
                return
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=self._typestore,
                offered_qos_profiles=[_offered_qos(p) for p in offered])
            self._counts[topic] = 0
        self._types[topic] = msgtype
        self._subscriptions[topic] = self._node.create_subscription(
            cls, topic, partial(self._on_message, topic), _reader_qos(offered), raw=True)
        self._node.get_logger().info(f"bag {self.path}: recording {topic} [{msgtype}]")

    def _on_message(self, topic: str, data: bytes) -> None:
        stamp = self._clock.now().nanoseconds
        with self._lock:
            if self._closed:
                return
            self._writer.write(self._connections[topic], stamp, data)
            self._counts[topic] += 1

    # ------------------------------------------------------------------ close

    def close(self) -> None:
        """Stop recording and finish the bag (summary, index, metadata.yaml). Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True  # from here on callbacks write nothing
        node = self._node
        # The node may already be destroyed, which destroyed these with it; the bag must still close.
        for entity, destroy in [(self._timer, node.destroy_timer)] + [
                (s, node.destroy_subscription) for s in self._subscriptions.values()]:
            try:
                destroy(entity)
            except Exception:  # noqa: BLE001
                pass
        with self._lock:
            self._writer.close()

    def __enter__(self) -> BagRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------------------- node


def _parameter(node: Node, name: str):
    try:
        return node.get_parameter(name).value
    except ParameterUninitializedException:
        return None


def main(args: list[str] | None = None) -> int:
    """The ``bag_recorder`` node: records until SIGINT or SIGTERM, then closes the bag cleanly.

    Parameters: ``output_dir`` (string, required: the new bag directory) and ``topics``
    (string array; empty or unset records all topics).
    """
    context = rclpy.Context()
    # Own handlers rather than rclpy's: either signal only ends the spin loop, so the bag is
    # closed by the code below and not by an exception at an arbitrary point.
    rclpy.init(args=args, context=context, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = recorder = None
    try:
        node = rclpy.create_node("bag_recorder", context=context)
        node.declare_parameter("output_dir", Parameter.Type.STRING)
        node.declare_parameter("topics", Parameter.Type.STRING_ARRAY)
        output_dir = _parameter(node, "output_dir")
        if not output_dir:
            node.get_logger().fatal("bag_recorder: parameter 'output_dir' (string) is required")
            return 2
        topics = list(_parameter(node, "topics") or []) or None
        try:
            recorder = BagRecorder(node, Path(output_dir), topics=topics)
        except FileExistsError as exc:
            node.get_logger().fatal(str(exc))
            return 2
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        while not stop.is_set() and context.ok():
            executor.spin_once(timeout_sec=0.1)
        executor.shutdown()
        return 0
    finally:
        if recorder is not None:
            recorder.close()
            counts = recorder.counts
            print(f"bag_recorder: wrote {sum(counts.values())} messages on {len(counts)} topics to {recorder.path}",
                  file=sys.stderr)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
        for sig, handler in previous.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
