"""The whole stack as separate processes over DDS (loopback, the test's domain): the closed-loop contract
run of launch_scripts/sim_closed_loop.sh, a run with faulty odometry injected from the test, and
parameters files that must stop the composed stack at start-up."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import pytest
import rclpy
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import qos_profile_sensor_data
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from rosgraph_msgs.msg import Clock

from optcar_ros import convert as cv
from optcar_ros.common import status_name

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]  # rosbags' parser

ROOT = Path(__file__).resolve().parents[2]
LAUNCHER = ROOT / "launch_scripts" / "sim_closed_loop.sh"
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
SUMMARY_KEYS = {"tte", "vte", "steps", "loop_p50_ms", "loop_p99_ms", "deadline_misses"}
TTE_BOUND = 0.10  # m: the contract on the road figure-8 at 4 m/s


class Run(NamedTuple):
    returncode: int
    out: Path
    logs: Path
    wall_s: float
    stdout: str
    stderr: str

    def why(self) -> str:
        tails = [f"--- {log.name}\n" + "\n".join(log.read_text().splitlines()[-15:])
                 for log in sorted(self.logs.glob("*.log"))]
        return f"exit {self.returncode} after {self.wall_s:.0f} s\n{self.stderr[-3000:]}\n" + "\n".join(tails)

    @property
    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())


def stack_env(logs: Path) -> dict[str, str]:
    """The test's own domain and LOCALHOST discovery (the launcher honours what is exported)."""
    env = os.environ.copy()
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = os.environ["ROS_DOMAIN_ID"]
    env["OPTCAR_LOG_DIR"] = str(logs)
    env["OPTCAR_PYTHON"] = sys.executable
    return env


