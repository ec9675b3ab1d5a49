"""Helpers of the in-process node tests: stamps, a node's endpoints by topic, collecting messages."""

import time

from builtin_interfaces.msg import Time

from optcar_ros import convert as cv
from optcar_ros.common import STACK_QOS

NS = 1_000_000_000
DT_NS = 20_000_000  # dt = 0.02 s


def stamp_ns(stamp) -> int:
    return stamp.sec * NS + stamp.nanosec


def ns_time(ns: int) -> Time:
    return Time(sec=ns // NS, nanosec=ns % NS)


def subscription(node, topic):
    """The node's subscription of ``topic``, also one read by its own thread (``node.reader``)."""
    subs = [s for s in node.subscriptions if s.topic_name == topic]
    reader = getattr(node, "reader", None)
    if reader is not None and reader.subscription.topic_name == topic:
        subs.append(reader.subscription)
    (sub,) = subs
    return sub


def publisher(node, topic):
    (pub,) = [p for p in node.publishers if p.topic_name == topic]
    return pub


class _Collected(list):
    sub = None


def collect(helper, msg_type, topic, qos=STACK_QOS):
    """A list that fills with ``(time.monotonic(), msg)`` as messages arrive; ``.sub`` is the subscription."""
    got = _Collected()
    got.sub = helper.create_subscription(msg_type, topic, lambda m: got.append((time.monotonic(), m)), qos)
    return got


def diagnostics_of(got, name):
    return [e for _, m in got for e in cv.message_to_diagnostics(m) if e.name == name]
