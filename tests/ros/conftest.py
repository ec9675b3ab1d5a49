"""Shared fixtures of the in-process ROS tests: a Context of its own and one executor per test."""

import time

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor


class Ros:
    """Nodes on one executor of a context of their own; ``spin_until`` with a wall-clock deadline."""

    def __init__(self, context, executor):
        self.context, self.executor, self.nodes = context, executor, []

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def node(self, cls, **kwargs):
        """A stack node (its class) or a plain helper node (a name)."""
        if isinstance(cls, str):
            return self.add(rclpy.create_node(cls, context=self.context, **kwargs))
        return self.add(cls(context=self.context, **kwargs))

    def spin_until(self, predicate, timeout=10.0, what="the condition"):
        deadline = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {what}"
            self.executor.spin_once(timeout_sec=0.005)

    def spin_for(self, seconds):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.005)

    def wait_matched(self, *endpoints, timeout=10.0):
        """Both ends of every publisher/subscription pair know each other (a best-effort reader that has
        not matched the writer yet would lose the first message)."""
        def matched(e):
            return (e.get_subscription_count() if hasattr(e, "get_subscription_count") else e.get_publisher_count()) > 0
        self.spin_until(lambda: all(matched(e) for e in endpoints), timeout, "DDS matching")


@pytest.fixture
def ros():
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    r = Ros(context, executor)
    try:
        yield r
    finally:
        for node in reversed(r.nodes):
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=context)
