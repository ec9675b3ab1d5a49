"""rosbag2 MCAP recording over DDS, without rosbag2: rclpy raw subscriptions into a rosbags Writer
whose chunks carry their CRC (``optcar_core.mcap_files.rosbag2_writer``), so damage is found on reading.

A raw subscription hands over the CDR bytes exactly as they came off the wire, which is what rosbag2
stores, so messages are written without a deserialise/serialise round trip. Each topic becomes one
bag connection whose message definition and type hash come from the rosbags ROS 2 Jazzy typestore,
so ``ros2 bag`` and Foxglove read the bag. A message's bag timestamp is the node clock's ``now()``
in ns at receipt (simulated time under ``use_sim_time``).

Splitting: with ``split_size_mb`` and/or ``split_seconds`` > 0 the recorder closes the current MCAP
file cleanly once it holds that many MB (10^6 bytes, file plus pending chunk) or spans that many
seconds of bag time, and continues the same bag in a new file, as ``ros2 bag record --max-bag-size``
does: ``<out_dir>/<name>.mcap``, ``<name>_1.mcap``, ... . The bag has one ``metadata.yaml`` that lists
every file with its message count and time range, so ``ros2 bag info`` and ``ros2 bag play`` read the
files as one bag (``optcar_core.mcap_files``: splitting). ``BagRecorder.files`` lists them.

Crash safety: rosbags' MCAP writer only closes a chunk at 1 MiB and keeps it in memory until then. The
recorder closes the pending chunk itself once it holds ``chunk_bytes`` (default 64 KiB) or every
``flush_period`` s of wall time (whichever first), and flushes the file to the OS. So a SIGKILL (or a
power cut after the OS has written) loses at most the last ``flush_period`` s: the file is readable by a
streaming MCAP reader (``mcap.reader.NonSeekingReader``) up to the last complete chunk. SIGINT/SIGTERM
close the bag cleanly (summary, index, metadata.yaml).

QoS: every subscription is keep-last 100. It is reliable unless some publisher of the topic only
offers best effort (a reliable reader never matches a best-effort writer, e.g. sensor-data
odometry), and transient-local only if every publisher is (late-joiner latching), as rosbag2 does.
"""

from __future__ import annotations

import fnmatch
import importlib
import signal
import sys
import threading
from collections.abc import Iterable
from functools import partial
from pathlib import Path

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_typestore

from optcar_core.mcap_files import rosbag2_writer

__all__ = ["BagRecorder", "CHUNK_BYTES", "DEFAULT_EXCLUDE", "DEPTH", "FLUSH_PERIOD", "POLL_PERIOD", "main",
           "message_class"]

DEPTH = 100  # keep-last depth of every recording subscription
POLL_PERIOD = 1.0  # s, steady (wall) clock: topic discovery runs even while sim time stands still
CHUNK_BYTES = 64 * 1024  # uncompressed MCAP chunk size at which the pending chunk goes to disk
FLUSH_PERIOD = 1.0  # s, steady clock: a non-empty pending chunk goes to disk at least this often
# Left out of an all-topics recording unless asked: MPPI's rollout markers (K polylines every step, built
# only while subscribed) would make the controller build them and the bag grow by about 2 MB/s.
DEFAULT_EXCLUDE = ("*/rollouts",)
_NS = 1_000_000_000
_ROSOUT = "/rosout"


