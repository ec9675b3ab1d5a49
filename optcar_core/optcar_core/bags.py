"""rosbag2 bags of the stack's topics: read (MCAP or sqlite3) and write (MCAP), without a ROS install.

Every MCAP file is checked first (``mcap_files.scan_mcap``: each chunk decompressed and its CRC
verified). A whole, undamaged bag directory is then read through rosbags (``AnyReader``). A file
that is damaged (a chunk that fails its CRC, a truncated file: a crash or a full disk leaves no
summary and footer), a bare ``.mcap`` file, or a bag directory without ``metadata.yaml`` is read
record by record with the ``mcap`` stream reader instead, skipping what is damaged: each damaged
chunk's messages are lost, the other chunks are read, and a truncated file is read up to the first
unreadable byte. What was lost is in ``Bag.damage`` (``mcap_files.Damage``: which file, which chunk,
which log-time span, how many messages of which topic) and, as one line each, in ``Bag.problems``.
Messages are deserialised with the shared rosbags ROS 2 Jazzy typestore (``typestore()``); the
writer takes its schema text from the same typestore and writes chunk CRCs, so ``ros2 bag``,
Foxglove and mcap-ros2-support read the bags, and damage to them is found.

Names: ``t_ns`` is a message's bag (log) time in integer ns; a *stamp* is a ``header.stamp`` in
seconds (float). No ROS import here.
"""

from __future__ import annotations

import functools
import os
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterator, NamedTuple

import numpy as np

from .mcap_files import Damage, McapScan, rosbag2_writer, scan_mcap
from .state import STATE_DIM

__all__ = [
    "BagError",
    "Damage",
    "read_custom_data",
    "TopicInfo",
    "STACK_TOPICS",
    "Bag",
    "open_bag",
    "is_bag",
    "BagWriter",
    "typestore",
    "OdomArrays",
    "read_odometry",
    "CommandArrays",
    "read_commands",
    "read_pulses",
    "merge_commands",
    "pulses_msg",
    "stamp_seconds",
    "time_msg",
    "odometry_msg",
    "command_msg",
]

_NS = 1_000_000_000

STACK_TOPICS: dict[str, str] = {
    "/odom": "nav_msgs/msg/Odometry",
    "/optcar/state": "nav_msgs/msg/Odometry",
    "/optcar/reset": "std_msgs/msg/String",
    "/optcar/history": "std_msgs/msg/Float32MultiArray",
    "/optcar/history_valid": "std_msgs/msg/Bool",
    "/optcar/cmd": "sensor_msgs/msg/JointState",
    "/optcar/pwm": "sensor_msgs/msg/JointState",
    "/optcar/teleop/cmd": "sensor_msgs/msg/JointState",
    "/pwm_output/engaged": "std_msgs/msg/Bool",
    "/joy": "sensor_msgs/msg/Joy",
    "/optcar/reference": "nav_msgs/msg/Path",
    "/mppi_controller/plan": "nav_msgs/msg/Path",
    "/mppi_controller/rollouts": "visualization_msgs/msg/MarkerArray",
    "/mppi_controller/context": "std_msgs/msg/Float32MultiArray",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    "/clock": "rosgraph_msgs/msg/Clock",
}


class BagError(ValueError):
    """A bag cannot give what was asked; the message names the bag path and the topic or field.

    ``problems``: the lines behind it, when there are several (each naming its bag), for the caller
    to print before the one-line message.
    """

    def __init__(self, message: str, *, problems: tuple[str, ...] | list[str] = ()):
        super().__init__(message)
        self.problems: tuple[str, ...] = tuple(problems)


class TopicInfo(NamedTuple):
    name: str
    msgtype: str
    count: int  # type: ignore[assignment]  # a field named like tuple.count


