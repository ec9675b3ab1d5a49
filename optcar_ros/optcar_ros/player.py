"""bag_player: republishes a rosbag2 bag (MCAP or sqlite3, read with rosbags) with its original timing.

Messages go out as the raw CDR bytes stored in the bag (``Publisher.publish(bytes)``), so there is no
deserialise/serialise round trip. Let ``t_k`` be the log time of message k (ns), ``T0`` the bag's
first log time plus ``start_offset``, ``W0`` the steady-clock time playback started and ``r`` the
``rate`` factor; message k is published at steady time ``W0 + (t_k - T0) / r`` (messages before
``T0`` are skipped). ``/clock`` (``clock: true``) carries the bag time ``T0 + (now - W0) * r``, at
``clock_rate_hz`` between messages and just before each message (set to its log time), so nodes
on ``use_sim_time`` see the bag's time; it never runs past the next message's log time. The bag's
own ``/clock``, ``/rosout`` and ``/parameter_events`` are never republished.

Lockstep (``lockstep_topic``, e.g. ``/optcar/cmd``): offline evaluation must not depend on how fast
the CPU is. After each played message that has a header, the player waits until a message on
``lockstep_topic`` (of type ``lockstep_type``, with a header) arrives stamped at or after it: the
stack's answer to that state. Only then does the next message go out, but never before its time at
``rate`` (which becomes a speed limit), and ``/clock`` holds at the played message's log time
meanwhile. A state the stack does not answer (one it refuses, such as faulty odometry) releases the
player after ``lockstep_timeout`` wall seconds; these waits are counted and reported. Answers are
matched by stamp, so a loop starts over with none.

Playback starts once every topic in ``wait_for`` has a subscriber, plus ``start_delay`` s for the
matching to complete. At the end the node is ``finished`` (the process exits 0) unless ``loop``,
which starts over (the clock jumps back to ``T0``).

Parameters: ``bag`` (path, required), ``rate`` (> 0), ``start_offset`` (s), ``loop``, ``topics``
(empty: all), ``clock``, ``clock_rate_hz``, ``wait_for`` (topics), ``start_delay`` (s, wall),
``lockstep_topic`` (empty: off), ``lockstep_type``, ``lockstep_timeout`` (s, wall).
"""

from __future__ import annotations

import time
from pathlib import Path

from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from rosgraph_msgs.msg import Clock as ClockMsg

from .common import run_nodes
from .params import ParameterError, check_unknown, declare_values
from .recorder import message_class

__all__ = ["BagPlayerNode", "LATCHED_TOPICS", "LINGER", "NEVER_REPLAYED", "TICK", "main"]

NEVER_REPLAYED = ("/clock", "/rosout", "/parameter_events")
TICK = 0.002  # s, steady timer period: the timing resolution of playback
LINGER = 0.5  # s, wall: after the last message, before the node reports finished
_NS = 1_000_000_000
_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                  durability=DurabilityPolicy.VOLATILE)
# A topic whose recorded publishers were all latched (transient-local: /optcar/reference, the controller's
# ~/reference) is played latched too: a transient-local subscriber would not match a volatile player.
# Depth 1, as its publishers: a late subscriber gets the newest message, not the history.
_LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Played latched even from a bag that recorded no QoS (the controller subscribes it transient-local).
LATCHED_TOPICS = ("/optcar/reference",)


def _latched(connections, topic: str) -> bool:
    """True when ``topic`` was recorded from transient-local publishers only (or is in ``LATCHED_TOPICS``)."""
    if topic in LATCHED_TOPICS:
        return True
    offered = [q for c in connections if c.topic == topic
               for q in (getattr(getattr(c, "ext", None), "offered_qos_profiles", None) or [])]
    def durability(q) -> int:  # a rosbags QosDurability (an Enum) or a plain number
        d = getattr(q, "durability", 0)
        return int(getattr(d, "value", d))

    return bool(offered) and all(durability(q) == int(DurabilityPolicy.TRANSIENT_LOCAL) for q in offered)


def _stamp_ns(stamp) -> int:
    return stamp.sec * _NS + stamp.nanosec


def _clock_message(t_ns: int) -> ClockMsg:
    msg = ClockMsg()
    msg.clock.sec, msg.clock.nanosec = divmod(int(t_ns), _NS)
    return msg


