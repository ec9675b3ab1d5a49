"""optcar sysid: the DBM identified from one-step transitions (optcar_core/sysid.py)."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import yaml
from numpy.testing import assert_allclose

from optcar_core import sysid
from optcar_core.bags import BagWriter, command_msg, odometry_msg
from optcar_core.commands import sysid as sysid_command
from optcar_core.data.drivers import SpeedProfileConfig, SteeringWalkConfig, random_commands
from optcar_core.data.from_bag import ToDatasetConfig, bags_to_dataset
from optcar_core.data.store import CorpusWriter
from optcar_core.dynamics import dbm, plant
from optcar_core.sysid import IDENTIFIED_PARAMS, SysIdConfig

DT = 0.02
PRIOR = dbm.load_params("target")
# Every identified parameter moved away from the prior (factors in IDENTIFIED_PARAMS order).
FACTORS = (1.3, 0.75, 1.2, 0.8, 1.4, 0.7)
TRUE = PRIOR.replace(**{name: getattr(PRIOR, name) * f for name, f in zip(IDENTIFIED_PARAMS, FACTORS)})


def _commands(n: int, steps: int, seed: int) -> np.ndarray:
    """Forward driving with rich excitation: Bézier speeds in [0, 6] m/s plus noise, steering walks to ±0.41."""
    return random_commands(n, steps, dt=DT, generator=np.random.default_rng(seed),
                           speed=SpeedProfileConfig(v_min=0.0, v_max=6.0, reverse_prob=0.0),
                           steering=SteeringWalkConfig(steer_max=0.41)).actions


def _dbm_drive(params, n: int, steps: int, seed: int = 0, delay: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` segments of ``steps`` states of the DBM itself from rest (``v_w = v_long = 0``); with ``delay``
    the command recorded at step k acts from step k + delay (the first one held before it)."""
    actions = _commands(n, steps, seed)
    acting = np.concatenate([np.repeat(actions[:, :1], delay, 1), actions[:, :steps - delay]], 1)
    x0 = np.zeros((n, 7))
    x = np.concatenate([x0[:, None], dbm.rollout(x0, acting[:, :-1], params, DT)], 1)
    states = dbm.to_state13(x)
    return [(states[i], actions[i]) for i in range(n)]