@functools.lru_cache(maxsize=1)
def typestore():
    """The shared rosbags typestore (``Stores.ROS2_JAZZY``)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def stamp_seconds(stamp) -> float:
    """A ``builtin_interfaces/Time`` in seconds."""
    return (int(stamp.sec) * _NS + int(stamp.nanosec)) / _NS


# --- reading ----------------------------------------------------------------------------------------


class _Source:
    """What a reader backend provides: topics and raw CDR messages of one topic in log-time order."""

    topics: dict[str, TopicInfo]

    def raw(self, topic: str) -> Iterator[tuple[int, bytes]]:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:
        pass


class _RosbagsSource(_Source):
    def __init__(self, path: Path):
        from rosbags.highlevel import AnyReader

        self._path = path
        self._reader = AnyReader([path], default_typestore=typestore())
        self._reader.open()
        counts: dict[str, list] = {}
        for c in self._reader.connections:
            entry = counts.setdefault(c.topic, [c.msgtype, 0])
            entry[1] += int(c.msgcount)
        self.topics = {t: TopicInfo(t, m, n) for t, (m, n) in sorted(counts.items())}

    def raw(self, topic: str) -> Iterator[tuple[int, bytes]]:
        conns = [c for c in self._reader.connections if c.topic == topic]
        try:
            for _, t_ns, data in self._reader.messages(connections=conns):
                yield int(t_ns), data
        except Exception as exc:  # noqa: BLE001 - rosbags' errors are of several kinds; the files were checked
            raise BagError(f"bag {self._path}: topic {topic}: rosbags cannot read it "
                           f"({type(exc).__name__}: {exc})") from None

    def close(self) -> None:
        self._reader.close()


class _McapScanSource(_Source):
    """The readable messages of one or more MCAP files, walked record by record around the damage.

    One decoding pass at construction gives the topics, types and counts (and the damage); ``raw``
    walks the files again for one topic, so memory holds one topic's messages at a time.
    """

    def __init__(self, files: list[Path]):
        self._files = files
        self.scans: list[McapScan] = [scan_mcap(f, decode=True) for f in files]
        types: dict[str, str] = {}
        counts: dict[str, int] = defaultdict(int)
        for scan in self.scans:
            for topic, msgtype in scan.topics.items():
                types.setdefault(topic, msgtype)
            for topic, n in scan.counts.items():
                counts[topic] += n
        self.topics = {t: TopicInfo(t, types[t], counts.get(t, 0)) for t in sorted(types)}

    def raw(self, topic: str) -> Iterator[tuple[int, bytes]]:
        messages: list[tuple[int, bytes]] = []
        for file in self._files:
            scan_mcap(file, on_message=lambda _, t, data: messages.append((t, data)), topics={topic})
        messages.sort(key=lambda m: m[0])
        yield from messages


class Bag:
    """An open bag: a rosbag2 directory (MCAP or sqlite3) or a single ``.mcap`` file.

    ``topics``: topic -> ``TopicInfo``; ``damage``: what could not be read (``mcap_files.Damage``,
    each naming its file); ``scans``: per MCAP file, what the check found (chunks, chunks without a
    CRC, which cannot be verified, whether the file is whole); ``problems``: everything wrong but
    survivable, one line each, naming the bag (the damage, a missing metadata.yaml, reordered stamps
    found by the readers below, ...). Use as a context manager or call ``close``.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.problems: list[str] = []
        self.damage: list[Damage] = []
        self.scans: list[McapScan] = []
        self._source = self._open()
        self.topics: dict[str, TopicInfo] = self._source.topics
        self.custom_data: dict[str, str] = self._read_custom_data()

    @property
    def intact(self) -> bool:
        """Whether nothing of the bag was lost: no damage, and every MCAP file whole."""
        return not self.damage and all(s.complete for s in self.scans)

    def _open(self) -> _Source:
        path = self.path
        if not path.exists():
            raise BagError(f"bag {path}: no such file or directory")
        if path.is_file():
            if path.suffix != ".mcap":
                raise BagError(f"bag {path}: a single file must be an .mcap file (or give the rosbag2 directory)")
            return self._scan([path])
        mcaps = sorted(path.glob("*.mcap"))
        if (path / "metadata.yaml").is_file():
            checks = [self._check(f) for f in mcaps]
            if all(c.intact for c in checks):
                try:
                    source = _RosbagsSource(path)
                except Exception as exc:  # noqa: BLE001 - rosbags raises several kinds; fall back below
                    if not mcaps:
                        raise BagError(f"bag {path}: cannot be read: {type(exc).__name__}: {exc}") from None
                    self.problems.append(f"bag {path}: rosbags cannot open it ({exc}); reading its MCAP files directly")
                else:
                    self.scans = checks
                    return source
        elif mcaps:
            self.problems.append(f"bag {path}: no metadata.yaml (the recorder did not finish); "
                                 f"reading its MCAP files directly")
        else:
            raise BagError(f"bag {path}: not a rosbag2 directory (no metadata.yaml and no .mcap file)")
        return self._scan(mcaps)

    def _check(self, file: Path) -> McapScan:
        try:
            return scan_mcap(file)
        except OSError as exc:
            raise BagError(f"bag {self.path}: file {file} cannot be read: {exc}") from None

    def _scan(self, files: list[Path]) -> _Source:
        try:
            source = _McapScanSource(files)
        except OSError as exc:
            raise BagError(f"bag {self.path}: cannot be read: {exc}") from None
        self.scans = source.scans
        for scan in source.scans:
            self.damage += scan.damage
        self.problems += [d.describe() for d in self.damage]
        return source

    def _read_custom_data(self) -> dict[str, str]:
        try:
            return read_custom_data(self.path)
        except BagError as exc:
            self.problems.append(f"{exc}; no custom_data")
            return {}

    def close(self) -> None:
        self._source.close()

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Bag({str(self.path)!r}, topics={len(self.topics)}, problems={len(self.problems)})"

    def info(self, topic: str, *, msgtype: str | None = None) -> TopicInfo:
        """The topic's ``TopicInfo``; ``BagError`` if it is missing, empty or of another type than ``msgtype``."""
        info = self.topics.get(topic)
        want = f" ({msgtype})" if msgtype else ""
        if info is None:
            have = ", ".join(self.topics) or "none"
            raise BagError(f"bag {self.path}: topic {topic}{want} is missing (topics: {have})")
        if msgtype is not None and info.msgtype != msgtype:
            raise BagError(f"bag {self.path}: topic {topic} has type {info.msgtype}, expected {msgtype}")
        if info.count == 0:
            raise BagError(f"bag {self.path}: topic {topic}{want} has no messages")
        return info

    def raw(self, topic: str, *, msgtype: str | None = None) -> Iterator[tuple[int, bytes]]:
        """``(t_ns, CDR bytes)`` of ``topic`` in log-time order (checks as ``info``)."""
        self.info(topic, msgtype=msgtype)
        return self._source.raw(topic)

    def messages(self, topic: str, *, msgtype: str | None = None) -> Iterator[tuple[int, Any]]:
        """``(t_ns, deserialised message)`` of ``topic`` in log-time order; ``BagError`` if the topic is
        missing, empty or of another type than ``msgtype``, or no message of it deserialises.

        A message that does not deserialise (damage that no CRC caught) is skipped; once the topic is
        read through, the skipped ones are a ``Damage`` of kind ``messages`` and a problem line.
        """
        info = self.info(topic, msgtype=msgtype)
        deserialize = typestore().deserialize_cdr
        if info.msgtype not in typestore().fielddefs:
            raise BagError(f"bag {self.path}: topic {topic} has type {info.msgtype}, "
                           f"which is not in the ROS 2 Jazzy typestore")
        bad: list[int] = []
        first_error = ""
        good = 0
        for t_ns, data in self._source.raw(topic):
            try:
                msg = deserialize(data, info.msgtype)
            except Exception as exc:  # noqa: BLE001
                bad.append(t_ns)
                first_error = first_error or f"{type(exc).__name__}: {exc}"
                continue
            good += 1
            yield t_ns, msg
        if bad:
            damage = Damage(str(self.path), "messages",
                            f"topic {topic}: {len(bad)} messages do not deserialise as {info.msgtype} "
                            f"(first at t = {bad[0]} ns: {first_error})",
                            start_ns=min(bad), end_ns=max(bad), messages={topic: len(bad)})
            self.damage.append(damage)
            self.problems.append(damage.describe())
            if not good:
                raise BagError(f"bag {self.path}: topic {topic}: no message deserialises as {info.msgtype} "
                               f"({first_error})")