class BagPlayerNode(Node):
    def __init__(self, **kwargs):
        super().__init__("bag_player", **kwargs)
        declare_values(self, {
            "bag": ("", "rosbag2 directory (or .mcap file) to play"),
            "rate": (1.0, "playback speed factor (2: twice as fast)"),
            "start_offset": (0.0, "[s] skip this much of the bag's beginning"),
            "loop": (False, "start over at the end instead of finishing"),
            "clock": (True, "publish /clock with the bag's log time"),
            "clock_rate_hz": (100.0, "/clock rate between messages"),
            "start_delay": (0.5, "[s, wall] after the wait_for topics have subscribers, before playing"),
            "lockstep_topic": ("", "after each played message, wait for an answer stamped with it here (empty: off)"),
            "lockstep_type": ("sensor_msgs/msg/JointState", "message type of lockstep_topic (it must have a header)"),
            "lockstep_timeout": (1.0, "[s, wall] play on after this long without an answer"),
        }, ranges={"rate": (1e-3, 1e3), "start_offset": (0.0, 1e9), "clock_rate_hz": (0.1, 1000.0),
                   "start_delay": (0.0, 600.0), "lockstep_timeout": (0.01, 600.0)})
        self.declare_parameter("topics", Parameter.Type.STRING_ARRAY)
        self.declare_parameter("wait_for", Parameter.Type.STRING_ARRAY)
        check_unknown(self)
        get = lambda name: self.get_parameter(name).value  # noqa: E731
        bag = get("bag")
        if not bag:
            raise ParameterError("node 'bag_player': parameter 'bag' (path of the bag to play) is required")
        self.bag = Path(bag)
        if not self.bag.exists():
            raise ParameterError(f"node 'bag_player': bag {self.bag} does not exist")
        self.rate, self.loop = get("rate"), get("loop")
        self.clock_period_ns = int(_NS / get("clock_rate_hz"))
        self.start_delay = get("start_delay")
        wanted = [self.resolve_topic_name(t) for t in (self._strings("topics") or [])]
        self.wait_for = [self.resolve_topic_name(t) for t in (self._strings("wait_for") or [])]

        self.reader = AnyReader([self.bag], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        try:
            self.reader.open()
        except Exception as exc:  # rosbags raises its own errors for unreadable bags
            raise ValueError(f"bag {self.bag}: cannot open: {exc}") from exc
        in_bag = {c.topic: c.msgtype for c in self.reader.connections}
        missing = [t for t in wanted if t not in in_bag]
        if missing:
            self.reader.close()
            raise ValueError(f"bag {self.bag}: no topic {', '.join(missing)} (it has {', '.join(sorted(in_bag))})")
        selected = [t for t in (wanted or sorted(in_bag)) if t not in NEVER_REPLAYED]
        self.connections = [c for c in self.reader.connections if c.topic in selected]
        self.publishers_by_topic = {}
        for topic in selected:
            try:
                cls = message_class(in_bag[topic])
            except (ImportError, AttributeError, ValueError) as exc:
                self.get_logger().warning(f"bag {self.bag}: not playing {topic}: no message class for "
                                          f"{in_bag[topic]} ({exc})")
                continue
            qos = _LATCHED_QOS if _latched(self.reader.connections, topic) else _QOS
            self.publishers_by_topic[topic] = self.create_publisher(cls, topic, qos)
        self.connections = [c for c in self.connections if c.topic in self.publishers_by_topic]
        self.clock_pub = self.create_publisher(ClockMsg, "/clock", _QOS) if get("clock") else None
        self.lockstep_timeout = get("lockstep_timeout")
        self.lockstep_waits = 0  # played messages the stack did not answer within lockstep_timeout
        self._answered_ns = -1  # newest stamp answered on lockstep_topic
        self._awaiting = None  # (stamp ns, steady ns) of the played message the stack has yet to answer
        self.lockstep = bool(get("lockstep_topic"))
        if self.lockstep:
            self._subscribe_answers(self.resolve_topic_name(get("lockstep_topic")), get("lockstep_type"))
        start = self.reader.start_time if self.reader.message_count else 0  # an empty bag has no start
        self.t0 = start + int(get("start_offset") * _NS)
        self.counts = {t: 0 for t in self.publishers_by_topic}
        self.loops = 0
        self.finished = False  # run_nodes ends the process once this is set
        self._done_at = None  # steady ns at which the last message went out
        self.exit_status = 0
        self._pending = None  # (t_ns, connection, bytes) of the next message
        self._messages = None
        self._wall0 = None  # steady ns at which bag time t0 plays
        self._ready_at = None
        self._last_clock = None  # (bag ns, steady ns) of the last /clock
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.timer = self.create_timer(TICK, self.tick, clock=self._steady)
        self.get_logger().info(f"bag {self.bag}: playing {', '.join(self.publishers_by_topic) or 'nothing'} "
                               f"at rate {self.rate}" + (" with /clock" if self.clock_pub else ""))

    def _subscribe_answers(self, topic: str, msgtype: str) -> None:
        try:
            cls = message_class(msgtype)
        except (ImportError, AttributeError, ValueError) as exc:
            self.reader.close()
            raise ParameterError(f"node 'bag_player': parameter 'lockstep_type': no message class "
                                 f"{msgtype!r} ({exc})") from None
        if "header" not in cls.get_fields_and_field_types():
            self.reader.close()
            raise ParameterError(f"node 'bag_player': parameter 'lockstep_type': {msgtype} has no header "
                                 f"to match answers by stamp")
        self.create_subscription(cls, topic, self._on_answer, _QOS)
        self.lockstep_topic = topic

    def _on_answer(self, msg) -> None:
        self._answered_ns = max(self._answered_ns, _stamp_ns(msg.header.stamp))

    def _header_stamp_ns(self, connection, raw) -> int | None:
        """The header stamp (ns) of a played message, None if its type has no header."""
        msg = self.reader.deserialize(raw, connection.msgtype)
        header = getattr(msg, "header", None)
        return None if header is None else _stamp_ns(header.stamp)

    def _waiting(self, now_ns: int) -> bool:
        """Lockstep: whether the last played message still waits for the stack's answer."""
        if self._awaiting is None:
            return False
        stamp, since = self._awaiting
        if self._answered_ns >= stamp:
            self._awaiting = None
            return False
        if now_ns - since < self.lockstep_timeout * _NS:
            return True
        self.lockstep_waits += 1
        self.get_logger().warning(f"no answer on {self.lockstep_topic} within {self.lockstep_timeout} s; "
                                  f"playing on ({self.lockstep_waits} so far)", throttle_duration_sec=5.0)
        self._awaiting = None
        return False

    def _strings(self, name: str) -> list[str]:
        try:
            value = self.get_parameter(name).value
        except ParameterUninitializedException:
            return []
        return list(value) if value else []

    # ------------------------------------------------------------------ playback

    def _restart(self, now_ns: int) -> None:
        self._messages = self.reader.messages(connections=self.connections, start=self.t0)
        self._pending = self._next()
        self._wall0 = now_ns
        self._last_clock = None
        self._answered_ns, self._awaiting = -1, None

    def _next(self):
        for connection, t_ns, raw in self._messages:
            return t_ns, connection, raw
        return None

    def _bag_time(self, now_ns: int) -> int:
        return self.t0 + int((now_ns - self._wall0) * self.rate)

    def _publish_clock(self, t_ns: int, now_ns: int) -> None:
        if self.clock_pub is not None:
            self.clock_pub.publish(_clock_message(t_ns))
            self._last_clock = (t_ns, now_ns)

    def _ready(self, now_ns: int) -> bool:
        if any(self.count_subscribers(t) == 0 for t in self.wait_for):
            self._ready_at = None
            return False
        if self._ready_at is None:
            self._ready_at = now_ns
            if self.wait_for:
                self.get_logger().info(f"subscribers on {', '.join(self.wait_for)}; playing in {self.start_delay} s")
        return now_ns - self._ready_at >= self.start_delay * _NS

    def tick(self) -> None:
        if self.finished:
            return
        now = time.monotonic_ns()
        if self._done_at is not None:  # the last messages are out; let reliable delivery finish
            self.finished = now - self._done_at >= LINGER * _NS
            return
        if self._wall0 is None:
            if not self._ready(now):
                return
            self._restart(now)
            self._publish_clock(self.t0, now)
        if self._waiting(now):
            return
        bag_now = self._bag_time(now)
        while self._pending is not None and self._pending[0] <= bag_now:
            t_ns, connection, raw = self._pending
            if self._last_clock is None or self._last_clock[0] < t_ns:
                self._publish_clock(t_ns, now)
            self.publishers_by_topic[connection.topic].publish(bytes(raw))
            self.counts[connection.topic] += 1
            self._pending = self._next()
            if self.lockstep and (stamp := self._header_stamp_ns(connection, raw)) is not None:
                self._awaiting = (stamp, now)
                return
        if self._pending is None:
            return self._end(now)
        if self._last_clock is None or now - self._last_clock[1] >= self.clock_period_ns:
            self._publish_clock(max(self._last_clock[0] if self._last_clock else self.t0,
                                    min(bag_now, self._pending[0])), now)

    def _end(self, now_ns: int) -> None:
        self.loops += 1
        if self.loop:
            self.get_logger().info(f"bag {self.bag}: end reached, looping")
            self._restart(now_ns)
            self._publish_clock(self.t0, now_ns)
            return
        self._done_at = now_ns
        lockstep = (f"; {self.lockstep_waits} unanswered within {self.lockstep_timeout} s on {self.lockstep_topic}"
                    if self.lockstep else "")
        self.get_logger().info(f"bag {self.bag}: finished, published {sum(self.counts.values())} messages "
                               f"({', '.join(f'{t}: {n}' for t, n in self.counts.items())}){lockstep}")

    def close(self) -> None:
        self.reader.close()


def main(args: list[str] | None = None) -> int:
    return run_nodes([BagPlayerNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
