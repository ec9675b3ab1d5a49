"""optcar collect: the safe speed by hand, path placement, the bag it writes (read back with the
project's readers and converted with bag to-dataset), determinism, the CLI and bad input."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from optcar_core import collect as col
from optcar_core.bags import open_bag, read_commands, read_odometry
from optcar_core.commands import collect as collect_command
from optcar_core.data.from_bag import ToDatasetConfig, bag_to_segments
from optcar_core.reference import Pose2D, ReferencePath

G = 9.80665
T0_NS = 1_000_000_000 * 1_000_000_000  # the default start_time, 1e9 s, in ns


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    collect_command.add_arguments(parser)
    return parser


def _cli(*argv: str) -> int:
    return collect_command.run(_parser().parse_args([*argv, "--no-progress"]))


@pytest.fixture(scope="module")
def wet_grass(tmp_path_factory):
    """Two minutes on the wet-grass slope (6000 steps): long enough for one round of all four maneuvers."""
    out = tmp_path_factory.mktemp("collect") / "wet"
    summary = col.collect(out, terrain="wet_grass_slope", minutes=2.0, seed=3, show_progress=False)
    return out, summary


# --- limits -------------------------------------------------------------------------------------------


def test_safe_speed_by_hand():
    # a_max = 0.7 g (mu_min lambda cos(beta) - sin(beta)); safe = min(8, sqrt(10 a_max)).
    # road: mu 1, flat: a = 0.7 g = 6.8647, sqrt(68.65) = 8.29 -> the 8 m/s cap.
    assert col.safe_speed("road") == 8.0
    assert_allclose(col.lateral_accel_limit("road"), 0.7 * G)
    # wet grass: mu 0.45 on a 0.0698 rad slope: 0.45 cos(0.0698) - sin(0.0698) = 0.448904 - 0.069743 = 0.379161.
    a = 0.7 * G * (0.45 * math.cos(0.0698) - math.sin(0.0698))
    assert_allclose(col.lateral_accel_limit("wet_grass_slope"), a)
    assert_allclose(col.safe_speed("wet_grass_slope"), math.sqrt(10.0 * a))
    assert_allclose(col.safe_speed("wet_grass_slope"), 5.1018, atol=1e-4)
    # vegetation + dirt: the slipperiest patch, mu 0.35: sqrt(10 x 0.7 g x 0.35) = 4.9017.
    assert_allclose(col.safe_speed("vegetation_dirt"), 4.9017, atol=1e-4)
    # cart: 12 kg car, 6 kg cart with 15 % tongue load: lambda = (12 + 0.9) / 18 = 0.716667 -> 7.0140.
    assert_allclose(col.safe_speed("cart_pulling"), math.sqrt(10.0 * 0.7 * G * 12.9 / 18.0))
    assert_allclose(col.safe_speed("cart_pulling"), 7.0140, atol=1e-4)
    # A tighter turn radius or lateral fraction lowers it: sqrt(0.5 g x 4) = 4.429 on the road.
    config = col.CollectConfig(lateral_fraction=0.5, turn_radius=4.0)
    assert_allclose(col.safe_speed("road", config=config), math.sqrt(0.5 * G * 4.0))


def test_steer_limit_keeps_the_lateral_acceleration():
    # v = 4 m/s, a = 2.4 m/s^2, L = 0.54 m: atan(0.54 x 2.4 / 16) = atan(0.081) = 0.080826 rad.
    assert_allclose(col.steer_limit(4.0, a_max=2.4, wheelbase=0.54, steer_max=0.41), math.atan(0.081))
    # Slow: the full steering range; at rest too.
    assert col.steer_limit(0.5, a_max=2.4, wheelbase=0.54, steer_max=0.41) == 0.41
    assert col.steer_limit(0.0, a_max=2.4, wheelbase=0.54, steer_max=0.41) == 0.41


def test_placed_path_starts_at_the_pose_and_mirrors():
    radius, pose = 5.0, Pose2D(3.0, -2.0, 1.0)
    circle = ReferencePath.circle(radius, samples=400)  # from (5, 0) heading +pi/2, turning left
    placed = col.placed_path(circle, pose)
    mirrored = col.placed_path(circle, pose, mirror=True)
    for p in (placed, mirrored):
        assert p.closed
        assert_allclose(p.xy[0], [pose.x, pose.y], atol=1e-12)
        assert_allclose(p.heading[0], pose.yaw, atol=1e-12)
        assert_allclose(p.s, circle.s)
    # A left turn from the pose has its centre one radius to the left, (-sin yaw, cos yaw); the mirror's
    # centre lies to the right.
    left = np.array([pose.x - radius * math.sin(pose.yaw), pose.y + radius * math.cos(pose.yaw)])
    right = np.array([pose.x + radius * math.sin(pose.yaw), pose.y - radius * math.cos(pose.yaw)])
    assert_allclose(np.hypot(*(placed.xy - left).T), radius, atol=1e-9)
    assert_allclose(np.hypot(*(mirrored.xy - right).T), radius, atol=1e-9)
    assert_allclose(placed.curvature, 1.0 / radius)
    assert_allclose(mirrored.curvature, -1.0 / radius)


# --- the bag --------------------------------------------------------------------------------------------


def test_bag_holds_50hz_odometry_and_commands_stamped_as_logged(wet_grass):
    out, summary = wet_grass
    n = 2 * 60 * 50  # minutes x 60 s x 50 Hz
    assert summary["odom_messages"] == summary["cmd_messages"] == summary["steps"] == n
    assert summary["seconds"] == pytest.approx(120.0)
    with open_bag(out) as bag:
        assert {t: i.count for t, i in bag.topics.items()} == {"/odom": n, "/optcar/cmd": n}
        for topic in ("/odom", "/optcar/cmd"):
            log, head = [], []
            for t_ns, msg in bag.messages(topic):
                log.append(t_ns)
                head.append(int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec))
            assert_array_equal(log, head)  # header stamp == log time, to the ns
            assert_array_equal(np.asarray(log, dtype=np.int64), T0_NS + 20_000_000 * np.arange(n))
        odom = read_odometry(bag)
        cmds = read_commands(bag)
        assert bag.problems == []
        assert bag.custom_data["optcar.terrain"] == bag.custom_data["optcar.terrain_name"] == "wet_grass_slope"
        assert bag.custom_data["optcar.source"] == "optcar collect"
        assert bag.custom_data["optcar.seed"] == "3"
        assert float(bag.custom_data["optcar.top_speed"]) == summary["top_speed"]
        assert json.loads(bag.custom_data["optcar.collect_config"])["maneuvers"] == [m.value for m in col.Maneuver]
    assert set(odom.frame_ids) == {"odom"} and set(odom.child_frame_ids) == {"base_link"}
    assert_allclose(np.linalg.norm(odom.states[:, 3:7], axis=1), 1.0, atol=1e-12)
    # On the 4 degree slope the odometry is tilted: z rises along +y (uphill) by about sin(0.0698) per metre.
    assert np.ptp(odom.states[:, 2]) > 0.1
    # Commands within the DBM limits and the top speed; the car stays below it too (odometry noise 0.05 m/s).
    v_cmd, steer = cmds.actions.T
    top = summary["top_speed"]
    assert top == pytest.approx(col.safe_speed("wet_grass_slope"))
    assert v_cmd.min() >= -2.0 and v_cmd.max() <= top <= 8.0
    assert np.abs(steer).max() <= 0.41
    assert v_cmd.max() > 0.8 * top  # the ramps do reach the top speed
    assert np.hypot(odom.states[:, 7], odom.states[:, 8]).max() < top + 0.3
    assert summary["max_speed"] < top
    # Human-like: rate limited (2.5 m/s per s and 1.5 rad/s: 0.05 m/s and 0.03 rad per step) plus white
    # noise of 0.05 m/s and 0.005 rad; a difference holds two draws: 6 sigma = 6 sqrt(2) x 0.05 = 0.42 m/s
    # and 0.042 rad (test_simulated_run_is_what_the_bag_holds checks the bare rate limits).
    assert np.abs(np.diff(v_cmd)).max() < 0.05 + 0.42
    assert np.abs(np.diff(steer)).max() < 0.03 + 0.042
    assert summary["max_lateral_accel"] < 1.25 * summary["lateral_accel_limit"]


def test_every_maneuver_appears_in_two_minutes(wet_grass):
    _, summary = wet_grass
    seconds = summary["maneuver_seconds"]
    assert set(seconds) == {m.value for m in col.Maneuver}
    assert all(s > 0.0 for s in seconds.values()), seconds
    assert all(c >= 1 for c in summary["maneuver_segments"].values())
    assert sum(seconds.values()) == pytest.approx(120.0)
    # The driver stays near its start (homing ramps and sweeps, paths bent towards the start).
    assert summary["max_distance_from_start"] < 80.0


def test_bag_converts_into_one_segment(wet_grass):
    out, _ = wet_grass
    n = 6000
    segments, report = bag_to_segments(out, ToDatasetConfig())
    # Every state on the grid, each with its own command stamped at the same time: one segment of all
    # n = 6000 states, 6000 - (250 + 50) = 5700 windows; nothing dropped or split.
    assert report.problems == [] and report.dropped == [] and report.splits == []
    assert report.kept == [(pytest.approx(1e9), pytest.approx(1e9 + (n - 1) * 0.02), n)]
    assert report.counts["windows"] == n - 300
    (seg,) = segments
    with open_bag(out) as bag:
        odom, cmds = read_odometry(bag), read_commands(bag)
    assert_array_equal(seg.actions, cmds.actions)     # state k is paired with the command planned from it
    assert_allclose(seg.states, odom.states, atol=1e-12)


def test_same_seed_same_bag_other_seed_other_bag(tmp_path):
    def raw(path):
        with open_bag(path) as bag:
            return [data for topic in ("/odom", "/optcar/cmd") for _, data in bag.raw(topic)]

    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        col.collect(tmp_path / name, terrain="road", minutes=0.2, seed=seed, show_progress=False)
    a, b, c = raw(tmp_path / "a"), raw(tmp_path / "b"), raw(tmp_path / "c")
    assert len(a) == 2 * 600  # 0.2 min x 60 s x 50 Hz per topic
    assert a == b
    assert a != c
    with open_bag(tmp_path / "a") as bag_a, open_bag(tmp_path / "c") as bag_c:
        diff = np.abs(read_commands(bag_a).actions - read_commands(bag_c).actions)
    assert diff.max() > 0.01


def test_simulated_run_is_what_the_bag_holds(tmp_path):
    config = col.CollectConfig(maneuvers=("figure8",), odometry_noise=(0.0, 0.0, 0.0, 0.0), start_time=1234,
                               speed_noise=0.0, steer_noise=0.0)
    run = col.simulate("road", seconds=6.0, seed=1, config=config)
    assert run.stamps_ns[0] == 1234 * 1_000_000_000 and run.stamps_ns.size == 300
    assert [m for m, _, _ in run.segments] == [col.Maneuver.FIGURE8]
    # Without command noise the rate limits hold exactly: 2.5 m/s per s x 0.02 s = 0.05 m/s per step from
    # rest, 1.5 rad/s x 0.02 s = 0.03 rad per step.
    assert run.commands[0, 0] == pytest.approx(0.05) and abs(run.commands[0, 1]) <= 0.03
    assert np.abs(np.diff(run.commands[:, 0])).max() <= 0.05 + 1e-12
    assert np.abs(np.diff(run.commands[:, 1])).max() <= 0.03 + 1e-12
    assert run.commands[-1, 0] > 1.0  # and it does get going
    counts = col.write_bag(run, tmp_path / "bag", custom_data={"optcar.terrain": "road"})
    assert counts == {"/odom": 300, "/optcar/cmd": 300}
    with open_bag(tmp_path / "bag") as bag:
        odom, cmds = read_odometry(bag), read_commands(bag)
    assert_array_equal(odom.states, run.odometry)
    assert_array_equal(cmds.actions, run.commands)
    # Without odometry noise the odometry is the plant's planar state: yaw-only quaternion, z = 0.
    assert_allclose(odom.states[:, [0, 1]], run.planar[:, [0, 1]], atol=1e-12)
    assert_allclose(2.0 * np.arctan2(odom.states[:, 5], odom.states[:, 6]), run.planar[:, 2], atol=1e-9)


# --- the CLI and bad input ------------------------------------------------------------------------------


def test_cli_json_summary_and_plot(tmp_path, capsys):
    out, png = tmp_path / "bag", tmp_path / "drive.png"
    config = tmp_path / "collect.yaml"
    config.write_text("maneuvers: [speed_ramp, steering_sweep]\nspeed_noise: 0.0\n")
    rc = _cli("--terrain", "vegetation_dirt", "--minutes", "0.25", "--out", str(out), "--seed", "2",
              "--max-speed", "3.0", "--config", str(config), "--plot", str(png), "--json")
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["out"] == str(out) and summary["terrain"] == "vegetation_dirt" and summary["seed"] == 2
    assert summary["odom_messages"] == summary["cmd_messages"] == 750  # 0.25 min x 60 s x 50 Hz
    assert summary["seconds"] == pytest.approx(15.0)
    assert summary["top_speed"] == 3.0 and summary["safe_speed"] == pytest.approx(4.9017, abs=1e-4)
    assert summary["max_v_cmd"] <= 3.0 and summary["max_speed"] < 3.0
    assert summary["maneuver_seconds"]["figure8"] == 0.0 and summary["maneuver_seconds"]["random_path"] == 0.0
    assert summary["maneuver_seconds"]["speed_ramp"] > 0.0
    assert png.stat().st_size > 10_000
    with open_bag(out) as bag:
        assert bag.custom_data["optcar.terrain"] == "vegetation_dirt"
        assert json.loads(bag.custom_data["optcar.collect_config"])["speed_noise"] == 0.0


def test_cli_text_summary(tmp_path, capsys):
    assert _cli("--terrain", "cart_pulling", "--minutes", "0.05", "--out", str(tmp_path / "bag")) == 0
    text = capsys.readouterr().out
    assert "150 /odom" in text and "cart_pulling" in text and "maneuver" in text


@pytest.mark.parametrize("argv, words", [
    (["--terrain", "nope", "--minutes", "0.1"], ["terrain", "'nope'"]),
    (["--terrain", "road", "--minutes", "0"], ["minutes"]),
    (["--terrain", "road", "--minutes", "-1"], ["minutes"]),
    (["--terrain", "road", "--minutes", "0.1", "--max-speed", "9"], ["max_speed"]),
    (["--terrain", "road", "--minutes", "0.1", "--seed", "-1"], ["seed"]),
])
def test_bad_input_is_a_value_error_naming_the_field(tmp_path, argv, words):
    out = tmp_path / "bag"
    with pytest.raises(ValueError) as info:
        _cli(*argv, "--out", str(out))
    for word in words:
        assert word in str(info.value)
    assert not out.exists()


def test_existing_out_is_refused(tmp_path):
    out = tmp_path / "bag"
    out.mkdir()
    with pytest.raises(ValueError, match="out .* exists already"):
        _cli("--terrain", "road", "--minutes", "0.1", "--out", str(out))


def test_bad_config_names_the_file_and_field(tmp_path):
    bad = tmp_path / "c.yaml"
    bad.write_text("maneuvers: [donuts]\n")
    with pytest.raises(ValueError, match=r"c\.yaml.*maneuvers"):
        _cli("--terrain", "road", "--out", str(tmp_path / "bag"), "--config", str(bad))
    bad.write_text("ramp_peek: [0.5, 1.0]\n")
    with pytest.raises(ValueError, match="ramp_peek"):
        _cli("--terrain", "road", "--out", str(tmp_path / "bag"), "--config", str(bad))
    with pytest.raises(ValueError, match="ramp_end"):
        col.CollectConfig(ramp_end=(0.0, 0.9))
    assert col.load_collect_config(_write(tmp_path / "ok.yaml", "turn_radius: 6.0\n")).turn_radius == 6.0


def _write(path, text):
    path.write_text(text)
    return path


def test_terrain_file_is_recorded_as_given(tmp_path):
    from optcar_core.dynamics.terrain import load_terrain, save_terrain

    path = tmp_path / "my_grass.yaml"
    save_terrain(load_terrain("wet_grass_slope").replace(name="my_grass", mu=0.3), path)
    summary = col.collect(tmp_path / "bag", terrain=str(path), minutes=0.02, show_progress=False)
    assert summary["terrain"] == str(path) and summary["terrain_name"] == "my_grass"
    # mu 0.3 on the slope: sqrt(10 x 0.7 g (0.3 cos(0.0698) - sin(0.0698))) = sqrt(15.756) = 3.9694.
    assert summary["safe_speed"] == pytest.approx(3.9694, abs=1e-4)
    with open_bag(tmp_path / "bag") as bag:
        assert bag.custom_data["optcar.terrain"] == str(path)   # what load_terrain reads back
        assert bag.custom_data["optcar.terrain_name"] == "my_grass"
        assert load_terrain(bag.custom_data["optcar.terrain"]).mu == 0.3