def read_custom_data(path: str | os.PathLike) -> dict[str, str]:
    """rosbag2's ``custom_data`` from a bag's ``metadata.yaml``, without opening its storage ({} for a bare
    .mcap file or none recorded). A metadata.yaml that does not parse is a ``BagError``."""
    meta = Path(path) / "metadata.yaml"
    if not meta.is_file():
        return {}
    import yaml

    try:
        info = (yaml.safe_load(meta.read_text()) or {}).get("rosbag2_bagfile_information", {})
    except yaml.YAMLError as exc:
        raise BagError(f"bag {path}: metadata.yaml does not parse ({exc})") from None
    data = info.get("custom_data") or {}
    return {str(k): str(v) for k, v in data.items()} if isinstance(data, dict) else {}


def is_bag(path: str | os.PathLike) -> bool:
    """Whether ``path`` looks like a bag ``open_bag`` reads: an ``.mcap`` file, or a directory with a
    ``metadata.yaml`` or ``.mcap`` files (an unfinished recording has no metadata.yaml yet)."""
    path = Path(path)
    if path.is_file():
        return path.suffix == ".mcap"
    return path.is_dir() and ((path / "metadata.yaml").is_file() or any(path.glob("*.mcap")))


def open_bag(path: str | os.PathLike) -> Bag:
    """Open a rosbag2 directory or an ``.mcap`` file; ``BagError`` names the path if it cannot be read."""
    return Bag(path)


