"""launch_scripts/replay.sh against a short recorded sim run (processes over DDS, loopback, the test's domain)."""

from __future__ import annotations

import json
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
# In lockstep the player waits for the controller's answer to each state, so the rate is only a speed
# limit: 4 times the bag's speed, which a small shared CPU (an MPPI step of 30-80 ms) never reaches.
RATE = "4"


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
    # The figure-8 laid away from the odom origin (as on a field whose centre the localiser does not
    # put at 0): the mock car starts on the moved curve and the summary measures against it, so the
    # tracking error stays that of a run on the unmoved one (centimetres, not the metres between them).
    sim = _run(["bash", "launch_scripts/sim_closed_loop.sh", "--seconds", "4", "--samples", "64", "--model", "dbm",
                "--origin", "-20,7.5", "--yaw", "2", "--out", str(tmp_path / "sim")],
               tmp_path / "sim_logs", timeout=120)
    assert sim.returncode == 0, sim.stderr[-3000:]
    assert json.loads((tmp_path / "sim" / "summary.json").read_text())["tte"] < 0.3
    rep = _run(["bash", "launch_scripts/replay.sh", str(tmp_path / "sim" / "bag"), "--out", str(tmp_path / "replay"),
                "--model", "dbm", "--samples", "64", "--rate", RATE], tmp_path / "replay_logs", timeout=120)
    assert rep.returncode == 0, rep.stderr[-3000:]
    assert ("would-be commands (/optcar/cmd, /diagnostics, /mppi_controller/plan) are in "
            f"{tmp_path / 'replay' / 'bag'}") in rep.stdout
    odom = _stamps(tmp_path / "sim" / "bag", "/odom")
    cmds = _stamps(tmp_path / "replay" / "bag", "/optcar/cmd")
    assert len(odom) >= 190  # 4 s at 50 Hz: 200 steps (+ the initial state)
    # Each replayed state gets a command stamped with it (the first state is at t = 0, its answer the neutral
    # of a history too short to plan from); lockstep makes that hold however slow the CPU.
    assert np.isin(cmds, odom).all()
    assert np.isin(odom, cmds).all(), np.setdiff1d(odom, cmds)
    finished = [line for line in (tmp_path / "replay" / "player.log").read_text().splitlines() if "finished" in line]
    assert f"/odom: {len(odom)}); " in finished[-1] and " unanswered within 1.0 s on /optcar/cmd" in finished[-1]
    with AnyReader([tmp_path / "replay" / "bag"], default_typestore=TYPESTORE) as reader:
        assert {c.topic for c in reader.connections} <= {"/optcar/cmd", "/diagnostics", "/mppi_controller/plan"}
        assert not any(c.topic == "/optcar/pwm" for c in reader.connections)  # no pwm_output in replay