def _plant_drive(p: plant.TerrainPlant, n: int = 4, steps: int = 1500) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` segments of ``steps`` observed states of the terrain plant under random forward driving."""
    actions = random_commands(n, steps, dt=DT, generator=np.random.default_rng(0),
                              speed=SpeedProfileConfig(v_min=0.0, v_max=5.0, reverse_prob=0.0),
                              steering=SteeringWalkConfig(steer_max=0.41, step_std=(0.005, 0.02))).actions
    x0 = p.initial_state((n,))
    states = p.observe(np.concatenate([x0[:, None], p.rollout(x0, actions[:, :-1])], 1))
    return [(states[i], actions[i]) for i in range(n)]


def _values(params) -> np.ndarray:
    return np.array([getattr(params, name) for name in IDENTIFIED_PARAMS])


@pytest.fixture(scope="module")
def drive():
    # 6 segments of 50 s: 5 minutes.
    return _dbm_drive(TRUE, 6, 2500)


# --- the wheel speed -------------------------------------------------------------------------------------


def test_wheel_filter_coefficient_by_hand():
    # T_w = 0.25 s, dt = 0.02 s: h = 0.08, a = 1 - 0.08 + 0.0032 - 0.000085333 + 0.0000017067 = 0.9231163733,
    # close to exp(-0.08) = 0.9231163464 (RK4 is fourth order).
    assert_allclose(sysid.wheel_filter_coefficient(0.25, DT), 0.9231163733, rtol=1e-9)
    assert_allclose(sysid.wheel_filter_coefficient(0.25, DT), math.exp(-0.08), rtol=1e-7)


@pytest.mark.parametrize("wheel_time_constant", [0.05, 0.25, 0.9])
def test_wheel_speed_reconstruction_matches_dbm_step(wheel_time_constant):
    params = TRUE.replace(wheel_time_constant=wheel_time_constant)
    rng = np.random.default_rng(1)
    steps, n = 300, 3
    actions = _commands(n, steps, 2)
    actions[0, 100:140, 0] = 12.0      # above wheel_speed_max: the filter must see the clipped command
    actions[1, 50:90, 0] = -5.0        # below wheel_speed_min
    x = np.zeros((n, 7))
    x[:, 3] = rng.uniform(0.0, 3.0, n)
    x[:, 6] = x[:, 3]                  # v_w[0] = v_long[0], as the reconstruction assumes
    v0 = x[:, 6].copy()
    wheel = [x[:, 6]]
    for k in range(steps - 1):
        x = dbm.step(x, actions[:, k], params, DT)
        wheel.append(x[:, 6])
    assert_allclose(sysid.wheel_speeds(actions[:, :, 0], v0, params, DT), np.stack(wheel, 1), atol=1e-9, rtol=0)


# --- transitions ----------------------------------------------------------------------------------------


def test_burn_in_and_low_speed_transitions_are_left_out():
    # v_long = 0.01 k for k = 0..199: min(|v_k|, |v_k+1|) >= 0.3 from k = 30, the burn-in (1 s = 50 steps) from
    # k = 50, and the last transition is k = 198: 149 transitions, all used for the fit (no hold-out).
    L = 200
    v = 0.01 * np.arange(L)
    planar = [np.cumsum(v) * DT, np.zeros(L), np.zeros(L), v, np.zeros(L), np.zeros(L)]
    states = dbm.to_state13(np.stack(planar + [v], -1))
    actions = np.stack([v, np.zeros(L)], -1)
    tr = sysid.transitions([(states, actions)], SysIdConfig(holdout_every=0))
    assert tr.usable.sum() == 149 and tr.fit.sum() == 149 and tr.evaluated_on == "fit"
    assert np.flatnonzero(tr.fit[0]).tolist() == list(range(50, 199))
    tr = sysid.transitions([(states, actions)], SysIdConfig(holdout_every=0, min_speed=0.9))
    assert np.flatnonzero(tr.fit[0]).tolist() == list(range(90, 199))


def test_every_fifth_block_is_held_out(drive):
    tr = sysid.transitions(drive, SysIdConfig())
    assert tr.evaluated_on == "held-out"
    assert not (tr.fit & tr.evaluation).any()
    # 5-s blocks counted over the 300 s recording, every 5th held out: about a fifth of the transitions.
    assert 0.15 < tr.evaluation.sum() / tr.usable.sum() < 0.25
    # Open-loop starts: every 10th step after the burn-in whose 50-step window lies in one held-out block.
    seg, k = tr.starts
    assert len(seg) > 50 and np.all((k - 50) % 10 == 0) and np.all(k + 50 <= tr.lengths[seg] - 1)
    offset = seg * 2499  # transitions before segment i (each has 2500 states)
    first, last = ((offset + k) * DT) // 5.0, ((offset + k + 49) * DT) // 5.0
    assert np.all(first % 5 == 4) and np.all(last == first)


# --- identification -------------------------------------------------------------------------------------


def test_identify_recovers_known_parameters(drive):
    result = sysid.identify(drive, PRIOR, SysIdConfig(), source="dbm drive")
    assert_allclose(_values(result.params), _values(TRUE), rtol=0.01)
    # The fixed fields stay the prior's.
    for name in ("mass", "yaw_inertia", "l_f", "l_r", "steer_max", "wheel_speed_min", "wheel_speed_max"):
        assert getattr(result.params, name) == getattr(PRIOR, name)
    assert result.converged and result.warnings == [] and result.at_bound == []
    assert result.evaluated_on == "held-out" and result.transitions > 9000
    # The data are the model's own: the fit predicts them exactly, the prior does not.
    for metric in sysid.ONE_STEP_METRICS:
        assert result.one_step_rmse_after[metric] < 1e-6 * result.one_step_rmse_before[metric] + 1e-12
    for metric in sysid.OPEN_LOOP_METRICS:
        assert result.open_loop_rmse_before[metric] > 0.01 and result.open_loop_rmse_after[metric] < 1e-6
    assert result.cost_after < 1e-12 * result.cost_before
    d = json.loads(json.dumps(result.as_dict()))
    assert d["identified"]["drive_constant"]["fit"] == pytest.approx(TRUE.drive_constant, rel=0.01)
    assert d["transitions"] == result.transitions and d["config"]["loss"] == "linear"
    # No delay in the DBM's own data: of the delays 0..8 tried, 0 predicts best (exactly), the others do not.
    assert result.delay_steps == 0 and d["delay_steps"] == 0
    assert [delay for delay, _ in result.delay_search] == list(range(9))
    errors = dict(result.delay_search)
    assert errors[0] < 1e-6 and min(errors[k] for k in range(1, 9)) > 1e-3
    # The envelope: the 99th percentile of |v_long r| at the start of every usable transition (the
    # first second of each segment and the slow ones out), whatever the delay.
    a_lat = []
    for states, _ in drive:
        v, r = states[50:-1, 7], states[50:-1, 12]
        keep = np.minimum(np.abs(v), np.abs(states[51:, 7])) >= 0.3
        a_lat.append(np.abs(v * r)[keep])
    assert result.lateral_envelope == pytest.approx(np.quantile(np.concatenate(a_lat), 0.99), rel=1e-9)
    assert d["lateral_envelope"] == result.lateral_envelope > 1.0


def test_identify_finds_a_command_delay_and_the_parameters_behind_it():
    """Commands that act 3 steps (60 ms) after they are recorded: the search finds 3 and the true
    parameters; a fit that assumes no delay is off, its steering acting too soon (what a fit of a
    real car's transport delay and servo lag without the delay does)."""
    delayed = _dbm_drive(TRUE, 4, 2500, seed=5, delay=3)
    found = sysid.identify(delayed, PRIOR, SysIdConfig(max_delay_steps=5))
    assert found.delay_steps == 3 and [d for d, _ in found.delay_search] == list(range(6))
    assert_allclose(_values(found.params), _values(TRUE), rtol=0.01)
    assert found.open_loop_rmse_after["position"] < 1e-6
    ignored = sysid.identify(delayed, PRIOR, SysIdConfig(delay_steps=0))
    assert ignored.delay_steps == 0 and ignored.delay_search == ()
    assert ignored.open_loop_rmse_after["position"] > 100 * found.open_loop_rmse_after["position"] + 1e-3
    assert np.abs(_values(ignored.params) / _values(TRUE) - 1.0).max() > 0.05
    assert "command delay: 3 steps (0.060 s; identified" in sysid.params_header(found)
    assert "command delay: 0 steps (0.000 s; given)" in sysid.params_header(ignored)


def test_the_delay_must_lie_within_the_burn_in():
    # burn-in 1 s = 50 steps: a command delayed more than that is not in every fit transition
    with pytest.raises(ValueError, match="SysIdConfig.delay_steps = 51 must not exceed the burn-in"):
        SysIdConfig(delay_steps=51)
    with pytest.raises(ValueError, match="SysIdConfig.max_delay_steps = 20 must not exceed"):
        SysIdConfig(burn_in_s=0.2, max_delay_steps=20)
    with pytest.raises(ValueError, match="SysIdConfig.delay_steps must be an integer >= 0"):
        SysIdConfig(delay_steps=-1)


def test_robust_losses_resist_odometry_glitches(drive):
    # Kick 0.5 % of the v_long samples by 1 m/s. Plain least squares is pulled far off (the drag
    # coefficient, whose force is smallest, most: by more than 100 %); the robust losses stay close.
    rng = np.random.default_rng(3)
    glitched = []
    for states, actions in drive:
        states = states.copy()
        states[rng.random(len(states)) < 0.005, 7] += 1.0
        glitched.append((states, actions))

    def worst(loss: str) -> float:
        result = sysid.identify(glitched, PRIOR, SysIdConfig(loss=loss, delay_steps=0))
        return float(np.abs(_values(result.params) / _values(TRUE) - 1.0).max())

    plain, soft, cauchy = worst("linear"), worst("soft_l1"), worst("cauchy")
    assert plain > 1.0 and soft < 0.25 * plain and cauchy < 0.1


def test_too_little_data_warns_and_too_few_transitions_raise():
    short = _dbm_drive(TRUE, 1, 1000)  # 20 s: 950 transitions after the burn-in, fewer at standstill
    result = sysid.identify(short, PRIOR, SysIdConfig(holdout_every=0), source="short drive")
    assert any(w.startswith("too little data") and "short drive" in w for w in result.warnings)
    assert result.evaluated_on == "fit" and 250 <= result.transitions < 3000
    with pytest.raises(ValueError, match="tiny drive: only .* usable transitions"):
        sysid.identify(_dbm_drive(TRUE, 1, 150), PRIOR, SysIdConfig(), source="tiny drive")


def test_max_nfev_one_is_not_converged(drive):
    result = sysid.identify(drive, PRIOR, SysIdConfig(max_nfev=1, delay_steps=0))
    assert not result.converged and result.status == 0 and result.nfev == 1
    assert any("did not converge" in w for w in result.warnings)


def test_a_box_that_excludes_the_true_value_ends_at_its_bound(drive):
    # True drive_constant = 0.75 * 25 = 18.75 N s/m, the box starts at 20. The prior here is the truth, so
    # the fit (pushed to the bound) is also worse than the prior in open loop.
    bounds = sysid.ParamBounds(drive_constant=(20.0, 500.0))
    result = sysid.identify(drive, TRUE, SysIdConfig(bounds=bounds, delay_steps=0))
    assert "drive_constant" in result.at_bound
    assert result.params.drive_constant == pytest.approx(20.0, rel=1e-3)
    assert any("drive_constant" in w and "lower bound 20" in w for w in result.warnings)
    assert any(w.startswith("the fit is worse than the prior") for w in result.warnings)


def test_rmse_after_is_at_most_before_on_terrain_plant_data():
    # 2 minutes of random driving on wet grass on a slope: tires of lower stiffness and saturating, more
    # rolling resistance, a servo lag and a command delay that the DBM does not have.
    result = sysid.identify(_plant_drive(plant.TerrainPlant(terrain="wet_grass_slope")), PRIOR, SysIdConfig())
    assert result.evaluated_on == "held-out"
    for metric in sysid.ONE_STEP_METRICS:
        assert result.one_step_rmse_after[metric] <= result.one_step_rmse_before[metric], metric
    for metric in sysid.OPEN_LOOP_METRICS:
        assert result.open_loop_rmse_after[metric] <= result.open_loop_rmse_before[metric], metric
    # The softer turf: both cornering stiffnesses come out below the road prior.
    assert result.params.cornering_stiffness_front < PRIOR.cornering_stiffness_front
    assert result.params.cornering_stiffness_rear < PRIOR.cornering_stiffness_rear


def test_the_delay_found_on_road_plant_data_is_the_plants():
    """On the road, where the DBM's form fits the plant, the search finds a delay between the plant's
    transport delay (2 steps) and that plus its servo lag (0.05 s, 2.5 steps), and the delayed fit
    predicts 1-s positions far better than one with none. (On wet grass and slope the unmodelled slope
    dominates the open-loop error, and the search there is not a measure of the delay.)"""
    p = plant.TerrainPlant(terrain="road")
    result = sysid.identify(_plant_drive(p), PRIOR, SysIdConfig())
    lag = math.ceil(p.vehicle.steer_time_constant / DT)
    assert p.vehicle.delay_steps <= result.delay_steps <= p.vehicle.delay_steps + lag
    errors = dict(result.delay_search)
    assert errors[result.delay_steps] < 0.5 * errors[0]


def test_config_checks_name_the_field():
    with pytest.raises(ValueError, match="SysIdConfig.loss"):
        SysIdConfig(loss="l2")
    with pytest.raises(ValueError, match="ParamBounds.drag_coefficient"):
        sysid.ParamBounds(drag_coefficient=(1.0, 0.5))
    with pytest.raises(ValueError, match="SysIdConfig.holdout_every"):
        SysIdConfig(holdout_every=1)


# --- data -----------------------------------------------------------------------------------------------


def _write_bag(path, segment, t0: float = 10.0):
    """50 Hz odometry on the grid and each command stamped 1 ms before the state it applies from."""
    states, actions = segment
    records = []
    for k, (s, a) in enumerate(zip(states, actions)):
        t = t0 + k * DT
        records.append((t, "/odom", "nav_msgs/msg/Odometry", odometry_msg(t, s)))
        records.append((t - 0.001, "/optcar/cmd", "sensor_msgs/msg/JointState", command_msg(t - 0.001, *a)))
    records.sort(key=lambda r: r[0])
    with BagWriter(path) as w:
        for t, topic, msgtype, msg in records:
            w.add(topic, msgtype, int(round(t * 1e9)), msg)
    return path


def test_bags_and_bag_converted_corpora_give_the_recorded_segment(tmp_path):
    segment = _dbm_drive(TRUE, 1, 1500, seed=5)[0]  # 30 s
    bag = _write_bag(tmp_path / "drive", segment)
    (from_bag,) = sysid.load_segments([bag])
    # Every grid state has its command (stamped 1 ms earlier): one segment, the whole drive.
    assert from_bag.states.shape == segment[0].shape
    assert_allclose(from_bag.states, segment[0], atol=1e-6)
    assert_allclose(from_bag.actions[:-1], segment[1][:-1], atol=1e-12)
    # bag to-dataset cuts it into overlapping pieces of 500 states; load_segments joins them back.
    corpus = tmp_path / "corpus"
    bags_to_dataset([bag], corpus, terrain="grass", config=ToDatasetConfig(), show_progress=False)
    (joined,) = sysid.load_segments([corpus], terrain="grass")
    assert_allclose(joined.states, segment[0], atol=1e-5)
    assert_allclose(joined.actions[:-1], segment[1][:-1], atol=1e-6)
    with pytest.raises(ValueError, match="no trajectory with terrain 'road'"):
        sysid.load_segments([corpus], terrain="road")


def test_unknown_or_missing_data_paths_are_named(tmp_path):
    with pytest.raises(ValueError, match="nosuchbag"):
        sysid.load_segments([tmp_path / "nosuchbag"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty: neither a rosbag2 bag"):
        sysid.load_segments([tmp_path / "empty"])


# --- CLI ------------------------------------------------------------------------------------------------


def _parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="optcar sysid")
    sysid_command.add_arguments(parser)
    return parser.parse_args(list(argv))


def _write_corpus(path, segments):
    states = np.stack([s for s, _ in segments]).astype(np.float32)
    actions = np.stack([a for _, a in segments]).astype(np.float32)
    with CorpusWriter(path, metadata={"dt": DT}) as w:
        w.add(states, actions, labels={"terrain": ["grass"] * len(segments)})
    return path


def test_cli_writes_params_that_load_back(tmp_path, capsys, drive):
    corpus = _write_corpus(tmp_path / "corpus", drive[:4])  # 200 s, stored as float32
    out, png = tmp_path / "out" / "grass.yaml", tmp_path / "fit.png"
    code = sysid_command.run(_parse("--data", str(corpus), "--vehicle", "target", "--out", str(out), "--plot", str(png),
                            "--no-progress", "--json"))
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["command"] == "sysid" and summary["converged"] and summary["warnings"] == []
    assert summary["out"] == str(out) and summary["data"] == [str(corpus)]
    loaded = dbm.load_params(out)
    assert_allclose(_values(loaded), _values(TRUE), rtol=0.01)
    assert loaded.mass == PRIOR.mass and loaded.l_f == PRIOR.l_f
    assert_allclose(_values(loaded), [summary["identified"][n]["fit"] for n in IDENTIFIED_PARAMS], rtol=1e-12)
    header = [line for line in out.read_text().splitlines() if line.startswith("#")]
    text = "\n".join(header)
    assert f"data: {corpus}" in text and "one-step RMSE (prior -> fit)" in text and "warnings: none" in text
    # the data's envelope travels beside the parameters (optcar synth reads it)
    assert summary["lateral_envelope"] > 1.0
    assert dbm.load_identified(out).lateral_envelope == pytest.approx(summary["lateral_envelope"])
    assert "lateral-acceleration envelope of the data" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_config_file_and_flags(tmp_path, capsys, drive):
    corpus = _write_corpus(tmp_path / "corpus", drive[:2])
    config = tmp_path / "sysid.yaml"
    config.write_text("min_speed: 0.5\nloss: huber\nbounds:\n  drive_constant: [1.0, 100.0]\n")
    out = tmp_path / "p.yaml"
    sysid_command.run(_parse("--data", str(corpus), "--out", str(out), "--config", str(config), "--loss", "cauchy",
                     "--f-scale", "2.0", "--max-nfev", "3", "--no-progress", "--json"))
    captured = capsys.readouterr()
    summary = json.loads(captured.out.strip().splitlines()[-1])
    c = summary["config"]
    assert c["min_speed"] == 0.5 and c["loss"] == "cauchy" and c["f_scale"] == 2.0 and c["max_nfev"] == 3
    assert c["bounds"]["drive_constant"] == [1.0, 100.0]
    assert not summary["converged"] and "optcar sysid: warning: least_squares did not converge" in captured.err
    assert "warning: least_squares did not converge" in out.read_text()
    # The text summary (no --json) lists the parameters and the errors.
    sysid_command.run(_parse("--data", str(corpus), "--out", str(out), "--no-progress"))
    text = capsys.readouterr().out
    assert "cornering_stiffness_rear" in text and "1-s open-loop position" in text
    assert yaml.safe_load(out.read_text())["drive_constant"] == pytest.approx(TRUE.drive_constant, rel=0.01)


def test_cli_missing_data_path_is_a_value_error_naming_it(tmp_path):
    missing = tmp_path / "no_such_corpus"
    with pytest.raises(ValueError, match="no_such_corpus"):
        sysid_command.run(_parse("--data", str(missing), "--out", str(tmp_path / "p.yaml"), "--no-progress"))
    assert not (tmp_path / "p.yaml").exists()
