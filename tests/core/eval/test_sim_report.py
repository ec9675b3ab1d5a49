"""optcar_core.eval.sim_report on small synthetic rosbag2 bags written with rosbags (no ROS, no DDS)."""

import json
import math

import numpy as np
import pytest
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.typesys import Stores, get_typestore

from optcar_core.eval.sim_report import ReportError, report_from_bag
from optcar_core.reference import ReferencePath, figure8_point

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")  # rosbags' msg parser

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
A = 8.3  # road figure-8 amplitude
T0_NS = 10_000_000_000  # the run starts at t = 10 s (sim time)
DT_NS = 20_000_000


def _header(t_ns):
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9),
                                    frame_id="odom")


def _odometry(t_ns, x, y, vx, vy):
    v3, point, quat = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    pose = T["geometry_msgs/msg/Pose"](position=point(x=x, y=y, z=0.0), orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0))
    twist = T["geometry_msgs/msg/Twist"](linear=v3(x=vx, y=vy, z=0.0), angular=v3(x=0.0, y=0.0, z=0.0))
    return T["nav_msgs/msg/Odometry"](
        header=_header(t_ns), child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))


def _command(t_ns, v, steer):
    return T["sensor_msgs/msg/JointState"](header=_header(t_ns), name=["drive", "steering"],
                                           position=np.array([0.0, steer]), velocity=np.array([v, 0.0]),
                                           effort=np.array([], dtype=np.float64))


def _diagnostics(t_ns, statuses):
    kv, status = T["diagnostic_msgs/msg/KeyValue"], T["diagnostic_msgs/msg/DiagnosticStatus"]
    return T["diagnostic_msgs/msg/DiagnosticArray"](header=_header(t_ns), status=[
        status(level=0, name=name, message="", hardware_id="", values=[kv(key=k, value=v) for k, v in values.items()])
        for name, values in statuses])


def _mppi(p50, p99, misses):
    return ("mppi_controller: control loop", {"loop_p50_ms": p50, "loop_p99_ms": p99, "deadline_misses": misses,
                                       "steps": "60", "errors": "0", "history_valid": "true", "model": "dbm"})


INGEST = ("odom_ingest: odometry", {"resets": "0"})
DIAGNOSTICS = [(T0_NS + 500_000_000, [_mppi("1.0", "2.0", "0")]),
               (T0_NS + 1_000_000_000, [INGEST, _mppi("3.25", "7.5", "2")]),
               (T0_NS + 1_100_000_000, [INGEST])]  # the last message has no controller status


