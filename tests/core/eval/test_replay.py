import json
import math
from typing import NamedTuple

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from optcar_core import cli
from optcar_core.dynamics import dbm
from optcar_core.eval.replay import (
    ReplayConfig,
    ReplayError,
    dbm_predictor,
    evaluate_predictions,
    replay_segments,
    sample_instants,
)
from optcar_core.models.checkpoint import save_checkpoint
from optcar_core.models.fkd import FKDConfig, build_model

try:  # HB1's bag -> segments conversion; the bag tests need it
    from optcar_core.data import from_bag  # noqa: F401
    HAVE_FROM_BAG = True
except ImportError:  # pragma: no cover - only while data/from_bag.py is being written
    HAVE_FROM_BAG = False

needs_from_bag = pytest.mark.skipif(not HAVE_FROM_BAG, reason="optcar_core.data.from_bag is not there yet")

DT = 0.02
STEPS = 600  # 12 s
T0_NS = 100 * 1_000_000_000
TINY = FKDConfig(arch="optcar", history=20, horizon=50, d_model=16, ff=32, heads=2, encoder_layers=1,
                 decoder_layers=1)


class Seg(NamedTuple):  # the fields of data.from_bag.Segment
    stamps: np.ndarray
    states: np.ndarray
    actions: np.ndarray


def _drive():
    """The target DBM at a steady 3 m/s wheel command with a 0.2 rad, 4 s sine of steering.

    The wheel command is constant and the wheel starts at it, so the replay's wheel-speed estimate
    from the history is exact: v_w = a^M v_long,0 + (1 - a^M) 3 with a^250 = 0.92^250 ~ 1e-9.
    ``actions[k]`` is applied from ``states[k]`` to ``states[k + 1]``.
    """
    params = dbm.load_params("target")
    k = np.arange(STEPS)
    actions = np.stack([np.full(STEPS, 3.0), 0.2 * np.sin(2 * math.pi * k * DT / 4.0)], -1)
    x = np.array([1.0, -2.0, 0.3, 3.0, 0.0, 0.0, 3.0])
    states = []
    for a in actions:
        states.append(dbm.to_state13(x))
        x = dbm.step(x, a, params, DT)
    return Seg(100.0 + k * DT, np.array(states), actions)


@pytest.fixture(scope="module")
def drive():
    return _drive()


def _write_bag(path, seg: Seg):
    """/odom from the states at 50 Hz and /optcar/cmd stamped with the state each was applied in."""
    from optcar_core.bags import BagWriter, typestore

    t = typestore().types
    cov = np.zeros(36)
    with BagWriter(path) as w:
        for k, (s, a) in enumerate(zip(seg.states, seg.actions)):
            ns = T0_NS + k * 20_000_000
            header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=ns // 10**9,
                                                                                     nanosec=ns % 10**9),
                                              frame_id="odom")
            pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=s[0], y=s[1], z=s[2]),
                                               orientation=t["geometry_msgs/msg/Quaternion"](x=s[3], y=s[4], z=s[5],
                                                                                            w=s[6]))
            twist = t["geometry_msgs/msg/Twist"](linear=t["geometry_msgs/msg/Vector3"](x=s[7], y=s[8], z=s[9]),
                                                 angular=t["geometry_msgs/msg/Vector3"](x=s[10], y=s[11], z=s[12]))
            odom = t["nav_msgs/msg/Odometry"](header=header, child_frame_id="base_link",
                                              pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                                              twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist,
                                                                                               covariance=cov))
            w.add("/odom", "nav_msgs/msg/Odometry", ns, odom)
            cmd = t["sensor_msgs/msg/JointState"](header=header, name=["drive", "steering"],
                                                  position=np.array([0.0, a[1]]), velocity=np.array([a[0], 0.0]),
                                                  effort=np.zeros(0))
            w.add("/optcar/cmd", "sensor_msgs/msg/JointState", ns + 1_000_000, cmd)
    return path


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt", build_model(TINY), metadata={"epochs": 0})


def test_sample_instants_every_stride_with_a_full_history_and_horizon():
    # n = 80, M = 20, N = 50: t from 20 while t + 50 <= 79, i.e. t <= 29; stride 4 -> 20, 24, 28.
    seg = Seg(np.arange(80) * DT, np.zeros((80, 13)), np.zeros((80, 2)))
    got = sample_instants([seg, seg._replace(stamps=seg.stamps[:70], states=seg.states[:70])], history=20,
                          horizon=50, stride=4)
    assert [(i, t) for i, t, _ in got] == [(0, 20), (0, 24), (0, 28)]  # the 70-step segment has none (t <= 19)
    assert_allclose([s for *_, s in got], [0.4, 0.48, 0.56])


