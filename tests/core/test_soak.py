"""optcar_core.soak without the stack: the /proc sampling, the growth figures and the loop series of a bag."""

import subprocess
import sys
import time

import numpy as np
import pytest
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.typesys import Stores, get_typestore

from optcar_core import soak
from optcar_core.eval.sim_report import CONTROLLER_STATUS

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")  # rosbags' msg parser

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types


def test_process_rss_finds_the_stack_modules_below_a_launcher_and_nothing_else():
    # bash (not counted) -> python "-m optcar_ros.fake_node" in its argv (counted), holding ~40 MB
    hold = "import time; x = bytearray(40 * 2**20); x[::4096] = b'1' * len(x[::4096]); time.sleep(30)"
    launcher = subprocess.Popen(["bash", "-c", f'"{sys.executable}" -c "{hold}" -m optcar_ros.fake_node; sleep 30'])
    try:
        deadline = time.monotonic() + 20
        while not (found := soak.process_rss(launcher.pid)) or found[0][2] < 40:
            assert time.monotonic() < deadline, found
            time.sleep(0.1)
        (name, pid, rss), = found
        assert name == "fake_node" and pid != launcher.pid and 40 <= rss < 200
    finally:
        subprocess.run(["pkill", "-P", str(launcher.pid)], check=False)
        launcher.kill()
        launcher.wait()


def test_growth_fits_only_the_samples_after_the_warm_up():
    # start-up 0 -> 300 MiB, then +1 MiB per 60 s: from t = 60 s the slope is 60 MiB/h
    t = np.arange(0.0, 600.0, 30.0)
    v = np.where(t < 60.0, 5.0 * t, 300.0 + (t - 60.0) / 60.0)
    g = soak.growth(t, v, since=60.0)
    assert g["slope_per_hour"] == pytest.approx(60.0) and g["first"] == 300.0
    assert g["last"] == pytest.approx(300.0 + 510.0 / 60.0) and g["max"] == g["last"]
    assert np.isnan(soak.growth(t, v, since=1e9)["slope_per_hour"])


def _diagnostics(t_ns, values):
    kv, status = T["diagnostic_msgs/msg/KeyValue"], T["diagnostic_msgs/msg/DiagnosticStatus"]
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9,
                                                                            nanosec=t_ns % 10**9), frame_id="")
    return T["diagnostic_msgs/msg/DiagnosticArray"](header=header, status=[
        status(level=0, name=name, message="", hardware_id="", values=[kv(key=k, value=v) for k, v in vals.items()])
        for name, vals in values])


def test_loop_series_reads_the_controllers_statuses_and_skips_the_rest(tmp_path):
    rows = [(1, [(CONTROLLER_STATUS, {"steps": "0", "loop_p50_ms": "nan", "loop_p99_ms": "nan"})]),  # before step 1
            (2, [("odom_ingest: odometry", {"resets": "0"}),
                 (CONTROLLER_STATUS, {"steps": "50", "loop_p50_ms": "12.5", "loop_p99_ms": "20.0"})]),
            (3, [(CONTROLLER_STATUS, {"steps": "100", "loop_p50_ms": "13.0", "loop_p99_ms": "31.5"})])]
    with Writer(tmp_path / "bag", version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", typestore=TS)
        for s, values in rows:
            w.write(conn, s * 10**9, TS.serialize_cdr(_diagnostics(s * 10**9, values),
                                                      "diagnostic_msgs/msg/DiagnosticArray"))
    assert soak.loop_series(tmp_path / "bag") == [soak.LoopSample(2.0, 50, 12.5, 20.0),
                                                  soak.LoopSample(3.0, 100, 13.0, 31.5)]


def test_run_soak_refuses_bad_arguments_before_starting_anything(tmp_path):
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "x").write_text("")
    with pytest.raises(ValueError, match="--minutes"):
        soak.run_soak(minutes=0, out=tmp_path / "new")
    with pytest.raises(ValueError, match="not empty"):
        soak.run_soak(minutes=1, out=tmp_path / "used")
    assert not (tmp_path / "new").exists()
