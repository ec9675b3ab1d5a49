"""``optcar bench soak``: the whole ROS stack in lockstep for N minutes, its memory and loop time as series.

A leak or a slow drift shows only over a long run. The soak starts ``launch_scripts/sim_closed_loop.sh``
(the recorder, the composed stack, pwm_output with its failsafe, the mock vehicle) with ``--seconds 0``,
so the mock vehicle drives the figure-8 until it is stopped. Every ``interval`` seconds of wall time it
reads the resident set size (RSS, ``VmRSS`` in ``/proc/<pid>/status``) of every Python process below
the launcher, named by its module (``compose``, ``pwm_output``, ``failsafe``, ``mock_vehicle``,
``recorder``). After ``minutes`` it stops the launcher with SIGTERM (its trap stops each process; the
recorder closes its bag), reads the controller's loop-time percentiles from ``/diagnostics`` in the bag
(a sliding window of the last 1000 steps, published about once per simulated second), and the
tracking error of the whole run (``eval.sim_report``).

The bag holds only ``/odom``, ``/optcar/cmd`` and ``/diagnostics`` (``--record`` of the launcher): a
30-minute soak would otherwise record gigabytes of history arrays.

Growth is judged after a warm-up: from the moment the last process of the stack appeared, the first
``warmup`` fraction of the rest of the run (imports, the first compilations, allocator pools) is left
out. Then: the slope of a least-squares line through each process's RSS, in
MiB per hour, and the loop p50/p99 of the first and the last quarter of the simulated run.

Writes ``OUT/soak.csv`` (``wall_s,process,pid,rss_mib``), ``OUT/loop.csv`` (``sim_s,steps,loop_p50_ms,
loop_p99_ms``), ``OUT/soak.png`` and ``OUT/soak.json``; the bag and the launcher's logs stay in
``OUT/run``. No ROS import: the stack runs in its own processes, and the bag is read with rosbags.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

__all__ = ["RssSample", "LoopSample", "LAUNCHER", "RECORDED", "process_rss", "loop_series", "growth",
           "run_soak", "plot_soak"]

LAUNCHER = Path(__file__).resolve().parents[2] / "launch_scripts" / "sim_closed_loop.sh"
RECORDED = ("/odom", "/optcar/cmd", "/diagnostics")  # what the soak's bag holds (eval.sim_report's needs)
_PAGE_MIB = 1.0 / 1024.0  # VmRSS is in kB


class RssSample(NamedTuple):
    wall_s: float   # since the launcher started
    process: str    # the module below optcar_ros (compose, pwm_output, ...)
    pid: int
    rss_mib: float


class LoopSample(NamedTuple):
    sim_s: float        # the bag time of the /diagnostics message
    steps: int          # control steps so far
    loop_p50_ms: float  # over the controller's sliding window
    loop_p99_ms: float


def _children() -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            out.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append(int(entry))
    return out


def _module(cmdline: list[str]) -> str | None:
    """``compose`` for ``python -m optcar_ros.compose ...``; None for anything else (bash, sleep)."""
    for i, arg in enumerate(cmdline[:-1]):
        if arg == "-m" and cmdline[i + 1].startswith("optcar_ros."):
            return cmdline[i + 1][len("optcar_ros."):]
    return None


def process_rss(root: int) -> list[tuple[str, int, float]]:
    """``(module, pid, RSS in MiB)`` of every ``python -m optcar_ros.*`` process below ``root`` (from /proc;
    a process that ends while it is read is left out)."""
    children, found, stack = _children(), [], [root]
    while stack:
        for pid in children.get(stack.pop(), []):
            stack.append(pid)
            try:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
                status = Path(f"/proc/{pid}/status").read_text()
            except OSError:
                continue
            name = _module(cmdline)
            rss = [line.split()[1] for line in status.splitlines() if line.startswith("VmRSS:")]
            if name is not None and rss:
                found.append((name, pid, int(rss[0]) * _PAGE_MIB))
    return sorted(found)


def loop_series(bag: Path) -> list[LoopSample]:
    """The controller's loop-time percentiles from every ``/diagnostics`` status it published into ``bag``."""
    from .bags import open_bag
    from .eval.sim_report import CONTROLLER_STATUS, DIAGNOSTICS_TOPIC

    out: list[LoopSample] = []
    with open_bag(bag) as source:
        for stamp_ns, msg in source.messages(DIAGNOSTICS_TOPIC, msgtype="diagnostic_msgs/msg/DiagnosticArray"):
            for status in msg.status:
                if status.name != CONTROLLER_STATUS:
                    continue
                values = {kv.key: kv.value for kv in status.values}
                try:
                    sample = LoopSample(stamp_ns * 1e-9, int(values["steps"]), float(values["loop_p50_ms"]),
                                        float(values["loop_p99_ms"]))
                except (KeyError, ValueError):
                    continue
                if sample.steps > 0 and math.isfinite(sample.loop_p50_ms):
                    out.append(sample)
    return out