# --- writing ----------------------------------------------------------------------------------------


class BagWriter:
    """Writes a new rosbag2 MCAP bag directory ``path`` (optionally zstd-compressed chunks, each with its
    CRC: ``mcap_files.rosbag2_writer``).

    ``add(topic, msgtype, t_ns, msg)`` takes typestore message objects (``typestore().types[msgtype]``);
    each topic's first message fixes its type. ``close`` writes the summary and ``metadata.yaml``.
    ``custom_data`` (string keys and values) goes into ``metadata.yaml`` as rosbag2's ``custom_data``;
    ``Bag.custom_data`` reads it back (``optcar collect`` stores ``optcar.terrain`` there).
    """

    def __init__(self, path: str | os.PathLike, *, compression: bool = False,
                 custom_data: dict[str, str] | None = None):
        from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"bag {self.path} exists already; BagWriter writes a new bag")
        self._writer = rosbag2_writer(self.path)
        if compression:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        for key, value in (custom_data or {}).items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise BagError(f"bag {self.path}: custom_data {key!r}: keys and values must be strings")
            self._writer.set_custom_data(key, value)
        self._writer.open()
        self._connections: dict[str, tuple[str, Any]] = {}
        self.counts: dict[str, int] = {}
        self._closed = False

    def add(self, topic: str, msgtype: str, t_ns: int, msg) -> None:
        if self._closed:
            raise BagError(f"bag {self.path}: BagWriter is closed")
        entry = self._connections.get(topic)
        if entry is None:
            if msgtype not in typestore().fielddefs:
                raise BagError(f"bag {self.path}: topic {topic}: type {msgtype} is not in the ROS 2 Jazzy typestore")
            entry = (msgtype, self._writer.add_connection(topic, msgtype, typestore=typestore()))
            self._connections[topic] = entry
            self.counts[topic] = 0
        elif entry[0] != msgtype:
            raise BagError(f"bag {self.path}: topic {topic} has type {entry[0]}, got a {msgtype} message")
        self._writer.write(entry[1], int(t_ns), typestore().serialize_cdr(msg, msgtype))
        self.counts[topic] += 1

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._writer.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- the stack's topics as arrays --------------------------------------------------------------------


class OdomArrays(NamedTuple):
    """``stamps`` (n,) header stamps in s; ``states`` (n, 13) with the twist in the child (body) frame;
    ``frame_ids``, ``child_frame_ids`` (n,) str arrays; ``log_ns`` (n,) int64 bag times. In bag order."""

    stamps: np.ndarray
    states: np.ndarray
    frame_ids: np.ndarray
    child_frame_ids: np.ndarray
    log_ns: np.ndarray


