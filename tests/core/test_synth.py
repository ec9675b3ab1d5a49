import argparse
import json

import numpy as np
import pytest
from numpy.testing import assert_allclose

from optcar_core import synth
from optcar_core.commands import synth as synth_command
from optcar_core.data.store import open_corpus
from optcar_core.dynamics import dbm

SMALL = synth.SynthConfig(windows=400, seconds=2.0, history=20, horizon=10)  # 100 states, 70 windows each


def params_file(tmp_path, name, **changes):
    path = tmp_path / f"{name}.yaml"
    dbm.save_params(dbm.load_params().replace(**changes), path)
    return path


def test_trajectory_count_follows_the_window_budget():
    # The paper's default: 10 s at 0.02 s is 500 states, 500 - (250 + 50) = 200 windows each, so
    # 400K windows over four terrains is 400000 / (4 * 200) = 500 rollouts per terrain.
    cfg = synth.SynthConfig()
    assert (cfg.steps, cfg.windows_per_trajectory, cfg.trajectories_per_terrain(4)) == (500, 200, 500)
    # 400 windows over 2 terrains at 70 windows a rollout: ceil(400 / 140) = 3 per terrain.
    assert SMALL.trajectories_per_terrain(2) == 3
    with pytest.raises(ValueError, match="no window would fit"):
        synth.SynthConfig(seconds=5.0)  # 250 states <= 300


def test_commands_stay_in_range_with_the_paper_velocity_noise():
    cfg = synth.SynthConfig(seconds=20.0)
    commands = synth.synth_commands(400, cfg, np.random.default_rng(0))
    v, steer = commands.actions[..., 0], commands.actions[..., 1]
    assert v.min() >= -2.0 and v.max() <= 8.0
    assert np.abs(steer).max() <= 0.41
    assert v.min() < -1.0 and v.max() > 7.5 and np.abs(steer).max() > 0.4  # the whole box is used
    # The noise is white N(0, 0.2^2) on the Bézier profile, clipped at the limits: away from them
    # the deviation's standard deviation is 0.2 and its lag-1 autocorrelation 0.
    clean = commands.profile.speed
    inside = (clean > -1.0) & (clean < 7.0)
    noise = (v - clean)[inside]
    assert_allclose(noise.std(), 0.2, rtol=0.02)
    assert abs(noise.mean()) < 0.005
    d = v - clean
    both = inside[:, 1:] & inside[:, :-1]
    assert abs(np.corrcoef(d[:, 1:][both], d[:, :-1][both])[0, 1]) < 0.02


def test_rollouts_follow_the_identified_dbm(tmp_path):
    """The stored states are the DBM's own rollout: re-integrating each stored step reproduces the next."""
    params = dbm.load_params().replace(cornering_stiffness_front=250.0, drive_constant=18.0)
    states, actions = synth.rollouts(params, 5, SMALL, np.random.default_rng(3))
    assert states.shape == (5, 100, 13) and actions.shape == (5, 100, 2)
    x = dbm.from_state13(states[:, :-1])
    # v_w is not in the 13-D state; it starts equal to v_long and follows its own filter, so
    # compare the observable part one step ahead from a rollout that carries v_w along.
    again = dbm.rollout(np.concatenate([x[:, 0, :6], states[:, 0, 7:8]], -1), actions[:, :-1], params, 0.02)
    assert_allclose(dbm.to_state13(again), states[:, 1:], atol=1e-9)
    assert_allclose(states[:, 0, 7], actions[:, 0, 0])  # starts rolling at the first command's speed


