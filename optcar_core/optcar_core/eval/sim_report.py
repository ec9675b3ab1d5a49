"""The report of a closed-loop ROS run, from its rosbag2 bag (read with optcar_core.bags; no ROS import).

Names used below:

- the *driving part* of a run starts at ``t_0``, the header stamp of the first ``/optcar/cmd`` with
  ``|v_cmd| > 0`` (the command's stamp is the stamp of the state it was planned from), and
  contains the ``/odom`` samples whose header stamp is ``>= t_0``;
- ``tte``: ``metrics.tte`` of the driving part's odometry positions against ``path``; ``vte``:
  ``metrics.vte`` of the planar speed ``hypot(vx, vy)`` (body frame) against ``v_ref``;
- ``duration_s``: the span of the driving part's odometry stamps; ``steps``: every
  ``/optcar/cmd`` message in the bag; ``odom_messages``: every ``/odom`` message;
- ``loop_p50_ms``, ``loop_p99_ms``, ``deadline_misses``: from the last DiagnosticStatus named
  ``mppi_controller: control loop`` on ``/diagnostics`` (its values are strings).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path as FilePath
from typing import Any

import numpy as np

from .. import metrics
from ..reference import ROAD_AMPLITUDE, ReferencePath

__all__ = [
    "ODOM_TOPIC",
    "CMD_TOPIC",
    "DIAGNOSTICS_TOPIC",
    "CONTROLLER_STATUS",
    "ReportError",
    "report_from_bag",
    "main",
]

ODOM_TOPIC = "/odom"
CMD_TOPIC = "/optcar/cmd"
DIAGNOSTICS_TOPIC = "/diagnostics"
# the controller's DiagnosticStatus name: optcar_ros.common.status_name("mppi_controller"), kept here
# as a string (no ROS import); tests/ros/test_diagnostics.py checks that the two agree
CONTROLLER_STATUS = "mppi_controller: control loop"

_TYPES = {
    ODOM_TOPIC: "nav_msgs/msg/Odometry",
    CMD_TOPIC: "sensor_msgs/msg/JointState",
    DIAGNOSTICS_TOPIC: "diagnostic_msgs/msg/DiagnosticArray",
}


class ReportError(ValueError):
    """The bag lacks what the report needs; the message names the bag and the topic or field."""


def _read(bag: FilePath) -> tuple[np.ndarray, np.ndarray, list[tuple[float, float]], dict[str, str] | None]:
    """``(odom stamps (T,), odom xy|vx|vy (T, 4), [(cmd stamp, v_cmd)], last controller values)``."""
    from ..bags import BagError, open_bag, read_commands, read_odometry

    try:
        with open_bag(bag) as source:
            odom = read_odometry(source, ODOM_TOPIC)
            cmds = read_commands(source, CMD_TOPIC)
            controller = None
            for _, msg in source.messages(DIAGNOSTICS_TOPIC, msgtype=_TYPES[DIAGNOSTICS_TOPIC]):
                for status in msg.status:
                    if status.name == CONTROLLER_STATUS:
                        controller = {kv.key: kv.value for kv in status.values}
    except BagError as exc:
        raise ReportError(str(exc)) from None
    xy_v = odom.states[:, [0, 1, 7, 8]]  # px, py, vx, vy
    return odom.stamps, xy_v, list(zip(cmds.stamps.tolist(), cmds.actions[:, 0].tolist())), controller


def _value(values: dict[str, str], key: str, kind: type, bag: FilePath) -> float | int:
    if key not in values:
        raise ReportError(f"bag {bag}: {DIAGNOSTICS_TOPIC} status {CONTROLLER_STATUS!r} has no value {key!r}")
    try:
        return kind(values[key])
    except ValueError:
        raise ReportError(f"bag {bag}: {DIAGNOSTICS_TOPIC} status {CONTROLLER_STATUS!r} value {key!r} = "
                          f"{values[key]!r} is not {'an integer' if kind is int else 'a number'}") from None


def report_from_bag(bag: FilePath, *, path: ReferencePath, v_ref: float,
                    out_dir: FilePath | None = None) -> dict[str, Any]:
    """Tracking and timing figures of a run recorded in ``bag`` (module docstring for the names).

    Returns a JSON-ready dict with ``tte`` (m), ``vte`` (m/s), ``v_ref``, ``steps``, ``loop_p50_ms``,
    ``loop_p99_ms``, ``deadline_misses``, ``odom_messages``, ``driving_samples``, ``drive_start_s``,
    ``duration_s`` and ``bag``; with ``out_dir`` also ``birdseye``, the path of ``birdseye.png``
    (reference and driven trajectory, equal axes). Raises ``ReportError`` naming the bag and topic.
    """
    bag = FilePath(bag)
    if not math.isfinite(v_ref):
        raise ValueError(f"report_from_bag v_ref must be finite, got {v_ref!r}")
    stamps, odom, cmds, controller = _read(bag)
    driving = [t for t, v in sorted(cmds) if abs(v) > 0.0]
    if not driving:
        raise ReportError(f"bag {bag}: no {CMD_TOPIC} message with |drive velocity| > 0 (the car never drove)")
    t0 = driving[0]
    order = np.argsort(stamps, kind="stable")
    stamps, odom = stamps[order], odom[order]
    keep = stamps >= t0
    if not keep.any():
        raise ReportError(f"bag {bag}: no {ODOM_TOPIC} message at or after the first drive command (t = {t0:.9f} s)")
    if controller is None:
        raise ReportError(f"bag {bag}: {DIAGNOSTICS_TOPIC} has no status named {CONTROLLER_STATUS!r}")
    xy, speed = odom[keep, :2], np.hypot(odom[keep, 2], odom[keep, 3])
    report: dict[str, Any] = {
        "bag": str(bag),
        "tte": float(metrics.tte(xy, path)),
        "vte": float(metrics.vte(speed, v_ref)),
        "v_ref": float(v_ref),
        "steps": len(cmds),
        "loop_p50_ms": float(_value(controller, "loop_p50_ms", float, bag)),
        "loop_p99_ms": float(_value(controller, "loop_p99_ms", float, bag)),
        "deadline_misses": int(_value(controller, "deadline_misses", int, bag)),
        "odom_messages": int(stamps.size),
        "driving_samples": int(keep.sum()),
        "drive_start_s": float(t0),
        "duration_s": float(stamps[keep][-1] - stamps[keep][0]),
    }
    if out_dir is not None:
        report["birdseye"] = str(_plot(xy, path, report, FilePath(out_dir) / "birdseye.png"))
    return report


def _plot(xy: np.ndarray, path: ReferencePath, report: dict[str, Any], out: FilePath) -> FilePath:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 5))
    ax.plot(path.xy[:, 0], path.xy[:, 1], "k--", lw=1.0, label="reference")
    ax.plot(xy[:, 0], xy[:, 1], lw=1.4, label=f"driven: TTE {report['tte']:.3f} m, VTE {report['vte']:.3f} m/s")
    ax.plot(xy[0, 0], xy[0, 1], "o", color="tab:green", label="drive start")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{FilePath(report['bag']).name}: {report['duration_s']:.1f} s, {report['steps']} commands")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m optcar_core.eval.sim_report --bag BAG --v-ref V --amplitude A [--origin X Y] [--yaw R]
    [--out DIR] [--json]``."""
    parser = argparse.ArgumentParser(prog="optcar_core.eval.sim_report", description=__doc__.splitlines()[0])
    parser.add_argument("--bag", required=True, help="rosbag2 directory of the run")
    parser.add_argument("--v-ref", type=float, required=True, help="reference speed of the run (m/s)")
    parser.add_argument("--amplitude", type=float, default=ROAD_AMPLITUDE,
                        help=f"figure-8 amplitude A (m; default {ROAD_AMPLITUDE}, the road's)")
    parser.add_argument("--origin", type=float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"),
                        help="the figure-8's centre in the odom frame (m), as the controller's reference.origin")
    parser.add_argument("--yaw", type=float, default=0.0, help="the figure-8's turn (rad), as reference.yaw")
    parser.add_argument("--out", default=None, help="write birdseye.png here")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    args = parser.parse_args(argv)
    try:
        path = ReferencePath.figure8(amplitude=args.amplitude).transformed(args.origin, args.yaw)
        report = report_from_bag(FilePath(args.bag), path=path, v_ref=args.v_ref,
                                 out_dir=args.out)
    except (ReportError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(report))
    else:
        print("\n".join(f"{k}: {v}" for k, v in report.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