def _count_reordered(bag: Bag, topic: str, stamps: np.ndarray) -> None:
    back = int(np.count_nonzero(np.diff(stamps) <= 0.0)) if stamps.size > 1 else 0
    if back:
        bag.problems.append(f"bag {bag.path}: topic {topic}: {back} of {stamps.size} messages have a header "
                            f"stamp at or before the previous one (reordered or duplicated stamps)")


def read_odometry(bag: Bag, topic: str = "/odom") -> OdomArrays:
    """Every ``nav_msgs/Odometry`` of ``topic`` as arrays (``BagError`` if missing, empty or mistyped)."""
    n = bag.info(topic, msgtype="nav_msgs/msg/Odometry").count
    stamps: np.ndarray = np.empty(n)
    states: np.ndarray = np.empty((n, STATE_DIM))
    log_ns: np.ndarray = np.empty(n, dtype=np.int64)
    frames, children = [], []
    i = 0
    for t_ns, m in bag.messages(topic, msgtype="nav_msgs/msg/Odometry"):
        if i == n:  # a count lower than the messages (not expected, but never overrun)
            stamps, states, log_ns = (np.concatenate([a, np.empty_like(a)]) for a in (stamps, states, log_ns))
            n *= 2
        h, p, tw = m.header, m.pose.pose, m.twist.twist
        pos, q, v, w = p.position, p.orientation, tw.linear, tw.angular
        stamps[i] = (h.stamp.sec * _NS + h.stamp.nanosec) / _NS
        states[i] = (pos.x, pos.y, pos.z, q.x, q.y, q.z, q.w, v.x, v.y, v.z, w.x, w.y, w.z)
        log_ns[i] = t_ns
        frames.append(h.frame_id)
        children.append(m.child_frame_id)
        i += 1
    stamps, states, log_ns = stamps[:i], states[:i], log_ns[:i]
    _count_reordered(bag, topic, stamps)
    return OdomArrays(stamps, states, np.array(frames, dtype=str), np.array(children, dtype=str), log_ns)


class CommandArrays(NamedTuple):
    """``stamps`` (n,) header stamps in s; ``actions`` (n, 2) ``[v_cmd, steer]``; in bag order."""

    stamps: np.ndarray
    actions: np.ndarray


def read_commands(bag: Bag, topic: str = "/optcar/cmd") -> CommandArrays:
    """Every ``/optcar/cmd`` JointState (``drive`` velocity, ``steering`` position) as arrays.

    A message without the joints or their values is skipped and counted in ``bag.problems``;
    ``BagError`` if the topic is missing, empty or mistyped, or no message is usable.
    """
    stamps, actions, bad, first_bad = [], [], 0, ""
    for _, m in bag.messages(topic, msgtype="sensor_msgs/msg/JointState"):
        names = list(m.name)
        try:
            i, j = names.index("drive"), names.index("steering")
            a = (float(m.velocity[i]), float(m.position[j]))
        except (ValueError, IndexError):
            bad += 1
            first_bad = first_bad or f"names {names}, {len(m.velocity)} velocities, {len(m.position)} positions"
            continue
        stamps.append((m.header.stamp.sec * _NS + m.header.stamp.nanosec) / _NS)
        actions.append(a)
    if bad:
        bag.problems.append(f"bag {bag.path}: topic {topic}: skipped {bad} JointState messages without joint "
                            f"'drive' (velocity) and 'steering' (position) (first: {first_bad})")
    if not stamps:
        raise BagError(f"bag {bag.path}: topic {topic}: no usable command (JointState 'drive'/'steering')")
    out = CommandArrays(np.array(stamps), np.array(actions, dtype=np.float64).reshape(-1, 2))
    _count_reordered(bag, topic, out.stamps)
    return out