def test_a_delayed_rollout_is_the_dbm_under_the_commands_sent_d_steps_earlier():
    """With delay_steps = 3 the recorded commands are those sent; the state follows the command of 3
    steps before (the first one held until then): the same seed without delay, whose commands are
    the same draw, is that rollout under the shifted commands."""
    params = dbm.load_params()
    states, actions = synth.rollouts(params, 4, SMALL, np.random.default_rng(7), delay_steps=3)
    _, same = synth.rollouts(params, 4, SMALL, np.random.default_rng(7))
    assert_allclose(actions, same)  # the delay changes what acts, not what is recorded
    acting = np.concatenate([np.repeat(actions[:, :1], 3, 1), actions[:, :-3]], 1)
    x0 = dbm.from_state13(states[:, 0])
    x0 = np.concatenate([x0[:, :6], states[:, 0, 7:8]], -1)  # v_w = v_long: rolling
    again = dbm.rollout(x0, acting[:, :-1], params, 0.02)
    assert_allclose(dbm.to_state13(again), states[:, 1:], atol=1e-9)
    # and it differs from the undelayed rollout of the same commands
    undelayed, _ = synth.rollouts(params, 4, SMALL, np.random.default_rng(7))
    assert np.abs(undelayed[:, 20:, 12] - states[:, 20:, 12]).max() > 1e-3


def test_synthesise_writes_a_labelled_deterministic_corpus(tmp_path):
    terrains = synth.parse_params([f"road={params_file(tmp_path, 'a')}",
                                   str(params_file(tmp_path, 'grass', cornering_stiffness_rear=200.0))])
    assert [t.terrain for t in terrains] == ["road", "grass"]
    one = synth.synthesise(tmp_path / "one", terrains, config=SMALL, seed=4, show_progress=False)
    two = synth.synthesise(tmp_path / "two", terrains, config=SMALL, seed=4, show_progress=False)
    other = synth.synthesise(tmp_path / "three", terrains, config=SMALL, seed=5, show_progress=False)
    assert one["manifest_hash"] == two["manifest_hash"] != other["manifest_hash"]
    corpus = open_corpus(tmp_path / "one")
    assert corpus.n_trajectories == 6 and corpus.steps == 100 and one["windows"] == 6 * 70
    assert corpus.manifest["metadata"]["generator"] == synth.GENERATOR
    assert list(corpus.labels("terrain")) == ["road"] * 3 + ["grass"] * 3
    assert set(corpus.labels("model")) == {"synthetic"}
    assert set(one["coverage"]) == {"road", "grass"}