def test_true_dbm_reproduces_the_recorded_drive(drive):
    cfg = ReplayConfig(commands=False)
    summary, preds = evaluate_predictions([drive], [dbm_predictor("target")], cfg)
    # Instants t = 250, 260, ..., 540 (t + 50 <= 599): 30 of them.
    assert summary["instants"] == 30
    r = summary["checkpoints"][0]
    for key in ("ade_pos_10", "ade_pos_50", "fde_pos_50", "ade_yaw_50", "fde_yaw_50"):
        assert_allclose(r["overall"][key], 0.0, atol=1e-7, err_msg=key)
    assert_allclose(preds["dbm"], preds["_true"], atol=1e-6)
    # Time blocks of 5 s from t0 = 100 s: instants at 105.0 .. 109.8 s -> "5-10 s" (25),
    # 110.0 .. 110.8 -> "10-15 s" (5).
    blocks = r["labels"]["time"]
    assert {k: v["count"] for k, v in blocks.items()} == {"5-10 s": 25, "10-15 s": 5}
    # Speed about 3 m/s throughout: every instant in the 2-4 m/s bin.
    assert [b["count"] for b in r["speed_bins"]] == [0, 30, 0, 0]
    # Another DBM (the plant's linearisation on wet grass) must not match: the test can fail.
    other, _ = evaluate_predictions([drive], [dbm_predictor("plant:wet_grass_slope")], cfg)
    assert other["checkpoints"][0]["overall"]["ade_pos_50"] > 1e-2


def test_replay_segments_with_a_random_fkd_and_commands(drive, ckpt, tmp_path):
    cfg = ReplayConfig(stride=25, samples=16, command_stride=150, warm_steps=2)
    summary = replay_segments([drive], checkpoints=[ckpt], dbm="target", config=cfg, out_dir=tmp_path / "out")
    names = [r["name"] for r in summary["checkpoints"]]
    assert names == ["tiny", "dbm (target)"]
    fkd = summary["checkpoints"][0]
    assert fkd["finite"] and all(math.isfinite(v) for v in fkd["overall"].values())
    assert fkd["overall"]["ade_pos_50"] > summary["checkpoints"][1]["overall"]["ade_pos_50"]
    assert len(fkd["curve_pos"]) == 50
    cmd = summary["commands"]
    # Controller instants: t = 251 (M + warm_steps - 1), 401 (551 > 549): 2, all driven by the FKD.
    assert cmd["instants"] == 2 and cmd["ok"] == 2 and cmd["controller"].startswith("optcar:")
    assert math.isfinite(cmd["mae_v_cmd"]) and math.isfinite(cmd["mae_steer"])
    out = tmp_path / "out"
    report = (out / "report.md").read_text()
    assert "| tiny | ade_pos |" in report and "![Error against horizon](errors.png)" in report
    assert (out / "errors.png").stat().st_size > 0 and (out / "birdseye.png").stat().st_size > 0
    assert json.loads((out / "summary.json").read_text())["instants"] == summary["instants"]


def test_too_short_a_drive_gives_no_instant(drive):
    short = Seg(drive.stamps[:200], drive.states[:200], drive.actions[:200])
    with pytest.raises(ReplayError, match="no instant with a full history of 250 steps"):
        evaluate_predictions([short], [dbm_predictor("target")], ReplayConfig())


@needs_from_bag
def test_replay_of_a_recorded_dbm_drive_reproduces_its_open_loop_errors(drive, ckpt, tmp_path, capsys):
    bag = _write_bag(tmp_path / "drive", drive)
    rc = cli.main(["replay", str(bag), "--model", str(ckpt), "--out", str(tmp_path / "out"), "--samples", "16",
                   "--command-stride", "200", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    by_name = {r["name"]: r for r in summary["checkpoints"]}
    true_dbm = by_name["dbm (target)"]["overall"]
    assert true_dbm["count"] >= 25
    # Odometry exactly on the 50 Hz grid and commands held from their state's stamp: only round-off
    # separates the DBM's prediction from the recording (about 1e-11 m here).
    assert_allclose(true_dbm["ade_pos_50"], 0.0, atol=1e-6)
    assert_allclose(true_dbm["ade_yaw_50"], 0.0, atol=1e-6)
    tiny = by_name["tiny"]["overall"]
    assert all(v is not None and math.isfinite(v) for v in tiny.values())
    assert summary["commands"]["ok"] >= 1
    assert (tmp_path / "out" / "report.md").exists()


@needs_from_bag
def test_replay_of_a_bag_without_a_usable_segment_fails_naming_the_bag(drive, tmp_path, capsys):
    bag = _write_bag(tmp_path / "short", Seg(drive.stamps[:150], drive.states[:150], drive.actions[:150]))
    rc = cli.main(["replay", str(bag), "--out", str(tmp_path / "out")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "optcar replay: error" in err and str(bag) in err and "no usable segment of at least 301 steps" in err
