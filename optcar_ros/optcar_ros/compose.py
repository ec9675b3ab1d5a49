"""Several stack nodes in one process with one executor: ``optcar_compose [--nodes a,b,...] [--apart a,...] --ros-args ...``.

By default this is the car's layout, which the simulation runs too: odom_ingest, history_buffer and
mppi_controller composed in this process, and pwm_output (``--apart``) in a process of its own, a
child of this one started with the same ``--ros-args``. So the output stage's watchdog keeps running
whatever happens to the controller, and its failsafe (``optcar_ros.failsafe``) covers the output
process's own death. This process supervises the child: its end is logged with its status (the
failsafe has written neutral by then, and the controller reports ERROR once the heartbeat on
``/optcar/output`` stops), and it makes this process's exit status 1. A child is asked to stop (SIGINT,
then SIGTERM, then SIGKILL) when this process stops, and gets SIGTERM from the kernel if this process
is killed. ``teleop`` (the joystick node) is in the table but not in the default ``--nodes``: the car's
launchers start it on their own, and the simulation runs without it. ``--apart ''`` composes every
node in one process; a node runs apart only when others are composed beside it. ``launch_scripts/vehicle.sh`` and ``vehicle_launch.py`` start pwm_output as a
separate process themselves.

The executor is single-threaded. rclpy's multi-threaded executor keeps its waiting thread busy while
a callback runs, and under the GIL that slowed each MPPI step several times over.
"""  # noqa: E501 - the docstring's first line is the --help description, kept on one line

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from collections.abc import Sequence

from .common import params_files_ok, run_nodes
from .history_buffer import HistoryBufferNode
from .mppi_controller import MppiControllerNode
from .odom_ingest import OdomIngestNode
from .pwm_output import PwmOutputNode
from .teleop import TeleopNode

__all__ = ["NODES", "DEFAULT_NODES", "APART", "Apart", "main"]

NODES = {"odom_ingest": OdomIngestNode, "history_buffer": HistoryBufferNode,
         "mppi_controller": MppiControllerNode, "pwm_output": PwmOutputNode, "teleop": TeleopNode}
# what runs without --nodes: the autonomous stack (the simulation's too); teleop joins with --nodes
DEFAULT_NODES = ("odom_ingest", "history_buffer", "mppi_controller", "pwm_output")
APART = ("pwm_output",)  # the default: the process that holds the hardware is a process of its own


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the parent dies (Linux ``PR_SET_PDEATHSIG``)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Apart:
    """The nodes that run as child processes, and their supervision."""

    def __init__(self, names: Sequence[str], ros_args: Sequence[str]):
        self.children: dict[str, subprocess.Popen] = {}
        self.ended: dict[str, int] = {}
        self.stopping = False
        for name in names:
            self.children[name] = subprocess.Popen([sys.executable, "-m", f"optcar_ros.{name}", *ros_args],
                                                   stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent)
            print(f"optcar_compose: {name} runs apart as pid {self.children[name].pid}", file=sys.stderr, flush=True)

    def poll(self) -> int | None:
        """Log each child's end once, with its status; 2 when one refused its configuration (status 2),
        so that this process fails fast too."""
        refused = None
        for name, child in self.children.items():
            if name in self.ended or child.poll() is None:
                continue
            self.ended[name] = child.returncode
            if child.returncode == 2 and not self.stopping:
                print(f"optcar_compose: {name} (pid {child.pid}) refused its configuration (status 2): stopping",
                      file=sys.stderr, flush=True)
                refused = 2
            elif not self.stopping:
                how = f"signal {signal.Signals(-child.returncode).name}" if child.returncode < 0 \
                    else f"status {child.returncode}"
                print(f"optcar_compose: error: {name} (pid {child.pid}) ended with {how}; its failsafe writes "
                      f"neutral, and the composed nodes go on without it", file=sys.stderr, flush=True)
        return refused

    def stop(self) -> int:
        """Stop the children that still run; the worst status: 2 if one refused its configuration, 1 if
        one ended on its own otherwise (or would not stop), else 0."""
        self.poll()
        failed = max((2 if code == 2 else 1 if code != 0 else 0 for code in self.ended.values()), default=0)
        self.stopping = True
        for sig, wait_s in ((signal.SIGINT, 5.0), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            running = [c for n, c in self.children.items() if n not in self.ended and c.poll() is None]
            if not running:
                break
            for child in running:
                child.send_signal(sig)
            deadline = time.monotonic() + wait_s
            for child in running:
                try:
                    child.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    failed = max(failed, 1)
        self.poll()
        return failed


def main(args: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if args is None else args)
    split = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    parser = argparse.ArgumentParser(prog="optcar_compose", description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", default=",".join(DEFAULT_NODES),
                        help=f"comma-separated, from {', '.join(NODES)} (default: {', '.join(DEFAULT_NODES)})")
    parser.add_argument("--apart", default=",".join(APART),
                        help="of those, the ones that run as child processes (default: pwm_output; '' for none)")
    own = parser.parse_args(argv[:split])
    names = [n.strip() for n in own.nodes.split(",") if n.strip()]
    unknown = [n for n in names if n not in NODES]
    if unknown or not names:
        parser.error(f"unknown node(s) {', '.join(unknown) or '(none given)'}; choose from {', '.join(NODES)}")
    apart_names = [n.strip() for n in own.apart.split(",") if n.strip()]
    unknown = [n for n in apart_names if n not in NODES]
    if unknown:
        parser.error(f"unknown node(s) in --apart: {', '.join(unknown)}; choose from {', '.join(NODES)}")
    apart_names = [n for n in names if n in apart_names]
    composed = [n for n in names if n not in apart_names]
    if not composed:  # nothing to keep apart from
        composed, apart_names = apart_names, []
    if not params_files_ok(argv[split:]):  # before any child starts
        return 2
    apart = Apart(apart_names, argv[split:])
    status = 0
    try:
        status = run_nodes([NODES[n] for n in composed], ["optcar_compose", *argv[split:]], on_spin=apart.poll)
    finally:
        status = max(status, apart.stop())  # a child's 2 is this process's 2
    return status


if __name__ == "__main__":
    raise SystemExit(main())
