"""A flood on /odom, over DDS: a second publisher at 1 kHz of bad messages (NaN, a non-unit quaternion,
a wrong frame, an old stamp) while launch_scripts/sim_closed_loop.sh drives. No real sample may be
lost, and the lockstep loop must keep its rate."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import qos_profile_sensor_data
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from rosgraph_msgs.msg import Clock

from optcar_ros import convert as cv
from optcar_ros.common import STACK_QOS, status_name

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]

ROOT = Path(__file__).resolve().parents[2]
LAUNCHER = ROOT / "launch_scripts" / "sim_closed_loop.sh"
FLOOD_HZ = 1000.0
FLOOD_S = 4.0          # wall seconds of flood, one at a time between quiet ones
RATE_KEPT = 0.5        # the loop's rate under the flood, at least this fraction of its rate before


def _good(t: float) -> Odometry:
    state = [8.3, 0.0, 0.0, 0.0, 0.0, 0.7071067811865476, 0.7071067811865476] + [0.0] * 6
    return cv.state_to_odometry(t, state)


def bad_message(i: int, t: float) -> tuple[str, Odometry]:
    """The four kinds of fault, in turn."""
    kind = ("non_finite", "not_unit_quaternion", "wrong_frame", "out_of_order")[i % 4]
    if kind == "out_of_order":
        return kind, _good(max(0.0, t - 0.5))
    msg = _good(t)
    if kind == "non_finite":
        msg.pose.pose.position.x = float("nan")
    elif kind == "not_unit_quaternion":
        msg.pose.pose.orientation.w = 2.0
    else:
        msg.header.frame_id = "map"
    return kind, msg


def test_a_1khz_flood_of_bad_odometry_loses_no_real_sample_and_the_loop_keeps_its_rate(tmp_path):
    logs, out = tmp_path / "logs", tmp_path / "run"
    logs.mkdir()
    env = os.environ | {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "OPTCAR_LOG_DIR": str(logs),
                        "OPTCAR_PYTHON": sys.executable}
    started = time.monotonic()
    proc = subprocess.Popen(["bash", str(LAUNCHER), "--terrain", "road", "--speed", "4", "--seconds", "12",
                             "--samples", "64", "--model", "dbm", "--out", str(out)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    node = rclpy.create_node("flood_publisher", context=context)
    executor.add_node(node)
    sim = {"t": None}
    # depth 1: one spin takes the newest /clock, so that a window's ends read the time as it is
    node.create_subscription(Clock, "/clock", lambda m: sim.update(t=cv.time_to_seconds(m.clock)), 1)
    diags: list[cv.DiagnosticEntry] = []
    node.create_subscription(DiagnosticArray, "/diagnostics",
                             lambda m: diags.extend(cv.message_to_diagnostics(m)), STACK_QOS)
    sent: dict[str, int] = {}
    try:
        def spin_until(predicate, timeout, what):
            deadline = time.monotonic() + timeout
            while not predicate():
                assert proc.poll() is None, f"the run ended while waiting for {what}"
                assert time.monotonic() < deadline, f"timed out waiting for {what}"
                executor.spin_once(timeout_sec=0.01)

        recorder_log = logs / "recorder.log"
        spin_until(lambda: recorder_log.exists() and "recording /odom" in recorder_log.read_text(), 120,
                   "the recorder to record /odom")
        spin_until(lambda: sim["t"] is not None and sim["t"] >= 1.0, 120, "1 s of simulated driving")
        pub = node.create_publisher(Odometry, "/odom", qos_profile_sensor_data)
        spin_until(lambda: pub.get_subscription_count() > 0, 30, "odom_ingest to match the flood publisher")
        # Quiet and flooded seconds in turn, so that a drift of this machine's load (it is shared)
        # falls on both alike: the rate is simulated seconds per wall second in each kind of window.
        advance = {"quiet": 0.0, "flood": 0.0}
        spent = {"quiet": 0.0, "flood": 0.0}
        i = 0
        for cycle in range(int(FLOOD_S)):
            t0, w0 = sim["t"], time.monotonic()
            while time.monotonic() < w0 + 1.0:
                executor.spin_once(timeout_sec=0.01)
            advance["quiet"] += sim["t"] - t0
            spent["quiet"] += time.monotonic() - w0
            t0, w0, sent_before, ticks = sim["t"], time.monotonic(), i, 0
            while (now := time.monotonic()) < w0 + 1.0:
                while i - sent_before < (now - w0) * FLOOD_HZ:  # on schedule: FLOOD_HZ a wall second
                    kind, msg = bad_message(i, sim["t"])
                    pub.publish(msg)
                    sent[kind] = sent.get(kind, 0) + 1
                    i += 1
                ticks += 1
                if ticks % 20 == 0:  # /clock now and then; the flood itself must cost this process little
                    executor.spin_once(timeout_sec=0.0)
                time.sleep(0.002)
            executor.spin_once(timeout_sec=0.0)
            advance["flood"] += sim["t"] - t0
            spent["flood"] += time.monotonic() - w0
        before = advance["quiet"] / spent["quiet"]
        during = advance["flood"] / spent["flood"]
        node.destroy_publisher(pub)
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        if proc.poll() is None:
            proc.terminate()
            proc.communicate(timeout=60)
    wall = time.monotonic() - started
    print(f"\nflood: {i} messages in {FLOOD_S} s ({sent}); simulated s per wall s: {before:.2f} quiet, "
          f"{during:.2f} flooded; run {wall:.0f} s", file=sys.stderr)
    assert proc.returncode == 0, stderr[-3000:]
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([out / "bag"], default_typestore=typestore) as reader:
        real = reader.topics["/odom"].msgcount  # the flood is best effort: the recorder's reliable reader skips it
        conns = [c for c in reader.connections if c.topic == "/diagnostics"]
        statuses = [s for _, _, raw in reader.messages(connections=conns)
                    for s in reader.deserialize(raw, conns[0].msgtype).status]
    ingest = [{kv.key: kv.value for kv in s.values} for s in statuses if s.name == status_name("odom_ingest")][-1]
    mock = [{kv.key: kv.value for kv in s.values} for s in statuses if s.name == status_name("mock_vehicle")][-1]
    print(f"ingest: {ingest}\nmock: {mock}", file=sys.stderr)
    # every real sample accepted: the mock's 601 (t = 0 .. 12 s), all in the bag
    assert real == 601 and int(ingest["accepted"]) == real, (real, ingest)
    # every flood message that arrived was dropped for its own reason, none of them for another
    for kind in sent:
        assert 0 < int(ingest[f"dropped_{kind}"]) <= sent[kind], (kind, ingest)
    assert int(ingest["dropped"]) == int(ingest["received"]) - int(ingest["accepted"]), ingest
    assert int(ingest["received"]) >= real + 0.5 * i, f"most of the flood never reached the ingest: {ingest}"
    # each lockstep step waits for the command planned from its real sample: none was lost on the way
    assert ingest["resets"] == "0" and mock["steps"] == "600" and mock["lockstep_timeouts"] == "0", (ingest, mock)
    assert during >= RATE_KEPT * before, f"the loop slowed from {before:.2f} to {during:.2f} sim s per wall s"
    # the accounting names the extra publisher (rclpy gives no publisher per message: by graph)
    flooded = [s for s in (logs / "stack.log").read_text().splitlines() if "nodes publish it" in s]
    assert flooded and "new since the first accepted sample: /flood_publisher" in flooded[0], flooded[:1]
    assert any("/flood_publisher" in v.get("publishers", "") and int(v.get("last_second_refused", 0)) > 500
               for v in ({kv.key: kv.value for kv in s.values} for s in statuses
                         if s.name == status_name("odom_ingest")))