def growth(t_s: np.ndarray, values: np.ndarray, *, since: float) -> dict[str, float]:
    """``first`` (at ``since`` or after), ``last`` and ``max`` of ``values`` and the least-squares slope
    per hour of the samples at ``t_s >= since`` (NaN with fewer than 3 of them)."""
    t_s, values = np.asarray(t_s, float), np.asarray(values, float)
    keep = t_s >= since
    slope = float(np.polyfit(t_s[keep], values[keep], 1)[0] * 3600.0) if keep.sum() >= 3 else float("nan")
    return {"first": float(values[keep][0]) if keep.any() else float("nan"),
            "last": float(values[-1]) if len(values) else float("nan"),
            "max": float(values.max()) if len(values) else float("nan"), "slope_per_hour": slope}


def _quarters(loop: list[LoopSample]) -> dict[str, float]:
    if len(loop) < 4:
        return {}
    n = len(loop) // 4
    first, last = loop[:n], loop[-n:]
    return {"loop_p50_ms_first_quarter": float(np.median([s.loop_p50_ms for s in first])),
            "loop_p50_ms_last_quarter": float(np.median([s.loop_p50_ms for s in last])),
            "loop_p99_ms_first_quarter": float(np.median([s.loop_p99_ms for s in first])),
            "loop_p99_ms_last_quarter": float(np.median([s.loop_p99_ms for s in last]))}


