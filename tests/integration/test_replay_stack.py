"""launch_scripts/replay.sh against a short recorded sim run (processes over DDS, loopback, the test's domain)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]  # rosbags' parser

ROOT = Path(__file__).resolve().parents[2]
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
# The controller must keep up with the replayed 50 Hz odometry in wall time; on a small shared CPU an MPPI
# step can take 30-80 ms, so the drive is replayed at 0.4 times its speed (4 s of driving in 10 s).
RATE = "0.4"


def _env(logs: Path) -> dict[str, str]:
    env = os.environ.copy()
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=os.environ["ROS_DOMAIN_ID"],
               OPTCAR_LOG_DIR=str(logs), OPTCAR_PYTHON=sys.executable)
    return env


def _run(cmd: list[str], logs: Path, timeout: float) -> subprocess.CompletedProcess:
    logs.mkdir(parents=True)
    return subprocess.run(cmd, cwd=ROOT, env=_env(logs), capture_output=True, text=True, timeout=timeout)


def _stamps(bag: Path, topic: str) -> np.ndarray:
    """Header stamps (s) of a topic's messages."""
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return np.array([(m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec)
                         for m in (reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(conns))])


def test_replay_of_a_recorded_sim_run_commands_every_state(tmp_path):
    sim = _run(["bash", "launch_scripts/sim_closed_loop.sh", "--seconds", "4", "--samples", "64", "--model", "dbm",
                "--out", str(tmp_path / "sim")], tmp_path / "sim_logs", timeout=120)
    assert sim.returncode == 0, sim.stderr[-3000:]
    rep = _run(["bash", "launch_scripts/replay.sh", str(tmp_path / "sim" / "bag"), "--out", str(tmp_path / "replay"),
                "--model", "dbm", "--samples", "64", "--rate", RATE], tmp_path / "replay_logs", timeout=120)
    assert rep.returncode == 0, rep.stderr[-3000:]
    assert f"would-be commands (/optcar/cmd, /diagnostics, /mppi_controller/plan) are in {tmp_path / 'replay' / 'bag'}" \
        in rep.stdout
    odom = _stamps(tmp_path / "sim" / "bag", "/odom")
    cmds = _stamps(tmp_path / "replay" / "bag", "/optcar/cmd")
    assert len(odom) >= 190  # 4 s at 50 Hz: 200 steps (+ the initial state)
    # Each replayed state gets one command stamped with it (the DBM needs one state of history, so from the
    # second state on); commands stamped 0 are the "no history yet" neutral before the first state.
    planned = np.unique(cmds[cmds > 0])
    assert np.isin(planned, odom).all()
    assert len(planned) >= 0.9 * (len(odom) - 1), (len(planned), len(odom))
    with AnyReader([tmp_path / "replay" / "bag"], default_typestore=TYPESTORE) as reader:
        assert {c.topic for c in reader.connections} <= {"/optcar/cmd", "/diagnostics", "/mppi_controller/plan"}
        assert not any(c.topic == "/optcar/pwm" for c in reader.connections)  # no pwm_output in replay