def write_bag(path, *, standstill=10, driving=50, offset=0.25, vx=3.0, vy=4.0, drive_v=4.0,
              diagnostics=DIAGNOSTICS, skip=()):
    """``standstill`` steps parked 5 m off the curve with v_cmd = 0, then ``driving`` steps along the
    figure-8 (theta in [-0.8, 0.8], the lobe around (A, 0), away from the crossing) ``offset`` m to
    the left of it at body velocity (vx, vy), with v_cmd = ``drive_v``."""
    theta = np.linspace(-0.8, 0.8, driving)
    p = figure8_point(theta, amplitude=A)
    left = np.stack([-np.sin(p.heading), np.cos(p.heading)], -1)
    xy = np.concatenate([np.tile([A + 5.0, 0.0], (standstill, 1)), np.stack([p.x, p.y], -1) + offset * left])
    rows = []
    for k in range(standstill + driving):
        t = T0_NS + k * DT_NS
        moving = k >= standstill
        rows.append(("/odom", t, _odometry(t, *xy[k], vx if moving else 0.0, vy if moving else 0.0)))
        rows.append(("/optcar/cmd", t, _command(t, drive_v if moving else 0.0, 0.05)))
    rows += [("/diagnostics", t, _diagnostics(t, s)) for t, s in diagnostics]
    types = {"/odom": "nav_msgs/msg/Odometry", "/optcar/cmd": "sensor_msgs/msg/JointState",
             "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray"}
    with Writer(path, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {topic: w.add_connection(topic, msgtype, typestore=TS)
                 for topic, msgtype in types.items() if topic not in skip}
        for topic, t, msg in sorted(rows, key=lambda r: r[1]):
            if topic in conns:
                w.write(conns[topic], t, TS.serialize_cdr(msg, types[topic]))
    return path


@pytest.fixture(scope="module")
def figure8():
    return ReferencePath.figure8(amplitude=A)


def test_report_of_a_constant_lateral_offset(tmp_path, figure8):
    bag = write_bag(tmp_path / "run")
    report = report_from_bag(bag, path=figure8, v_ref=4.0, out_dir=tmp_path / "out")
    # Driving part: the 50 samples from t0 = 10 + 10 * 0.02 = 10.2 s. Each lies d = 0.25 m off the
    # curve along its normal, and the radius of curvature there (>= w^2 A / 3 = 6.2 m) exceeds d, so
    # its closest point is the one it was offset from: TTE = d, up to the 2000-vertex polyline's
    # chord gap (< 0.1 mm). With the 10 parked samples (5 m off) it would be (10*5 + 50*0.25)/60 = 1.04.
    np.testing.assert_allclose(report["tte"], 0.25, atol=2e-4)
    # speed hypot(3, 4) = 5 against v_ref = 4 on every driving sample: VTE = 1 (parked ones would add 4)
    np.testing.assert_allclose(report["vte"], 1.0, rtol=1e-12)
    assert report["steps"] == 60 and report["odom_messages"] == 60 and report["driving_samples"] == 50
    np.testing.assert_allclose(report["drive_start_s"], 10.2, rtol=1e-15)
    np.testing.assert_allclose(report["duration_s"], 49 * 0.02, rtol=1e-9)
    # the last status named 'mppi_controller: control loop' (second message), not the first one
    assert (report["loop_p50_ms"], report["loop_p99_ms"], report["deadline_misses"]) == (3.25, 7.5, 2)
    png = tmp_path / "out" / "birdseye.png"
    assert report["birdseye"] == str(png) and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    json.dumps(report)  # JSON-ready


def test_report_without_out_dir_writes_no_plot(tmp_path, figure8):
    report = report_from_bag(write_bag(tmp_path / "run", offset=0.0, vx=4.0, vy=0.0), path=figure8, v_ref=4.0)
    assert "birdseye" not in report and not (tmp_path / "birdseye.png").exists()
    assert report["tte"] < 1e-4 and report["vte"] == 0.0  # on the curve, at v_ref


@pytest.mark.parametrize("topic", ["/odom", "/optcar/cmd", "/diagnostics"])
def test_missing_topic_names_the_bag_and_topic(tmp_path, figure8, topic):
    bag = write_bag(tmp_path / "run", skip={topic})
    with pytest.raises(ReportError, match=f"bag {bag}: topic {topic} .* is missing"):
        report_from_bag(bag, path=figure8, v_ref=4.0)


def test_diagnostics_errors(tmp_path, figure8):
    bag = write_bag(tmp_path / "a", diagnostics=[(T0_NS, [INGEST])])
    with pytest.raises(ReportError, match="no status named 'mppi_controller: control loop'"):
        report_from_bag(bag, path=figure8, v_ref=4.0)
    bag = write_bag(tmp_path / "b", diagnostics=[(T0_NS, [_mppi("fast", "2.0", "0")])])
    with pytest.raises(ReportError, match="value 'loop_p50_ms' = 'fast' is not a number"):
        report_from_bag(bag, path=figure8, v_ref=4.0)
    bag = write_bag(tmp_path / "c", diagnostics=[(T0_NS, [("mppi_controller: control loop", {"loop_p50_ms": "1"})])])
    with pytest.raises(ReportError, match="has no value 'loop_p99_ms'"):
        report_from_bag(bag, path=figure8, v_ref=4.0)


def test_a_run_that_never_drives_and_a_missing_bag(tmp_path, figure8):
    bag = write_bag(tmp_path / "parked", drive_v=0.0)
    with pytest.raises(ReportError, match=r"\|drive velocity\| > 0"):
        report_from_bag(bag, path=figure8, v_ref=4.0)
    with pytest.raises(ReportError, match=f"bag {tmp_path / 'nothing'}: no such file"):
        report_from_bag(tmp_path / "nothing", path=figure8, v_ref=4.0)
    with pytest.raises(ValueError, match="v_ref"):
        report_from_bag(bag, path=figure8, v_ref=math.nan)


def test_the_command_measures_against_the_laid_figure8(tmp_path, capsys):
    from optcar_core.eval.sim_report import main

    bag = write_bag(tmp_path / "run")
    args = ["--bag", str(bag), "--v-ref", "4", "--amplitude", str(A), "--json"]
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["tte"] == pytest.approx(0.25, abs=2e-4)  # as above
    # A full turn lays the same curve.
    assert main(args + ["--yaw", str(2 * math.pi)]) == 0
    assert json.loads(capsys.readouterr().out)["tte"] == pytest.approx(0.25, abs=2e-4)
    # Moved 100 m along x, the curve's nearest point is at x >= 100 - A = 91.7 m, while the run stays
    # within x <= A + 0.25 + 5: every sample is more than 78 m from it.
    assert main(args + ["--origin", "100", "0"]) == 0
    assert json.loads(capsys.readouterr().out)["tte"] > 78.0
