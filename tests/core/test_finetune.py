import argparse
import json
import re

import numpy as np
import pytest
import torch
import yaml
from numpy.testing import assert_allclose, assert_array_equal

from optcar_core import finetune as ft
from optcar_core.commands import finetune as finetune_command
from optcar_core.data.store import CorpusWriter, concat_corpora, open_corpus
from optcar_core.dynamics import dbm
from optcar_core.models.checkpoint import load_checkpoint, save_checkpoint
from optcar_core.models.fkd import FKDConfig, build_model
from optcar_core.train import TrainConfig, train

TINY = FKDConfig(history=8, horizon=5, d_model=16, heads=2, ff=32, encoder_layers=1, decoder_layers=1)
# a low-grip car: a tenth of the target DBM's cornering stiffness, a quarter of its drive force, more rolling drag
SLIPPERY = dict(cornering_stiffness_front=40.0, cornering_stiffness_rear=50.0, drive_constant=6.0,
                rolling_resistance=15.0)
FAST = dict(batch_size=64, val_fraction=0.25, norm_windows=256, prefetch=0)


def rollouts(n, steps, seed, **changes):
    """DBM rollouts under random-walk commands, as ``(states[n, T, 13], actions[n, T, 2])`` float32."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 7))
    x[:, 2] = rng.uniform(-3, 3, n)
    x[:, 3] = x[:, 6] = rng.uniform(1.0, 4.0, n)
    actions = np.zeros((n, steps, 2))
    actions[..., 0] = np.clip(3.5 + np.cumsum(rng.normal(0, 0.2, (n, steps)), 1), -2, 8)
    actions[..., 1] = np.clip(rng.uniform(-0.3, 0.3, (n, 1)) + np.cumsum(rng.normal(0, 0.04, (n, steps)), 1),
                              -0.41, 0.41)
    params, states = dbm.load_params().replace(**changes), []
    for k in range(steps):
        states.append(dbm.to_state13(x))
        x = dbm.step(x, actions[:, k], params, 0.02)
    return np.stack(states, 1).astype(np.float32), actions.astype(np.float32)


def write(path, states, actions, *, metadata, labels, lengths=None, shard_trajectories=1024):
    with CorpusWriter(path, metadata=metadata, shard_trajectories=shard_trajectories) as w:
        w.add(states, actions, labels=labels, lengths=lengths)
    return path


def real_labels(n, terrain):
    # pairs of overlapping pieces of one segment, as optcar bag to-dataset cuts them
    return {"terrain": terrain, "model": "real", "bag": "drive.mcap", "segment": np.arange(n) // 2,
            "start_s": np.where(np.arange(n) % 2, 0.5, 0.0)}


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("ft")
    real = {"dt": 0.02, "generator": "optcar bag to-dataset"}
    return {
        "pre": write(root / "pre", *rollouts(32, 60, 0), metadata={"dt": 0.02, "generator": "optcar generate"},
                     labels={"model": "dbm"}),
        "real": write(root / "real", *rollouts(24, 60, 1, **SLIPPERY), metadata=real, labels=real_labels(24, "road")),
        "synth": write(root / "synth", *rollouts(16, 80, 2, **SLIPPERY),
                       metadata={"dt": 0.02, "generator": "optcar synth"},
                       labels={"model": "synthetic", "terrain": "road"}),
        "grass": write(root / "grass", *rollouts(4, 60, 3), metadata=real, labels=real_labels(4, "grass")),
    }


@pytest.fixture(scope="module")
def init_ckpt(dirs, tmp_path_factory):
    """A tiny OptCar model pretrained briefly on the target-DBM corpus."""
    out = tmp_path_factory.mktemp("init") / "pre.pt"
    train(TrainConfig(model=TINY, epochs=2, **FAST), data=dirs["pre"], out=out, device="cpu", quiet=True)
    return out


@pytest.fixture(scope="module")
def untrained(tmp_path_factory):
    root = tmp_path_factory.mktemp("untrained")
    return {arch: save_checkpoint(root / f"{arch}.pt", build_model(FKDConfig(**{**TINY.__dict__, "arch": arch})))
            for arch in ("optcar", "anycar", "ikd")}


# --- concat_corpora -----------------------------------------------------------------------------


def test_concat_round_trip_pads_fills_labels_and_records_sources(tmp_path):
    rng = np.random.default_rng(0)
    sa, aa = rng.normal(size=(3, 10, 13)).astype(np.float32), rng.normal(size=(3, 10, 2)).astype(np.float32)
    sb, ab = rng.normal(size=(2, 14, 13)).astype(np.float32), rng.normal(size=(2, 14, 2)).astype(np.float32)
    a = write(tmp_path / "a", sa, aa, metadata={"generator": "optcar bag to-dataset"}, shard_trajectories=2,
              labels={"terrain": ["road", "grass", "road"], "mass": [1.0, 2.0, 3.0], "seg": [0, 1, 2]})
    b = write(tmp_path / "b", sb, ab, metadata={"generator": "optcar synth"}, lengths=[14, 9],
              labels={"terrain": "dirt", "only_b": [7, 8]})
    c = concat_corpora([a, b], tmp_path / "ab", shard_trajectories=2)

    assert (c.n_trajectories, c.steps, c.dt, len(c.shards)) == (5, 14, 0.02, 3)
    assert_array_equal(c.lengths(), [10, 10, 10, 14, 9])
    for i in range(3):  # A's 10 states, then its last state repeated and zero actions up to T = 14
        s, u = c.trajectory(i)
        assert_array_equal(s[:10], sa[i])
        assert_array_equal(s[10:], np.repeat(sa[i, 9:], 4, 0))
        assert_array_equal(u[:10], aa[i])
        assert_array_equal(u[10:], 0.0)
    s, u = c.trajectory(4)  # B's second trajectory has 9 valid states
    assert_array_equal(s[:9], sb[1, :9])
    assert_array_equal(s[9:], np.repeat(sb[1, 8:9], 5, 0))
    assert_array_equal(u[:9], ab[1, :9])
    assert_array_equal(u[9:], 0.0)
    assert_array_equal(c.trajectory(3)[0], sb[0])

    assert c.label_names == ("mass", "only_b", "seg", "source", "terrain")
    assert c.labels("terrain").tolist() == ["road", "grass", "road", "dirt", "dirt"]
    assert c.labels("source").tolist() == [str(a)] * 3 + [str(b)] * 2
    assert_allclose(c.labels("mass"), [1, 2, 3, np.nan, np.nan])
    assert_allclose(c.labels("seg"), [0, 1, 2, np.nan, np.nan])  # int in A, missing in B: float with NaN
    assert c.labels("seg").dtype == np.float64
    assert_allclose(c.labels("only_b"), [np.nan, np.nan, np.nan, 7, 8])
    meta = c.metadata
    assert meta["generator"] == "concat_corpora"
    assert [s["manifest_hash"] for s in meta["sources"]] == [open_corpus(a).manifest_hash, open_corpus(b).manifest_hash]
    assert [s["metadata"]["generator"] for s in meta["sources"]] == ["optcar bag to-dataset", "optcar synth"]

    # the same sources give the same bytes: a rewrite has the same content hash
    again = concat_corpora([a, b], tmp_path / "ab", overwrite=True, shard_trajectories=2)
    assert again.manifest_hash == c.manifest_hash
    with pytest.raises(FileExistsError):
        concat_corpora([a, b], tmp_path / "ab")
    with pytest.raises(ValueError, match="also a source"):
        concat_corpora([a, b], a, overwrite=True)


def test_concat_refuses_different_dt_and_mixed_label_kinds(tmp_path):
    s, u = np.zeros((1, 4, 13), np.float32), np.zeros((1, 4, 2), np.float32)
    a = write(tmp_path / "a", s, u, metadata={"dt": 0.02}, labels={"terrain": "road"})
    b = write(tmp_path / "b", s, u, metadata={"dt": 0.01}, labels={"terrain": "road"})
    c = write(tmp_path / "c", s, u, metadata={"dt": 0.02}, labels={"terrain": 3})
    with pytest.raises(ValueError, match=f"{re.escape(str(a))} has dt = 0.02 s but corpus {re.escape(str(b))} has dt"):
        concat_corpora([a, b], tmp_path / "ab")
    with pytest.raises(ValueError, match="label 'terrain' holds strings in .* but numbers in"):
        concat_corpora([a, c], tmp_path / "ac")
    assert not (tmp_path / "ab").exists()


# --- data kinds and configuration -----------------------------------------------------------------


def test_data_kind_from_generator_model_label_and_concatenations(dirs, tmp_path):
    assert [ft.data_kind(dirs[k]) for k in ("real", "synth", "pre")] == ["real", "synthetic", "pretraining"]
    s, u = rollouts(2, 20, 5)
    by_label = write(tmp_path / "lab", s, u, metadata={}, labels={"model": "synthetic"})
    assert ft.data_kind(by_label) == "synthetic"
    unknown = write(tmp_path / "unk", s, u, metadata={"generator": "my script"}, labels={"model": ["real", "dbm"]})
    with pytest.raises(ft.FinetuneError, match=r"unk/manifest.json: cannot tell .* 'my script'"):
        ft.data_kind(unknown)
    assert ft.data_kind(concat_corpora([dirs["real"], dirs["grass"]], tmp_path / "rr")) == "real"
    with pytest.raises(ft.FinetuneError, match="real: 24 trajectories, synthetic: 16 trajectories"):
        ft.data_kind(concat_corpora([dirs["real"], dirs["synth"]], tmp_path / "rs"))
    nested = concat_corpora([tmp_path / "rr", dirs["synth"]], tmp_path / "nested")
    assert ft._kinds(nested) == {"real": 28, "synthetic": 16}
    with pytest.raises(ft.FinetuneError, match="sources\\[1\\].metadata.generator"):
        ft.data_kind(concat_corpora([dirs["real"], unknown], tmp_path / "ru"))


def test_recipe_config_precedence(tmp_path):
    rec = ft.RECIPES["ft-r"]
    cfg = ft.recipe_config(rec, TINY)
    assert (cfg.epochs, cfg.lr, cfg.weight_decay, cfg.model) == (200, 1e-3, 1e-2, TINY)
    path = tmp_path / "train.yaml"
    path.write_text(yaml.safe_dump({"epochs": 7, "lr": 5e-4, "model": {"d_model": 16}}))
    cfg = ft.recipe_config(rec, TINY, config=path, overrides={"lr": 2e-4})
    assert (cfg.epochs, cfg.lr, cfg.weight_decay, cfg.batch_size) == (7, 2e-4, 1e-2, 4096)
    path.write_text(yaml.safe_dump({"model": {"d_model": 64}}))
    with pytest.raises(ValueError, match="field 'model.d_model' is 64"):
        ft.recipe_config(rec, TINY, config=path)
    with pytest.raises(ValueError, match="unknown TrainConfig field"):
        ft.recipe_config(rec, TINY, overrides={"epoch": 3})
    assert set(ft.RECIPES) == {"ft-r", "ft-rs", "specialist", "anycar-ft-r", "ikd-ft-r"}
    assert {r.name: r.arch for r in ft.RECIPES.values()}["ikd-ft-r"] == "ikd"
    assert [r.name for r in ft.RECIPES.values() if r.uses_synthetic] == ["ft-rs"]


# --- fine-tuning ----------------------------------------------------------------------------------


def test_finetune_lowers_the_held_out_error_on_the_new_car(dirs, init_ckpt, tmp_path):
    out = tmp_path / "ftr.pt"
    s = ft.finetune(init=init_ckpt, data=dirs["real"], out=out, recipe="ft-r", device="cpu", quiet=True,
                    overrides={"epochs": 4, **FAST})
    v = s["validation"]
    assert v["trajectories"] == 6 and v["windows"] == 6 * (60 - 14 + 1)  # round(0.25 * 24); 47 windows each
    # margins from four seeds of data and training: val_loss fell to 0.31-0.65 of before, yaw error to
    # 0.28-0.59, position error to 0.75-0.91
    assert v["after"]["val_loss"] < 0.75 * v["before"]["val_loss"]
    assert v["after"]["ade_yaw_5"] < 0.7 * v["before"]["ade_yaw_5"]
    assert v["after"]["ade_pos_5"] < v["before"]["ade_pos_5"]
    assert_allclose(v["change"]["ade_pos_5"], v["after"]["ade_pos_5"] / v["before"]["ade_pos_5"] - 1)
    # "after" is the written checkpoint on the same windows that "before" used
    corpus = open_corpus(dirs["real"])
    cfg = ft.recipe_config(ft.RECIPES["ft-r"], TINY, overrides={"epochs": 4, **FAST})
    model, meta = load_checkpoint(out, expect_arch="optcar")
    again = ft._held_out(model, corpus, ft._val_index(corpus, cfg), cfg, torch.device("cpu"))
    assert_allclose([again[k] for k in v["after"]], list(v["after"].values()), rtol=1e-5)
    assert meta["init"] == str(init_ckpt) and meta["epochs"] == 4
    assert (s["recipe"], s["arch"], s["concatenated"], s["train_data"]) == ("ft-r", "optcar", False, str(dirs["real"]))
    assert s["data"][0]["kind"] == "real" and s["data"][0]["windows"] == 24 * 47
    # 12 segments of two pieces [0, 1.18] and [0.5, 1.68] s: 12 * 1.68 s = 20.16 s
    assert_allclose(s["real_minutes"], 20.16 / 60)
    assert s["warnings"] == []


def test_ft_rs_concatenates_keeps_the_data_and_resumes(dirs, init_ckpt, tmp_path):
    out = tmp_path / "ftrs.pt"
    kw = dict(init=init_ckpt, out=out, recipe="ft-rs", device="cpu", quiet=True, overrides={"epochs": 2, **FAST})
    s = ft.finetune(data=[dirs["real"], dirs["synth"]], stop_after_epochs=1, **kw)
    data = open_corpus(tmp_path / "ftrs.pt.data")
    assert s["concatenated"] and s["train_data"] == str(data.path) and data.n_trajectories == 24 + 16
    assert data.steps == 80 and set(data.labels("source").tolist()) == {str(dirs["real"]), str(dirs["synth"])}
    assert [d["kind"] for d in s["data"]] == ["real", "synthetic"]
    assert s["data"][1]["windows"] == 16 * (80 - 14 + 1)
    assert s["train"]["last"]["epoch"] == 1 and load_checkpoint(out)[1]["epochs"] == 1
    assert set(s["validation"]["by_source"]) <= {str(dirs["real"]), str(dirs["synth"])}
    assert sum(g["windows"] for g in s["validation"]["by_source"].values()) == s["validation"]["windows"]
    stamp = (data.path / "manifest.json").stat().st_mtime_ns

    s2 = ft.finetune(data=[dirs["real"], dirs["synth"]], resume=True, **kw)
    assert s2["train"]["resumed_from_epoch"] == 1 and s2["train"]["last"]["epoch"] == 2
    assert [r["epoch"] for r in load_checkpoint(out)[1]["losses"]] == [1, 2]
    assert (data.path / "manifest.json").stat().st_mtime_ns == stamp  # the kept data was reused, not rewritten
    assert s2["validation"]["before"] == s["validation"]["before"]
    with pytest.raises(ValueError, match="--resume: the kept training data .*ftrs.pt.data was concatenated from"):
        ft.finetune(data=[dirs["synth"], dirs["real"]], resume=True, **kw)


@pytest.mark.parametrize("recipe, data, init, message", [
    ("ft-rs", ["real"], "optcar", "recipe 'ft-rs' needs real and synthetic data, but no --data corpus is synthetic"),
    ("ft-r", ["real", "synth"], "optcar",
     "--data .*synth: recipe 'ft-r' takes real data only, but this corpus holds synthetic"),
    ("specialist", ["real", "grass"], "optcar",
     r"--data .*grass: recipe 'specialist' takes 'road' data only, but label 'terrain' of 4 trajectories is not: "
     r"\{'grass': 4\}"),
    ("ft-r", ["real"], "anycar",
     r"anycar.pt: field 'config.arch' is 'anycar', but recipe 'ft-r' fine-tunes arch 'optcar' "
     r"\(recipes for 'anycar': anycar-ft-r\)"),
    ("anycar-ft-r", ["real"], "optcar", "optcar.pt: field 'config.arch' is 'optcar', but recipe 'anycar-ft-r'"),
    ("ft-r", ["pre"], "optcar", "--data .*pre: this is pretraining data .* recipe 'ft-r'"),
    ("ft-r", ["real", "real"], "optcar", "lists a corpus twice"),
    ("ft-x", ["real"], "optcar", "unknown recipe 'ft-x'"),
])
def test_recipe_checks_name_what_is_wrong(dirs, untrained, tmp_path, recipe, data, init, message):
    with pytest.raises(ValueError, match=message):
        ft.finetune(init=untrained[init], data=[dirs[d] for d in data], out=tmp_path / "x.pt", recipe=recipe,
                    device="cpu", quiet=True)
    assert not (tmp_path / "x.pt").exists() and not (tmp_path / "x.pt.data").exists()


def test_ikd_recipe_fine_tunes_the_ikd_model_on_several_real_corpora(dirs, untrained, tmp_path):
    s = ft.finetune(init=untrained["ikd"], data=[dirs["real"], dirs["grass"]], out=tmp_path / "ikd.pt",
                    recipe="ikd-ft-r", device="cpu", quiet=True, overrides={"epochs": 1, **FAST})
    assert s["arch"] == "ikd" and s["concatenated"] and open_corpus(tmp_path / "ikd.pt.data").n_trajectories == 28
    assert {"val_loss", "mae_v_5", "mae_steer_5"} <= set(s["validation"]["before"]) == set(s["validation"]["after"])
    assert all("mae_v_5" in g["after"] for g in s["validation"]["by_source"].values())
    assert "mae_v_5" in finetune_command._text(s)


def test_cli_specialist_json_summary_warns_about_little_road_data(dirs, init_ckpt, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    finetune_command.add_arguments(parser)
    args = parser.parse_args(["--init", str(init_ckpt), "--data", str(dirs["real"]), "--out", str(tmp_path / "sp.pt"),
                              "--recipe", "specialist", "--epochs", "1", "--batch-size", "64", "--device", "cpu",
                              "--json"])
    assert finetune_command.run(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (summary["recipe"], summary["arch"], summary["config"]["epochs"], summary["config"]["lr"]) == (
        "specialist", "optcar", 1, 1e-3)
    assert summary["data"] == [{"path": str(dirs["real"]), "kind": "real", "trajectories": 24, "windows": 24 * 47,
                                "manifest_hash": open_corpus(dirs["real"]).manifest_hash,
                                "real_minutes": pytest.approx(20.16 / 60)}]
    assert any("30-minute specialist" in w and "0.3 minutes" in w for w in summary["warnings"])
    assert set(summary["validation"]["before"]) == set(summary["validation"]["after"]) >= {"val_loss", "ade_pos_5"}
    assert summary["train"]["first"]["epoch"] == 1
    assert finetune_command._text(summary).count("warning:") == 1