def run_soak(*, minutes: float, out: Path, model: str = "dbm", samples: int | None = None, terrain: str = "road",
             speed: float = 4.0, interval: float = 5.0, warmup: float = 0.1, quiet: bool = False) -> dict[str, Any]:
    """Run the soak (module docstring) and return its summary; raises ``ValueError`` on bad arguments or a
    launcher that stopped early (with the tail of its output)."""
    if not (minutes > 0 and interval > 0 and 0 <= warmup < 1):
        raise ValueError(f"soak: --minutes and --interval must be positive and --warmup in [0, 1), got "
                         f"{minutes}, {interval}, {warmup}")
    if not LAUNCHER.is_file():
        raise ValueError(f"soak: the launcher {LAUNCHER} is missing (the soak runs from a source checkout)")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise ValueError(f"soak: {out} exists and is not empty; choose a new --out")
    run_dir, logs = out / "run", out / "logs"
    logs.mkdir(parents=True)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", OPTCAR_LOG_DIR=str(logs),
               OPTCAR_PYTHON=sys.executable)
    env.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 100 + 1))
    cmd = ["bash", str(LAUNCHER), "--terrain", terrain, "--speed", str(speed), "--seconds", "0", "--model", model,
           "--record", ",".join(RECORDED), "--timeout", str(int(minutes * 60 + 3600)), "--out", str(run_dir)]
    if samples is not None:
        cmd += ["--samples", str(samples)]
    console = (out / "launcher.log").open("w")
    started = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=console, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    rss: list[RssSample] = []
    from .summary import progress

    bar = progress(total=round(minutes * 60), unit="s", desc="soak", disable=quiet)
    try:
        while (elapsed := time.monotonic() - started) < minutes * 60:
            if proc.poll() is not None:
                raise ValueError(f"soak: the launcher ended early (status {proc.returncode}); its output:\n"
                                 + (out / "launcher.log").read_text()[-3000:])
            rss += [RssSample(round(elapsed, 3), name, pid, rss_mib) for name, pid, rss_mib in process_rss(proc.pid)]
            bar.update(round(min(elapsed + interval, minutes * 60)) - bar.n)
            time.sleep(min(interval, max(0.0, minutes * 60 - elapsed)))
    finally:
        bar.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)  # the launcher's trap stops the stack and closes the bag
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        console.close()
    wall_s = time.monotonic() - started
    loop = loop_series(run_dir / "bag")
    with (out / "soak.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(RssSample._fields)
        w.writerows(rss)
    with (out / "loop.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(LoopSample._fields)
        w.writerows(loop)
    # The warm-up counts from the moment the last process of the stack appeared (start-up is not growth).
    names = sorted({s.process for s in rss})
    up = max((min(s.wall_s for s in rss if s.process == name) for name in names), default=0.0)
    end = max((s.wall_s for s in rss), default=0.0)
    since = up + warmup * max(0.0, end - up)
    processes = {}
    for name in names:
        mine = [s for s in rss if s.process == name]
        processes[name] = {"pids": sorted({s.pid for s in mine}),
                           **{f"rss_mib_{k}": v for k, v in growth(np.array([s.wall_s for s in mine]),
                                                                      np.array([s.rss_mib for s in mine]),
                                                                      since=since).items()}}
    from .eval.sim_report import ReportError, report_from_bag
    from .reference import ReferencePath, figure8_amplitude

    try:
        report = report_from_bag(run_dir / "bag", path=ReferencePath.figure8(amplitude=figure8_amplitude(terrain)),
                                 v_ref=speed)
        tracking = {"tte_m": report["tte"], "vte_mps": report["vte"]}
    except ReportError as exc:
        tracking = {"tte_m": None, "why": str(exc)}
    summary = {"benchmark": "soak", "minutes": minutes, "wall_s": round(wall_s, 1), "model": model,
               "samples": samples, "terrain": terrain, "speed": speed, "interval_s": interval, "warmup": warmup,
               "steady_from_s": round(since, 1), "simulated_s": loop[-1].sim_s if loop else None,
               "steps": loop[-1].steps if loop else None,
               "processes": processes, **_quarters(loop), **tracking,
               "files": {"rss": str(out / "soak.csv"), "loop": str(out / "loop.csv"), "plot": str(out / "soak.png"),
                         "bag": str(run_dir / "bag")}}
    plot_soak(rss, loop, out / "soak.png", since=since,
              title=f"soak: {minutes:g} min, {model}, K = {samples or 'default'}")
    (out / "soak.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def plot_soak(rss: list[RssSample], loop: list[LoopSample], path: Path, *, title: str, since: float = 0.0) -> None:
    """RSS per process against wall time (left; the dotted line: where the slopes start) and the loop
    p50/p99 against simulated time (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for name in sorted({s.process for s in rss}):
        mine = [s for s in rss if s.process == name]
        a.plot([s.wall_s / 60 for s in mine], [s.rss_mib for s in mine], label=name)
    a.axvline(since / 60, color="grey", linestyle=":", linewidth=1)
    a.set(xlabel="wall time [min]", ylabel="RSS [MiB]", title="resident memory per process")
    a.legend(fontsize=8)
    if loop:
        sim = [s.sim_s / 60 for s in loop]
        b.plot(sim, [s.loop_p50_ms for s in loop], label="p50")
        b.plot(sim, [s.loop_p99_ms for s in loop], label="p99")
        b.legend(fontsize=8)
    b.set(xlabel="simulated time [min]", ylabel="loop time [ms]", title="controller step (last 1000 steps)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