def start_run(tmp: Path, *args: str) -> tuple[subprocess.Popen, Path, Path]:
    out, logs = tmp / "run", tmp / "logs"
    logs.mkdir(parents=True)
    # The stack's contract is tested with DBM-MPPI (fast on any CPU), whatever model the package ships.
    proc = subprocess.Popen(["bash", str(LAUNCHER), "--terrain", "road", "--speed", "4", "--model", "dbm", *args,
                             "--out", str(out)],
                            cwd=ROOT, env=stack_env(logs), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, out, logs


def finish_run(proc: subprocess.Popen, out: Path, logs: Path, started: float, timeout: float) -> Run:
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.terminate()  # the launcher's trap stops its children
        stdout, stderr = proc.communicate(timeout=60)
    return Run(proc.returncode, out, logs, time.monotonic() - started, stdout, stderr)


def read_bag(bag: Path) -> tuple[dict[str, int], list[tuple[str, object]]]:
    """``({topic: message count}, [(topic, message)] for /diagnostics)``."""
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        counts = {t: i.msgcount for t, i in reader.topics.items()}
        conns = [c for c in reader.connections if c.topic == "/diagnostics"]
        diags = [(c.topic, reader.deserialize(raw, c.msgtype)) for c, _, raw in reader.messages(connections=conns)]
    return counts, diags


def last_status(diags, name: str) -> dict[str, str]:
    found = [{kv.key: kv.value for kv in s.values} for _, m in diags for s in m.status if s.name == name]
    assert found, f"no /diagnostics status named {name!r} in the bag"
    return found[-1]


# --------------------------------------------------------------------------- the contract run


@pytest.fixture(scope="module")
def contract_run(tmp_path_factory) -> Run:
    """One 15 s road run at 4 m/s per session (about a minute)."""
    started = time.monotonic()
    proc, out, logs = start_run(tmp_path_factory.mktemp("contract"), "--seconds", "15")
    run = finish_run(proc, out, logs, started, timeout=400)
    print(f"\ncontract run: {run.wall_s:.1f} s wall", file=sys.stderr)
    return run


def test_contract_run_completes_with_a_bag_a_summary_and_a_plot(contract_run):
    run = contract_run
    assert run.returncode == 0, run.why()
    counts, diags = read_bag(run.out / "bag")
    assert counts.get("/odom", 0) >= 750 and counts.get("/optcar/cmd", 0) > 0, counts
    summary = run.summary
    print(f"contract summary: {summary}", file=sys.stderr)
    assert SUMMARY_KEYS <= set(summary), sorted(summary)
    mock = last_status(diags, status_name("mock_vehicle"))
    assert mock["steps"] == "750"  # the run itself was complete
    assert mock["foreign_pulses"] == "0", mock  # no other stack on the domain drove it
    assert summary["steps"] == counts["/optcar/cmd"]
    # steps counts the commands in the bag: fewer than 750 means the recorder subscribed late
    assert summary["steps"] >= 750, f"{summary['steps']} commands in the bag (15 s at 50 Hz is 750)"
    assert math.isfinite(summary["tte"]) and math.isfinite(summary["loop_p50_ms"])
    png = run.out / "birdseye.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    controller = last_status(diags, status_name("mppi_controller"))
    assert controller["errors"] == "0" and controller["model"] == "dbm"


def test_contract_run_tracks_the_figure8(contract_run):
    assert contract_run.returncode == 0, contract_run.why()
    tte = contract_run.summary["tte"]
    print(f"contract TTE: {tte:.4f} m", file=sys.stderr)
    assert tte <= TTE_BOUND, f"TTE {tte:.4f} m > {TTE_BOUND} m"


def test_the_contract_bag_reads_the_same_with_rosbags_and_mcap_ros2_support(contract_run):
    """The stack's own bag, read by two independent readers: optcar_core.bags (rosbags with the Jazzy
    typestore) and mcap-ros2-support (which parses the schema text stored in the file)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from optcar_core.bags import open_bag

    assert contract_run.returncode == 0, contract_run.why()
    bag_dir = contract_run.out / "bag"
    with open_bag(bag_dir) as bag:
        ours = {name: info.count for name, info in bag.topics.items() if info.count}  # mcap lists messages only
        odom = [(m.header.stamp.sec, m.header.stamp.nanosec, m.pose.pose.position.x, m.pose.pose.orientation.w)
                for _, m in bag.messages("/odom")]
        cmds = [(m.velocity[0], m.position[1]) for _, m in bag.messages("/optcar/cmd")]
    theirs: dict[str, int] = {}
    their_odom, their_cmds = [], []
    for path in sorted(bag_dir.glob("*.mcap")):
        with path.open("rb") as f:
            for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                theirs[channel.topic] = theirs.get(channel.topic, 0) + 1
                if channel.topic == "/odom":
                    their_odom.append((msg.header.stamp.sec, msg.header.stamp.nanosec, msg.pose.pose.position.x,
                                       msg.pose.pose.orientation.w))
                elif channel.topic == "/optcar/cmd":
                    their_cmds.append((msg.velocity[0], msg.position[1]))
    assert ours == theirs and ours["/odom"] >= 750
    assert odom == their_odom and cmds == their_cmds


# --------------------------------------------------------------------------- faulty odometry


def test_faulty_odometry_is_dropped_counted_and_the_stack_keeps_driving(tmp_path):
    """NaN and old-stamp /odom from a second publisher (best effort, like a sensor, so the recorder's
    reliable /odom reader does not take them into the bag) while a 5 s run drives."""
    started = time.monotonic()
    proc, out, logs = start_run(tmp_path, "--seconds", "5", "--samples", "64")
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    node = rclpy.create_node("fault_injector", context=context)
    executor.add_node(node)
    sim = {"t": None}
    node.create_subscription(Clock, "/clock", lambda m: sim.update(t=cv.time_to_seconds(m.clock)), 10)
    sent = {"nan": 0, "old": 0}
    try:
        def spin_until(predicate, timeout, what):
            deadline = time.monotonic() + timeout
            while not predicate():
                assert proc.poll() is None, f"the run ended while waiting for {what}"
                assert time.monotonic() < deadline, f"timed out waiting for {what}"
                executor.spin_once(timeout_sec=0.02)

        recorder_log = logs / "recorder.log"
        spin_until(lambda: recorder_log.exists() and "recording /odom" in recorder_log.read_text(), 90,
                   "the recorder to record /odom")
        spin_until(lambda: sim["t"] is not None and sim["t"] >= 1.0, 90, "1 s of simulated driving")
        pub = node.create_publisher(Odometry, "/odom", qos_profile_sensor_data)
        spin_until(lambda: pub.get_subscription_count() > 0, 30, "odom_ingest to match the fault publisher")
        for i in range(6):
            t = sim["t"]
            good = [8.3, 0.0, 0.0, 0.0, 0.0, 0.7071067811865476, 0.7071067811865476] + [0.0] * 6
            if i % 2 == 0:
                msg = cv.state_to_odometry(t, good)
                msg.pose.pose.position.x = float("nan")
                sent["nan"] += 1
            else:
                msg = cv.state_to_odometry(t - 0.3, good)  # behind the last accepted sample, not a clock jump
                sent["old"] += 1
            pub.publish(msg)
            deadline = time.monotonic() + 0.1
            while time.monotonic() < deadline:  # spaced out: the reader keeps only the last 5 samples
                executor.spin_once(timeout_sec=0.01)
        node.destroy_publisher(pub)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        run = finish_run(proc, out, logs, started, timeout=300)
    print(f"\nfault run: {run.wall_s:.1f} s wall", file=sys.stderr)
    assert run.returncode == 0, run.why()
    counts, diags = read_bag(out / "bag")
    ingest = last_status(diags, status_name("odom_ingest"))
    # The faults go out best effort, like a sensor's, so one may be lost on the way; every one that
    # arrived must be dropped and counted by reason, and every good sample accepted.
    nan, old = int(ingest["dropped_non_finite"]), int(ingest["dropped_out_of_order"])
    assert 1 <= nan <= sent["nan"] == 3 and 1 <= old <= sent["old"] == 3, ingest
    assert int(ingest["dropped"]) == nan + old == int(ingest["received"]) - int(ingest["accepted"]), ingest
    assert int(ingest["accepted"]) >= 250 and ingest["resets"] == "0", ingest
    summary = run.summary
    print(f"fault summary: {summary}", file=sys.stderr)
    assert counts["/odom"] <= 251  # the mock's t = 0 .. 5 s only: the faults are not in the bag
    assert math.isfinite(summary["tte"]) and summary["duration_s"] >= 4.0, summary
    # every step got its command: no lockstep timeout, one controller step per state (the diagnostics
    # come every 10 steps); the commands in the bag are fewer only if the recorder subscribed late
    mock = last_status(diags, status_name("mock_vehicle"))
    assert mock["steps"] == "250" and mock["lockstep_timeouts"] == "0", mock
    controller = last_status(diags, status_name("mppi_controller"))
    assert controller["errors"] == "0" and int(controller["steps"]) >= 240, controller
    assert 225 <= summary["steps"] <= 251, summary


# --------------------------------------------------------------------------- fail fast


@pytest.mark.parametrize("text, name", [
    ("mppi_controller:\n  ros__parameters:\n    cost: {v_ref: 50.0}\n", "'cost.v_ref' (given 50.0)"),
    ("pwm_output:\n  ros__parameters:\n    watchdog_timout: 0.2\n", "unknown parameter(s) watchdog_timout"),
    ("mppi_controler:\n  ros__parameters:\n    mppi: {samples: 64}\n",
     "section 'mppi_controler' names no OptCar node, so rcl would never apply it; did you mean 'mppi_controller'?"),
    ("mppi_controller:\n  ros__parameters:\n    mppi: {samples: 1000000}\n",
     "'mppi.samples' (given 1000000) is invalid"),
])
def test_a_bad_parameters_file_stops_the_composed_stack_with_status_2(tmp_path, text, name):
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    started = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "optcar_ros.compose", "--ros-args", "--params-file", str(bad)],
                          cwd=ROOT, env=stack_env(tmp_path), capture_output=True, text=True, timeout=60)
    wall = time.monotonic() - started
    print(f"\nbad parameters ({name}): exit {proc.returncode} after {wall:.1f} s", file=sys.stderr)
    assert proc.returncode == 2, proc.stderr
    assert name in proc.stderr and wall < 30.0, (wall, proc.stderr)


def test_a_layered_override_of_another_type_stops_every_process_before_it_starts(tmp_path):
    """sim.yaml, then an override that gives a list for a scalar: rcl would keep sim.yaml's value. The
    composed stack and the mock vehicle both refuse, naming both files and the parameter."""
    sim = ROOT / "optcar_ros" / "config" / "sim.yaml"
    override = tmp_path / "run.yaml"
    override.write_text("mppi_controller:\n  ros__parameters:\n    mppi: {samples: [64]}\n")
    for module in ("optcar_ros.compose", "optcar_ros.mock_vehicle"):
        started = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", module, "--ros-args", "--params-file", str(sim),
                               "--params-file", str(override)], cwd=ROOT, env=stack_env(tmp_path),
                              capture_output=True, text=True, timeout=60)
        wall = time.monotonic() - started
        print(f"\nlayered override ({module}): exit {proc.returncode} after {wall:.1f} s", file=sys.stderr)
        assert proc.returncode == 2, proc.stderr
        assert (f"{override}: section 'mppi_controller', parameter 'mppi.samples': integer list [64] here but "
                f"integer 600 in {sim}") in proc.stderr, proc.stderr
        assert wall < 30.0