def message_class(msgtype: str):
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
    (resolved against the node's namespace) once each has a publisher. ``exclude`` (fnmatch patterns)
    leaves matching topics out of an all-topics recording; by default MPPI's ``~/rollouts`` markers,
    which the controller only builds while someone subscribes (about 2 MB/s of bag). Topics are looked up at
    construction and then every ``POLL_PERIOD`` s. ``compression=True`` zstd-compresses the MCAP
    chunks. ``split_size_mb`` / ``split_seconds`` (0: never) split the bag into several MCAP files
    (see the module docstring); ``chunk_bytes`` and ``flush_period`` bound what a crash can lose.
    Call ``close()`` to finish the bag; callbacks may come from any executor thread.
    """

    def __init__(self, node: Node, out_dir: Path, *, topics: list[str] | None = None,
                 exclude: Iterable[str] = DEFAULT_EXCLUDE, compression: bool = False,
                 split_size_mb: float = 0.0, split_seconds: float = 0.0,
                 chunk_bytes: int = CHUNK_BYTES, flush_period: float = FLUSH_PERIOD) -> None:
        self.path = Path(out_dir)
        if self.path.exists():
            raise FileExistsError(f"bag directory {self.path} exists already; BagRecorder writes a new bag")
        for name, value in (("split_size_mb", split_size_mb), ("split_seconds", split_seconds),
                            ("chunk_bytes", chunk_bytes), ("flush_period", flush_period)):
            if not value >= 0:
                raise ValueError(f"bag {self.path}: {name} must be >= 0, got {value}")
        self._node = node
        self._wanted = None if topics is None else {node.resolve_topic_name(t) for t in topics}
        self._exclude = tuple(p for p in exclude if p)
        self._typestore = get_typestore(Stores.ROS2_JAZZY)
        self._split_bytes = int(split_size_mb * 1e6)
        self._split_ns = int(split_seconds * _NS)
        self._chunk_bytes = int(chunk_bytes)
        self._lock = threading.Lock()
        self._closed = False
        self._clock = node.get_clock()
        self._types: dict[str, str] = {}
        self._offered: dict[str, list] = {}
        self._connections: dict[str, object] = {}
        self._subscriptions: dict[str, Subscription] = {}
        self._counts: dict[str, int] = {}
        self._skipped: set[str] = set()
        self._writer = rosbag2_writer(self.path)
        if compression:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.open()
        self._file_start_ns: int | None = None  # bag time of the current file's first message
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = node.create_timer(POLL_PERIOD, self.poll, clock=steady)
        self._flush_timer = node.create_timer(flush_period, self.flush, clock=steady) if flush_period > 0 else None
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

    @property
    def files(self) -> list[Path]:
        """Every MCAP file of the bag so far, in order (one unless it split)."""
        with self._lock:
            return self._writer.files

    # --------------------------------------------------------- bags, chunks

    def _add_connection(self, topic: str, msgtype: str):
        return self._writer.add_connection(topic, msgtype, typestore=self._typestore,
                                           offered_qos_profiles=[_offered_qos(p) for p in self._offered[topic]])

    def _storage(self):
        """rosbags' MCAP storage writer when it has the chunk internals we rely on, else None."""
        storage = getattr(self._writer, "storage", None)
        if all(hasattr(storage, a) for a in ("chunk", "close_chunk", "bio")):
            return storage
        return None

    def _flush_chunk(self, storage) -> None:
        if storage.chunk.msgs:  # schema/channel records alone do not make a chunk worth writing
            storage.close_chunk()
        storage.bio.flush()

    def _bag_bytes(self, storage) -> int:
        return storage.bio.tell() + storage.chunk.bio.tell() if storage is not None else 0

    def flush(self) -> None:
        """Write the pending chunk (if it holds messages) to the file and flush it to the OS."""
        with self._lock:
            if self._closed:
                return
            storage = self._storage()
            if storage is not None:
                self._flush_chunk(storage)

    def _split(self) -> None:
        """Close the current MCAP file cleanly and continue the bag in the next one (lock held)."""
        file = self._writer.split()
        self._file_start_ns = None
        self._node.get_logger().info(f"bag {self.path}: split, now writing {file.name}")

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
            elif name in own or _is_hidden(name) or any(fnmatch.fnmatchcase(name, p) for p in self._exclude):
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
            cls = message_class(msgtype)
        except (ImportError, AttributeError, ValueError) as exc:
            self._skip(topic, f"no Python message class for {msgtype} ({exc})")
            return
        with self._lock:
            if self._closed:
                return
            self._offered[topic] = offered
            self._connections[topic] = self._add_connection(topic, msgtype)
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
            storage = self._storage()
            if self._file_start_ns is not None and (
                    (self._split_ns and stamp - self._file_start_ns >= self._split_ns)
                    or (self._split_bytes and self._bag_bytes(storage) >= self._split_bytes)):
                self._split()
                storage = self._storage()
            if self._file_start_ns is None:
                self._file_start_ns = stamp
            self._writer.write(self._connections[topic], stamp, data)
            self._counts[topic] += 1
            if storage is not None and storage.chunk.bio.tell() >= self._chunk_bytes:
                self._flush_chunk(storage)

    # ------------------------------------------------------------------ close

    def close(self) -> None:
        """Stop recording and finish the bag (summary, index, metadata.yaml). Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True  # from here on callbacks write nothing
        node = self._node
        # The node may already be destroyed, which destroyed these with it; the bag must still close.
        timers = [t for t in (self._timer, self._flush_timer) if t is not None]
        for entity, destroy in [(t, node.destroy_timer) for t in timers] + [
                (s, node.destroy_subscription) for s in self._subscriptions.values()]:
            try:
                destroy(entity)  # type: ignore[arg-type]  # each entity with its own destroy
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


_NUMERIC = {  # name -> (default, description); ints and doubles both accepted ("-p split_seconds:=5")
    "split_size_mb": (0.0, "split into a new bag after this many MB (10^6 bytes); 0: never"),
    "split_seconds": (0.0, "split into a new bag after this many seconds of bag time; 0: never"),
    "chunk_size_kb": (CHUNK_BYTES / 1024, "MCAP chunk size in KiB: what a crash can lose at most"),
    "flush_seconds": (FLUSH_PERIOD, "[s, wall] the pending chunk goes to disk at least this often; 0: never"),
}


def _numeric(node: Node, name: str) -> float:
    value = node.get_parameter(name).value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
        raise ValueError(f"node 'bag_recorder': parameter '{name}' must be a number >= 0, got {value!r}")
    return float(value)


def main(args: list[str] | None = None) -> int:
    """The ``bag_recorder`` node: records until SIGINT or SIGTERM, then closes the bag cleanly.

    Parameters: ``output_dir`` (string, required: the new bag directory), ``topics`` (string array;
    empty or unset records all topics), ``exclude`` (string array: fnmatch patterns left out of an
    all-topics recording; default ``['*/rollouts']``, ``['']`` records everything), ``compression``
    (bool, zstd chunks), ``split_size_mb``, ``split_seconds``, ``chunk_size_kb`` and
    ``flush_seconds`` (see ``BagRecorder``).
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
        node.declare_parameter("exclude", list(DEFAULT_EXCLUDE), ParameterDescriptor(
            description="fnmatch patterns of topics an all-topics recording leaves out ([''] for none)"))
        node.declare_parameter("compression", False)
        for name, (default, text) in _NUMERIC.items():
            node.declare_parameter(name, default, ParameterDescriptor(description=text, dynamic_typing=True))
        output_dir = _parameter(node, "output_dir")
        if not output_dir:
            node.get_logger().fatal("bag_recorder: parameter 'output_dir' (string) is required")
            return 2
        topics = list(_parameter(node, "topics") or []) or None
        try:
            numbers = {name: _numeric(node, name) for name in _NUMERIC}
            recorder = BagRecorder(node, Path(output_dir), topics=topics,
                                   exclude=list(node.get_parameter("exclude").value),
                                   compression=bool(node.get_parameter("compression").value),
                                   split_size_mb=numbers["split_size_mb"], split_seconds=numbers["split_seconds"],
                                   chunk_bytes=int(numbers["chunk_size_kb"] * 1024),
                                   flush_period=numbers["flush_seconds"])
        except (FileExistsError, ValueError) as exc:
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
            files = recorder.files
            print(f"bag_recorder: wrote {sum(counts.values())} messages on {len(counts)} topics to {recorder.path} "
                  f"({len(files)} file{'s' if len(files) != 1 else ''})", file=sys.stderr)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
        for sig, handler in previous.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
