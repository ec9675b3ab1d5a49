"""Settings of every test run: each pytest-xdist worker gets a ROS domain of its own.

`make test` runs the suite in worker processes (``-n``). Nodes of two workers on one DDS domain would
see each other's topics (two mock vehicles on ``/odom``), so worker ``gwK`` takes the domain ``K``
after the run's own (``ROS_DOMAIN_ID``, which the Makefile picks), wrapping within ROS's 0–101.
Subprocesses started by a test inherit it. A run without workers keeps the domain it was given.
"""

from __future__ import annotations

import os

ROS_DOMAIN_MAX = 101  # the largest domain ID Fast DDS maps to ports on one host


def worker_domain(base: int, worker: str) -> int:
    """The domain of xdist worker ``worker`` ("gw0", "gw1", ...) in a run given the domain ``base``."""
    return (base + int(worker.removeprefix("gw"))) % (ROS_DOMAIN_MAX + 1)


def pytest_configure(config) -> None:
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker and "ROS_DOMAIN_ID" in os.environ:
        os.environ["ROS_DOMAIN_ID"] = str(worker_domain(int(os.environ["ROS_DOMAIN_ID"]), worker))