def test_cli_summary_and_bad_params(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    synth_command.add_arguments(parser)
    path = params_file(tmp_path, "road")
    assert synth_command.run(parser.parse_args(["--params", str(path), "--out", str(tmp_path / "c"), "--windows",
                                                "100", "--seconds", "2", "--history", "20", "--horizon", "10",
                                                "--no-progress", "--plot", str(tmp_path / "c.png"), "--json"])) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["trajectories"] == 2 and (tmp_path / "c.png").stat().st_size > 0
    with pytest.raises(ValueError, match="missing.yaml"):
        synth.parse_params([str(tmp_path / "missing.yaml")])
    (tmp_path / "bad.yaml").write_text("mass: -1\n")
    with pytest.raises(ValueError, match="bad.yaml"):
        synth.parse_params([str(tmp_path / "bad.yaml")])
    with pytest.raises(ValueError, match="twice"):
        synth.parse_params([str(path), f"road={path}"])


def test_cli_delay_steps_reaches_the_corpus_and_a_bad_one_is_refused(tmp_path, capsys):
    from optcar_core.config import ConfigError

    parser = argparse.ArgumentParser()
    synth_command.add_arguments(parser)
    path = params_file(tmp_path, "road")
    base = ["--params", str(path), "--windows", "100", "--seconds", "2", "--history", "20", "--horizon", "10",
            "--no-progress", "--json"]
    assert synth_command.run(parser.parse_args(base + ["--out", str(tmp_path / "c"), "--delay-steps", "4"])) == 0
    assert open_corpus(tmp_path / "c").metadata["params"]["road"]["delay_steps"] == 4
    with pytest.raises(ConfigError, match=r"road\.yaml must be in \[0, 100\) steps, got -1"):
        synth_command.run(parser.parse_args(base + ["--out", str(tmp_path / "d"), "--delay-steps", "-1"]))
    # without --delay-steps, each file's own delay (sysid writes it)
    dbm.save_params(dbm.load_params(), path, delay_steps=3)
    assert synth_command.run(parser.parse_args(base + ["--out", str(tmp_path / "e")])) == 0
    assert open_corpus(tmp_path / "e").metadata["params"]["road"]["delay_steps"] == 3


def test_the_envelope_narrows_the_steering_where_a_turn_would_leave_it():
    # The target car: L = 0.27 + 0.27 = 0.54 m, steer_max 0.41 rad. With a 3 m/s^2 limit:
    # at 6 m/s tan(delta_lim) = 0.54 * 3 / 36 = 0.045, delta_lim = 0.04497 rad, so the steering is
    # scaled by 0.04497 / 0.41 = 0.1097; at 1 m/s tan(delta_lim) = 1.62 (delta_lim 1.018 rad), beyond
    # steer_max: unchanged.
    params = dbm.load_params()
    commands = np.array([[[6.0, 0.41], [6.0, -0.2], [1.0, 0.41], [-1.0, -0.3]]])
    speed = np.abs(commands[..., 0])
    out = synth.within_envelope(commands, speed, params, 3.0)
    assert_allclose(out[0, :, 1], [0.41 * 0.10968, -0.2 * 0.10968, 0.41, -0.3], rtol=1e-4)
    assert_allclose(out[..., 0], commands[..., 0])  # the speeds untouched
    assert_allclose(commands[0, 0], [6.0, 0.41])  # and the input not changed in place


def test_envelope_rollouts_stay_near_the_data_envelope(tmp_path):
    """The paper's steering turns the DBM at over 1 g at speed; within a 4 m/s^2 envelope the rollouts'
    lateral acceleration |v_long r| stays below about it (a kinematic bound: the DBM's slip lets it
    differ a little) and still uses it, while the speeds keep their range."""
    cfg = synth.SynthConfig(windows=4000, seconds=8.0, history=100, horizon=50)
    params = dbm.load_params()
    free, _ = synth.rollouts(params, 40, cfg, np.random.default_rng(1))
    kept, actions = synth.rollouts(params, 40, synth.SynthConfig(**{**cfg.__dict__, "envelope_factor": 1.0}),
                                   np.random.default_rng(1), lateral_envelope=4.0)
    lateral = lambda s: np.abs(s[..., 7] * s[..., 12])  # noqa: E731 - |v_long r| of 13-D states
    assert np.quantile(lateral(free), 0.99) > 10.0
    assert 1.5 < np.quantile(lateral(kept), 0.99) and lateral(kept).max() < 4.0 * 1.1
    assert np.abs(kept[..., 7]).max() > 6.0  # still fast
    with pytest.raises(ValueError, match="lateral_envelope"):
        synth.rollouts(params, 2, synth.SynthConfig(**{**cfg.__dict__, "envelope_factor": 1.0}),
                       np.random.default_rng(1))
    with pytest.raises(ValueError, match="envelope_factor must be None or a positive number"):
        synth.SynthConfig(envelope_factor=0.0)


def test_synthesise_with_an_envelope_needs_it_in_every_file(tmp_path):
    with_it, without = tmp_path / "road.yaml", params_file(tmp_path, "grass")
    dbm.save_params(dbm.load_params(), with_it, lateral_envelope=5.0)
    cfg = synth.SynthConfig(windows=400, seconds=2.0, history=20, horizon=10, envelope_factor=1.2)
    terrains = synth.parse_params([str(with_it), str(without)])
    assert [t.lateral_envelope for t in terrains] == [5.0, None]
    with pytest.raises(ValueError, match=r"grass\.yaml has none"):
        synth.synthesise(tmp_path / "out", terrains, config=cfg, show_progress=False)
    summary = synth.synthesise(tmp_path / "out", terrains[:1], config=cfg, show_progress=False)
    assert open_corpus(tmp_path / "out").metadata["params"]["road"]["lateral_envelope"] == 5.0
    assert summary["trajectories"] == 6
