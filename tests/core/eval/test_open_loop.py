import json
import math

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from optcar_core import cli
from optcar_core.config import record_to_mapping
from optcar_core.data.store import CorpusError, open_corpus
from optcar_core.data.windows import WindowIndex, make_windows, window_targets
from optcar_core.eval.open_loop import evaluate_models, evaluate_open_loop, format_report, select_windows
from optcar_core.geometry import integrate
from optcar_core.models.checkpoint import CheckpointError, save_checkpoint
from optcar_core.models.fkd import FKD, FKDConfig, Prediction, build_model, compute_normalisation
from optcar_core.train import TrainConfig, evaluate

N_TRAJ, STEPS = 24, 60
TINY = dict(d_model=16, ff=32, heads=2, encoder_layers=1, decoder_layers=1)
A_CFG = FKDConfig(arch="optcar", history=12, horizon=10, **TINY)  # sets the windows: M = 12, N = 10
B_CFG = FKDConfig(arch="anycar", history=8, horizon=6, **TINY)
# M + N + 1 = 23 states per window, stride 1: 60 - 23 + 1 = 38 windows per trajectory, 24 * 38 = 912 in all.
WINDOWS_PER_TRAJ = STEPS - (12 + 10 + 1) + 1


@pytest.fixture(scope="module")
def corpus_path(tmp_path_factory, write_dbm_corpus):
    """24 DBM trajectories at 0.5 .. 7.5 m/s under random-walk commands, labelled by a made-up terrain."""
    rng = np.random.default_rng(1)
    x = np.zeros((N_TRAJ, 7))
    x[:, 2] = rng.uniform(-3, 3, N_TRAJ)
    x[:, 3] = x[:, 6] = np.linspace(0.5, 7.5, N_TRAJ)
    actions = np.zeros((N_TRAJ, STEPS, 2))
    actions[..., 0] = x[:, 3:4] + np.cumsum(rng.normal(0, 0.05, (N_TRAJ, STEPS)), 1)
    actions[..., 1] = np.clip(np.cumsum(rng.normal(0, 0.03, (N_TRAJ, STEPS)), 1), -0.41, 0.41)
    return write_dbm_corpus(tmp_path_factory.mktemp("corpus") / "dbm", x, actions,
                            {"model": ["dbm"] * N_TRAJ, "terrain": ["road", "grass"] * (N_TRAJ // 2)})


def _save(path, cfg, corpus, *, manifest_hash, seed):
    torch.manual_seed(seed)
    model = build_model(cfg)
    w = make_windows(corpus, WindowIndex(corpus, history=cfg.history, horizon=cfg.horizon, stride=7), np.arange(40))
    model.set_normalisation(compute_normalisation(w.history_states, w.history_actions, w.current_state,
                                                  w.future_actions, w.target_dp, w.target_dq))
    meta = {"data_manifest_hash": manifest_hash,
            "train_config": record_to_mapping(TrainConfig(model=cfg, val_fraction=0.25, seed=3)), "epochs": 1}
    return save_checkpoint(path, model, metadata=meta)


@pytest.fixture(scope="module")
def checkpoints(corpus_path, tmp_path_factory):
    corpus = open_corpus(corpus_path)
    d = tmp_path_factory.mktemp("ckpt")
    a = _save(d / "a_optcar.pt", A_CFG, corpus, manifest_hash=corpus.manifest_hash, seed=0)
    b = _save(d / "b_anycar.pt", B_CFG, corpus, manifest_hash="another-corpus", seed=1)
    return a, b


def _without_timing(summary):
    return {k: v for k, v in summary.items() if k not in ("seconds", "windows_per_s")}


def test_structure_counts_and_side_by_side(corpus_path, checkpoints):
    s = evaluate_open_loop(checkpoints, corpus_path, horizons=(5, 10), stride=1, max_windows=0, device="cpu",
                           by_label=["terrain"])
    assert s["windows"] == s["windows_available"] == N_TRAJ * WINDOWS_PER_TRAJ == 912
    assert (s["history"], s["horizon"], s["trajectories"]) == (12, 10, N_TRAJ)
    a, b = s["checkpoints"]
    assert (a["name"], a["arch"], b["name"], b["arch"]) == ("a_optcar", "optcar", "b_anycar", "anycar")
    assert (a["data_match"], b["data_match"]) == (True, False)
    # B predicts 6 steps, so of the asked horizons only 5 fits.
    assert a["horizons"] == [5, 10] and b["horizons"] == [5]
    assert set(a["overall"]) == {"count"} | {f"{e}_{h}" for e in ("ade_pos", "fde_pos", "ade_yaw", "fde_yaw")
                                             for h in (5, 10)}
    for r in (a, b):
        assert r["overall"]["count"] == 912
        bins = r["speed_bins"]
        assert [(x["low"], x["high"]) for x in bins] == [(0, 2), (2, 4), (4, 6), (6, math.inf)]
        assert sum(x["count"] for x in bins) == 912
        assert all(x["count"] > 0 for x in bins)  # speeds span 0.5 .. 7.5 m/s
        # 12 trajectories of each terrain, 38 windows each
        assert {v: g["count"] for v, g in r["labels"]["terrain"].items()} == {"grass": 456, "road": 456}
        # the overall mean is the count-weighted mean of the bin means
        weighted = sum(x["count"] * x["ade_pos_5"] for x in bins) / 912
        assert_allclose(weighted, r["overall"]["ade_pos_5"], rtol=1e-9)
        assert 0 < r["overall"]["ade_pos_5"] <= r["overall"].get("ade_pos_10", np.inf)


def test_twice_gives_identical_numbers(corpus_path, checkpoints):
    kw = dict(horizons=(10,), stride=2, max_windows=200, seed=5, batch_size=64, device="cpu")
    first = evaluate_open_loop(checkpoints, corpus_path, **kw)
    assert first["windows"] == 200
    assert _without_timing(first) == _without_timing(evaluate_open_loop(checkpoints, corpus_path, **kw))
    # listing a checkpoint alone gives it the same numbers: the windows do not depend on the others
    alone = evaluate_open_loop(checkpoints[:1], corpus_path, **kw)
    assert alone["checkpoints"][0]["overall"] == first["checkpoints"][0]["overall"]


def test_matches_evaluate_on_the_same_windows_computed_directly(corpus_path, checkpoints):
    from optcar_core.models.checkpoint import load_checkpoint

    s = evaluate_open_loop(checkpoints, corpus_path, horizons=(5, 10), stride=1, max_windows=300, seed=2,
                           batch_size=128, device="cpu")
    corpus = open_corpus(corpus_path)
    flat = select_windows(WindowIndex(corpus, history=12, horizon=10, stride=1), max_windows=300, seed=2)
    assert flat.size == 300 and np.all(np.diff(flat) > 0)
    row, k = np.divmod(flat, WINDOWS_PER_TRAJ)
    for path, result in zip(checkpoints, s["checkpoints"]):
        model, _ = load_checkpoint(path)
        m, n = model.config.history, model.config.horizon
        # Same current time t = start + 12: in the model's own windowing the start is start + 12 - m.
        own = WindowIndex(corpus, history=m, horizon=n, stride=1)
        w = make_windows(corpus, own, row * own.windows_per_trajectory + k + (12 - m))
        assert torch.equal(w.current_state, make_windows(corpus, WindowIndex(corpus, history=12, horizon=10),
                                                         flat).current_state)
        direct = {key: v.double().numpy() for key, v in evaluate(model, w, horizons=(5, 10)).items()}
        speed = np.hypot(w.current_state[:, 7].numpy(), w.current_state[:, 8].numpy())
        for key, v in direct.items():
            assert_allclose(result["overall"][key], v.mean(), rtol=1e-6)
            in_bin = (speed >= 2) & (speed < 4)
            assert result["speed_bins"][1]["count"] == in_bin.sum()
            assert_allclose(result["speed_bins"][1][key], v[in_bin].mean(), rtol=1e-6)


class Oracle(FKD):
    """Predicts the recorded future by looking the current state up in the corpus; checks its inputs."""

    def __init__(self, corpus, config):
        super().__init__(config)
        self.table = torch.from_numpy(np.stack([corpus.trajectory(i)[0] for i in range(corpus.n_trajectories)]))
        self.table_actions = torch.from_numpy(np.stack([corpus.trajectory(i)[1] for i in range(corpus.n_trajectories)]))

    def forward(self, history_states, history_actions, current_state, future_actions):
        n_steps, steps = future_actions.shape[1], self.table.shape[1]
        assert history_states.shape[1] == self.config.history and n_steps == self.config.horizon
        flat = torch.cdist(current_state, self.table.reshape(-1, 13)).argmin(1)
        traj, t = flat // steps, flat % steps
        # its history is the last M_k steps before t, its actions those applied from t on
        back = t[:, None] - self.config.history + torch.arange(self.config.history)
        assert torch.equal(history_states, self.table[traj[:, None], back])
        assert torch.equal(history_actions, self.table_actions[traj[:, None], back])
        ahead = t[:, None] + torch.arange(n_steps)
        assert torch.equal(future_actions, self.table_actions[traj[:, None], ahead])
        dp, dq = window_targets(current_state, self.table[traj[:, None], ahead + 1])
        positions, quaternions = integrate(dp, dq)
        return Prediction(dp, dq, positions[:, 1:], quaternions[:, 1:])


def test_an_oracle_has_zero_error_next_to_a_longer_model(corpus_path):
    corpus = open_corpus(corpus_path)
    ikd = FKDConfig(arch="ikd", history=10, horizon=4, **TINY)
    models = {"oracle": Oracle(corpus, B_CFG), "wide": build_model(A_CFG), "ikd": build_model(ikd)}
    s = evaluate_models(models, corpus, horizons=(3, 6), stride=3, max_windows=0, batch_size=100, device="cpu")
    oracle = s["checkpoints"][0]
    assert oracle["horizons"] == [3, 6] and oracle["overall"]["count"] == s["windows"] > 0
    errors = [v for k, v in oracle["overall"].items() if k != "count"]
    assert len(errors) == 8 and max(errors) < 1e-4
    assert s["checkpoints"][1]["overall"]["ade_pos_6"] > 1e-3  # an untrained model is not the truth
    # IKD regresses the actions; its 4 steps hold horizon 3 of the asked (3, 6)
    assert s["checkpoints"][2]["horizons"] == [3]
    assert set(s["checkpoints"][2]["overall"]) == {"count", "mae_v_3", "mae_steer_3"}
    assert "mae_steer_3 [rad]" in format_report(s)


def test_val_split_reproduces_the_trainers_held_out_trajectories(corpus_path, checkpoints):
    s = evaluate_open_loop(checkpoints[:1], corpus_path, split="val", horizons=(10,), stride=1, max_windows=0,
                           device="cpu")
    # round(0.25 * 24) = 6 trajectories held out with seed 3, as train.train splits them
    assert s["split"] == "val" and s["trajectories"] == 6 and s["windows"] == 6 * WINDOWS_PER_TRAJ
    corpus = open_corpus(corpus_path)
    val = WindowIndex(corpus, history=12, horizon=10).split(0.25, seed=3)[1]
    everything = evaluate_open_loop(checkpoints[:1], corpus_path, horizons=(10,), stride=1, max_windows=0,
                                    device="cpu")
    assert s["checkpoints"][0]["overall"] != everything["checkpoints"][0]["overall"]
    assert len(val) == s["windows"]
    # B's metadata names another corpus: its validation split cannot be reproduced here
    with pytest.raises(ValueError, match="b_anycar.pt.*data_manifest_hash"):
        evaluate_open_loop(checkpoints, corpus_path, split="val", device="cpu")


def test_cli_json_text_and_plot(corpus_path, checkpoints, tmp_path, capsys):
    plot = tmp_path / "ol.png"
    argv = ["eval", "open-loop", "--model", *map(str, checkpoints), "--data", str(corpus_path), "--horizons", "5",
            "10", "--speed-bins", "0", "3", "--stride", "4", "--by-label", "terrain", "--device", "cpu"]
    assert cli.main([*argv, "--json", "--plot", str(plot)]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    summary = json.loads(out[0])
    assert summary["command"] == "eval open-loop" and summary["speed_bins"] == [0, 3, None]  # inf -> null
    assert [r["name"] for r in summary["checkpoints"]] == ["a_optcar", "b_anycar"]
    assert summary["plot"] == str(plot) and plot.stat().st_size > 5000
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    for needle in ("a_optcar", "b_anycar", "ade_pos [m]", "fde_yaw_5 [rad]", "h=10", "0-3 m/s", ">=3 m/s", "grass",
                   "another corpus"):
        assert needle in text


def test_errors_are_clear(corpus_path, checkpoints, tmp_path, capsys):
    missing = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError, match="nope.pt: no such checkpoint file"):
        evaluate_open_loop([checkpoints[0], missing], corpus_path, device="cpu")
    assert cli.main(["eval", "open-loop", "--model", str(missing), "--data", str(corpus_path)]) == 2
    assert "no such checkpoint file" in capsys.readouterr().err
    with pytest.raises(CorpusError, match="no corpus manifest"):
        evaluate_open_loop(checkpoints, tmp_path, device="cpu")
    with pytest.raises(ValueError, match="no such label; it has"):
        evaluate_open_loop(checkpoints, corpus_path, by_label=["mass"], device="cpu")
    with pytest.raises(ValueError, match="speed_bins"):
        evaluate_open_loop(checkpoints, corpus_path, speed_bins=(0, 4, 2), device="cpu")
    with pytest.raises(ValueError, match="no windows to evaluate"):
        evaluate_models({"a": build_model(A_CFG)}, open_corpus(corpus_path), trajectories=[], device="cpu")
    long = FKDConfig(history=50, horizon=20, **TINY)  # 71 states > 60
    with pytest.raises(ValueError, match="fewer than a window's history"):
        evaluate_models({"long": build_model(long)}, open_corpus(corpus_path), device="cpu")