def read_pulses(bag: Bag, topic: str = "/optcar/pwm") -> tuple[np.ndarray, np.ndarray]:
    """``(stamps (n,), pulses (n, 2) [esc_us, servo_us])`` of a pulse JointState topic (joints ``esc`` and
    ``servo``, ``position`` in microseconds), in bag order; malformed messages are skipped and counted in
    ``bag.problems``; ``BagError`` if none is usable."""
    stamps, pulses, bad = [], [], 0
    for _, m in bag.messages(topic, msgtype="sensor_msgs/msg/JointState"):
        names = list(m.name)
        try:
            i, j = names.index("esc"), names.index("servo")
            p = (float(m.position[i]), float(m.position[j]))
        except (ValueError, IndexError):
            bad += 1
            continue
        stamps.append((m.header.stamp.sec * _NS + m.header.stamp.nanosec) / _NS)
        pulses.append(p)
    if bad:
        bag.problems.append(f"bag {bag.path}: topic {topic}: skipped {bad} JointState messages without joints "
                            f"'esc' and 'servo' (position, us)")
    if not stamps:
        raise BagError(f"bag {bag.path}: topic {topic}: no usable pulses (JointState 'esc'/'servo')")
    out_stamps = np.array(stamps)
    _count_reordered(bag, topic, out_stamps)
    return out_stamps, np.array(pulses, dtype=np.float64).reshape(-1, 2)


def merge_commands(autonomy: CommandArrays | None, teleop: CommandArrays | None, *, timeout: float) -> CommandArrays:
    """The commands the output stage's mux let through: teleop wins while its latest command (by stamp)
    is at most ``timeout`` s old, so an autonomy command stamped within ``timeout`` after a teleop one is
    dropped; the rest, merged in stamp order (a stable sort: at equal stamps teleop first)."""
    parts = [c for c in (teleop, autonomy) if c is not None]
    if not parts:
        raise ValueError("merge_commands needs at least one command stream")
    if teleop is not None and autonomy is not None:
        order = np.sort(teleop.stamps)
        i = np.searchsorted(order, autonomy.stamps, side="right") - 1
        covered = (i >= 0) & (autonomy.stamps - order[np.maximum(i, 0)] <= timeout)
        parts = [teleop, CommandArrays(autonomy.stamps[~covered], autonomy.actions[~covered])]
    stamps = np.concatenate([p.stamps for p in parts])
    actions = np.concatenate([p.actions for p in parts])
    keep = np.argsort(stamps, kind="stable")
    return CommandArrays(stamps[keep], actions[keep])


# --- message builders (typestore objects for BagWriter.add) --------------------------------------------


def time_msg(stamp: float):
    """``builtin_interfaces/Time`` of ``stamp`` s (rounded to the ns)."""
    sec, nsec = divmod(int(round(stamp * _NS)), _NS)
    return typestore().types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def odometry_msg(stamp: float, state, *, frame_id: str = "odom", child_frame_id: str = "base_link"):
    """``nav_msgs/Odometry`` of a 13-D state (twist in the body frame), zero covariances."""
    T = typestore().types
    s = [float(v) for v in state]
    vec = T["geometry_msgs/msg/Vector3"]
    return T["nav_msgs/msg/Odometry"](
        header=T["std_msgs/msg/Header"](stamp=time_msg(stamp), frame_id=frame_id),
        child_frame_id=child_frame_id,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=s[0], y=s[1], z=s[2]),
                orientation=T["geometry_msgs/msg/Quaternion"](x=s[3], y=s[4], z=s[5], w=s[6])),
            covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=vec(x=s[7], y=s[8], z=s[9]),
                                               angular=vec(x=s[10], y=s[11], z=s[12])),
            covariance=np.zeros(36)))


def command_msg(stamp: float, v_cmd: float, steer: float):
    """The ``/optcar/cmd`` JointState: ``drive`` velocity[0] = v_cmd, ``steering`` position[1] = steer."""
    T = typestore().types
    return T["sensor_msgs/msg/JointState"](
        header=T["std_msgs/msg/Header"](stamp=time_msg(stamp), frame_id=""), name=["drive", "steering"],
        position=np.array([0.0, float(steer)]), velocity=np.array([float(v_cmd), 0.0]), effort=np.zeros(0))


def pulses_msg(stamp: float, esc_us: float, servo_us: float):
    """The ``/optcar/pwm`` JointState: joints ``esc`` and ``servo``, ``position`` in microseconds."""
    T = typestore().types
    return T["sensor_msgs/msg/JointState"](
        header=T["std_msgs/msg/Header"](stamp=time_msg(stamp), frame_id=""), name=["esc", "servo"],
        position=np.array([float(esc_us), float(servo_us)]), velocity=np.zeros(0), effort=np.zeros(0))
