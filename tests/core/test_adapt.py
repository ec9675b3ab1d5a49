"""``optcar adapt`` end to end at toy scale: collected bags -> datasets -> sysid -> synth -> fine-tune -> report."""

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from optcar_core import adapt
from optcar_core.collect import collect
from optcar_core.commands import adapt as adapt_command
from optcar_core.data.store import open_corpus
from optcar_core.dynamics import dbm
from optcar_core.models.checkpoint import load_checkpoint
from optcar_core.models.fkd import FKDConfig
from optcar_core.synth import SynthConfig, parse_params, synthesise
from optcar_core.train import TrainConfig, train

TINY = FKDConfig(history=20, horizon=10, d_model=16, heads=2, ff=32, encoder_layers=1, decoder_layers=1)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """Two terrains of collected driving (1.5 min each, one in a per-terrain folder without metadata
    terrain use) and a generalist-ish init: a tiny model pretrained briefly on target-DBM rollouts."""
    root = tmp_path_factory.mktemp("adapt")
    bags = root / "bags"
    collect(bags / "road_a", terrain="road", minutes=1.5, seed=1, show_progress=False)
    collect(bags / "veg" / "run1", terrain="vegetation_dirt", minutes=1.5, seed=2, show_progress=False)
    params = root / "target.yaml"
    dbm.save_params(dbm.load_params(), params)
    synthesise(root / "pre", parse_params([f"sim={params}"]), seed=9, show_progress=False,
               config=SynthConfig(windows=4000, seconds=2.0, history=20, horizon=10))
    init = root / "init.pt"
    train(TrainConfig(model=TINY, epochs=1, batch_size=256), data=root / "pre", out=init, device="cpu", quiet=True)
    return root, bags, init


def run_cli(argv):
    parser = argparse.ArgumentParser()
    adapt_command.add_arguments(parser)
    return adapt_command.run(parser.parse_args(argv))


def test_bags_are_grouped_by_recorded_terrain_or_folder(toy, tmp_path):
    root, bags, _ = toy
    found = adapt.find_bags(bags)
    assert [p.name for p in found] == ["road_a", "run1"]
    assert [adapt.bag_terrain(p, bags) for p in found] == ["road", "vegetation_dirt"]
    # Without the recorded terrain the folder below --bags names it; at the top level nothing does.
    plain = tmp_path / "plain"
    shutil.copytree(found[0], plain / "grass" / "b")
    meta = plain / "grass" / "b" / "metadata.yaml"
    meta.write_text("\n".join(line for line in meta.read_text().splitlines() if "optcar." not in line))
    assert adapt.bag_terrain(plain / "grass" / "b", plain) == "grass"
    with pytest.raises(adapt.AdaptError, match="terrain is unknown"):
        adapt.bag_terrain(plain / "grass" / "b", plain / "grass" / "b")
    with pytest.raises(adapt.AdaptError, match="no such directory"):
        adapt.find_bags(tmp_path / "missing")
    # Bare .mcap files (no metadata.yaml) are bags one by one, named by their folder; one alone has no terrain.
    bare = tmp_path / "bare"
    mcap = next((plain / "grass" / "b").glob("*.mcap"))
    for name in ("x.mcap", "y.mcap"):
        (bare / "dirt").mkdir(parents=True, exist_ok=True)
        shutil.copy(mcap, bare / "dirt" / name)
    found = adapt.find_bags(bare)
    assert [p.name for p in found] == ["x.mcap", "y.mcap"]
    assert [adapt.bag_terrain(p, bare) for p in found] == ["dirt", "dirt"]
    assert adapt.find_bags(bare / "dirt" / "x.mcap") == [bare / "dirt" / "x.mcap"]
    with pytest.raises(adapt.AdaptError, match="terrain is unknown"):
        adapt.bag_terrain(bare / "dirt" / "x.mcap", bare / "dirt" / "x.mcap")


@pytest.mark.slow
def test_adapt_end_to_end_resumes_and_reports(toy, tmp_path, capsys):
    _, bags, init = toy
    out = tmp_path / "run"
    argv = ["--bags", str(bags), "--init", str(init), "--out", str(out), "--recipe", "ft-rs", "--epochs", "2",
            "--synth-windows", "3000", "--batch-size", "256", "--device", "cpu", "--json"]
    assert run_cli(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["terrains"] == ["road", "vegetation_dirt"]
    assert all(summary["stages"].values())
    # 1.5 min per terrain is under the advised 4 min: each terrain is warned about, and the chain goes on.
    assert sum("min of usable driving" in w for w in summary["warnings"]) == 2
    for terrain in ("road", "vegetation_dirt"):
        assert dbm.load_params(out / "sysid" / f"{terrain}.yaml").mass == dbm.load_params().mass
        # the data's envelope beside the fit, for synth (which the paper's recipe does not ask to use)
        assert dbm.load_identified(out / "sysid" / f"{terrain}.yaml").lateral_envelope > 0.5
        assert (out / "sysid" / f"{terrain}.png").stat().st_size > 0
    model, meta = load_checkpoint(out / "model.pt")
    assert model.config.history == TINY.history and meta["epochs"] == 2
    report = (out / "report.md").read_text()
    for needle in ("## System identification", "## Synthetic data", "## Fine-tuning",
                   "## Open-loop error on held-out real trajectories", "open_loop.png", "| adapted | all |"):
        assert needle in report
    assert "speed profiles in [-2, 8] m/s." in report  # the paper's range, reverse included
    assert (out / "open_loop.png").stat().st_size > 0
    errors = summary["open_loop"]
    assert set(errors) == {"initial", "adapted"}
    # The init never saw the plant; two epochs on its data must predict the held-out plant driving better.
    assert errors["adapted"]["overall"]["ade_pos_10"] < errors["initial"]["overall"]["ade_pos_10"]

    # A second run finds every stage done and changes nothing; other inputs in the same folder are refused.
    stamp = (out / "model.pt").stat().st_mtime_ns
    assert run_cli(argv) == 0
    capsys.readouterr()
    assert (out / "model.pt").stat().st_mtime_ns == stamp
    with pytest.raises(adapt.AdaptError, match="other inputs"):
        run_cli([*argv[:-1], "--seed", "3"])


@pytest.mark.slow
def test_an_interrupted_fine_tune_resumes(toy, tmp_path, monkeypatch):
    """The chain stops inside fine-tuning (after the stages before it are recorded); the rerun skips
    them and resumes the trainer from its last completed epoch."""
    _, bags, init = toy
    out = tmp_path / "run"
    config = adapt.AdaptConfig(recipe="ft-r", epochs=2, batch_size=256)
    import optcar_core.finetune as finetune_module

    real = finetune_module.finetune
    calls = []

    def interrupted(**kwargs):
        calls.append(kwargs["resume"])
        if len(calls) == 1:
            real(**{**kwargs, "overrides": {**kwargs["overrides"], "epochs": 2}, "stop_after_epochs": 1})
            raise KeyboardInterrupt
        return real(**kwargs)

    monkeypatch.setattr(finetune_module, "finetune", interrupted)
    with pytest.raises(KeyboardInterrupt):
        adapt.adapt(bags=bags, init=init, out=out, config=config, device="cpu", quiet=True)
    state = json.loads((out / "adapt.json").read_text())
    assert set(state["stages"]) == {"datasets", "sysid"}
    summary = adapt.adapt(bags=bags, init=init, out=out, config=config, device="cpu", quiet=True)
    assert calls == [False, True]
    assert load_checkpoint(out / "model.pt")[1]["epochs"] == 2 and summary["recipe"] == "ft-r"


def test_recipes_on_the_same_data_share_one_system_identification(toy, tmp_path, monkeypatch):
    """sysid_from: a terrain whose training data are the same as the earlier run's takes its fit (files,
    results and warnings); other data (another holdout split) is identified again."""
    _, bags, init = toy
    from optcar_core import sysid

    def stop(*args):  # the test is about the stages before fine-tuning
        raise KeyboardInterrupt

    monkeypatch.setattr(adapt, "_stage_finetune", stop)
    first = tmp_path / "ft-r"
    with pytest.raises(KeyboardInterrupt):
        adapt.adapt(bags=bags, init=init, out=first, config=adapt.AdaptConfig(recipe="ft-r"), device="cpu", quiet=True)
    identified, real_identify = [], sysid.identify

    def counting(segments, prior, *args, **kwargs):
        identified.append(kwargs.get("source"))
        return real_identify(segments, prior, *args, **kwargs)

    monkeypatch.setattr(sysid, "identify", counting)
    second = tmp_path / "ft-rs"
    with pytest.raises(KeyboardInterrupt):
        adapt.adapt(bags=bags, init=init, out=second, config=adapt.AdaptConfig(recipe="ft-r", synth_windows=7),
                    device="cpu", quiet=True, sysid_from=first)
    assert identified == []
    a, b = (json.loads((d / "adapt.json").read_text()) for d in (first, second))
    for terrain in ("road", "vegetation_dirt"):
        assert (second / "sysid" / f"{terrain}.yaml").read_bytes() == (first / "sysid" / f"{terrain}.yaml").read_bytes()
        got = b["stages"]["sysid"]["terrains"][terrain]
        assert got["reused_from"] == str(first / "sysid" / f"{terrain}.yaml")
        assert got["params"] == str(second / "sysid" / f"{terrain}.yaml") and Path(got["plot"]).is_file()
    assert [w for w in b["warnings"] if w.startswith("sysid")] == [w for w in a["warnings"] if w.startswith("sysid")]
    third = tmp_path / "other-split"
    with pytest.raises(KeyboardInterrupt):
        adapt.adapt(bags=bags, init=init, out=third, config=adapt.AdaptConfig(recipe="ft-r", holdout=0.3),
                    device="cpu", quiet=True, sysid_from=first)
    assert len(identified) == 2  # both terrains' training splits differ from the first run's


def test_bad_inputs_name_the_problem(toy, tmp_path):
    _, bags, init = toy
    with pytest.raises(adapt.AdaptError, match="--recipe"):
        adapt.adapt(bags=bags, init=init, out=tmp_path / "a", config=adapt.AdaptConfig(recipe="nope"), quiet=True)
    with pytest.raises(ValueError, match="arch"):
        adapt.adapt(bags=bags, init=init, out=tmp_path / "b", config=adapt.AdaptConfig(recipe="anycar-ft-r"),
                    quiet=True)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(adapt.AdaptError, match="no rosbag2 bag"):
        adapt.adapt(bags=empty, init=init, out=tmp_path / "c", quiet=True)


def test_the_holdout_gap_covers_every_piece_that_shares_states():
    """T = 500 states cut every P = 500 - 300 = 200: piece k spans [200 k, 200 k + 500), so pieces k - 1 and
    k - 2 reach into piece k (ends 200 k + 300 and 200 k + 100) and k - 3 does not (200 k - 100): a gap of
    ceil(500 / 200) - 1 = 2. With 20 trajectories and 0.2 held out: 4 held, 2 dropped, 14 trained."""
    from optcar_core.adapt import holdout_split

    order = np.arange(20)[::-1]
    train, held = holdout_split(order, holdout=0.2, steps=500, span=300)
    assert list(held) == [3, 2, 1, 0] and list(train) == list(range(19, 5, -1))
    # T >= 2 (M + N): only the next piece overlaps, a gap of one
    train, held = holdout_split(np.arange(10), holdout=0.2, steps=600, span=300)
    assert list(train) == list(range(7)) and list(held) == [8, 9]
    assert holdout_split(np.arange(3), holdout=0.2, steps=500, span=300) is None  # 1 held + 2 dropped leaves 0
    assert holdout_split(np.arange(2), holdout=0.2, steps=500, span=300) is None  # nothing rounds to held out


@pytest.mark.slow
def test_a_time_budget_ends_the_fine_tune_unfinished_and_a_rerun_completes_it(toy, tmp_path):
    _, bags, init = toy
    out = tmp_path / "timed"
    config = adapt.AdaptConfig(recipe="ft-r", epochs=2, batch_size=256)
    # A budget of 0 s: one whole epoch runs, then the chain stops without a report.
    summary = adapt.adapt(bags=bags, init=init, out=out, config=config, device="cpu", quiet=True,
                          stop_after_seconds=0.0)
    assert summary["finished"] is False and not (out / "report.md").exists()
    assert load_checkpoint(out / "model.pt")[1]["epochs"] == 1
    assert "finetune" not in json.loads((out / "adapt.json").read_text())["stages"]
    summary = adapt.adapt(bags=bags, init=init, out=out, config=config, device="cpu", quiet=True)
    assert summary["finished"] is True and load_checkpoint(out / "model.pt")[1]["epochs"] == 2
    assert (out / "report.md").is_file()


def test_synthetic_data_can_target_the_fast_regime():
    """``synth_min_speed``: profiles from that speed up, forward only. The commanded speed is the
    profile plus noise clipped to the profile's limits, so no command may fall below the floor."""
    cfg = adapt.AdaptConfig(synth_min_speed=3.0)
    speed = cfg.synth_speed()
    assert (speed.v_min, speed.v_max, speed.reverse_prob) == (3.0, 8.0, 0.0)
    assert adapt.AdaptConfig().synth_speed().v_min == -2.0
    from optcar_core.synth import synth_commands
    commands = synth_commands(16, SynthConfig(windows=100, seconds=2.0, history=20, horizon=10, speed=speed),
                              np.random.default_rng(0))
    v = np.asarray(commands[0])[..., 0]
    assert v.min() >= 3.0 - 1e-9 and v.max() <= 8.0 + 1e-9 and v.max() > 4.0
    for bad in (-1.0, 8.0, "fast"):
        with pytest.raises(ValueError, match="synth_min_speed must be None or in"):
            adapt.AdaptConfig(synth_min_speed=bad)


def test_synthetic_data_can_stay_below_a_speed():
    """``synth_max_speed``: profiles up to that speed (reverse kept), and above ``synth_min_speed``."""
    speed = adapt.AdaptConfig(synth_max_speed=4.0).synth_speed()
    assert (speed.v_min, speed.v_max, speed.reverse_prob) == (-2.0, 4.0, 0.15)
    assert adapt.AdaptConfig(synth_min_speed=1.0, synth_max_speed=5.0).synth_speed().v_max == 5.0
    from optcar_core.synth import synth_commands
    commands = synth_commands(16, SynthConfig(windows=100, seconds=2.0, history=20, horizon=10, speed=speed),
                              np.random.default_rng(0))
    v = np.asarray(commands[0])[..., 0]
    assert v.max() <= 4.0 + 1e-9 and v.max() > 2.0
    for bad in (0.0, 9.0, "slow"):
        with pytest.raises(ValueError, match="synth_max_speed must be None or in"):
            adapt.AdaptConfig(synth_max_speed=bad)
    with pytest.raises(ValueError, match=r"synth_max_speed must be None or in \(3, 8\]"):
        adapt.AdaptConfig(synth_min_speed=3.0, synth_max_speed=3.0)


def test_synthetic_turns_can_stay_within_the_real_drivings_envelope(tmp_path):
    """``synth_envelope_factor``: the synth stage rolls each terrain out within that factor of the
    envelope in its sysid file (``synth.within_envelope``), and a bad factor is refused."""
    road = tmp_path / "road.yaml"
    dbm.save_params(dbm.load_params(), road, delay_steps=2, lateral_envelope=3.0)
    sysid_out = {"terrains": {"road": {"used_for_synth": str(road), "delay_steps": 2}}}
    runs = {}
    for factor in (None, 1.0):
        cfg = adapt.AdaptConfig(synth_windows=2000, synth_envelope_factor=factor)
        out = tmp_path / f"run-{factor}"
        summary, warnings = adapt._stage_synth(sysid_out, out, cfg, history=20, horizon=10, quiet=True)
        assert warnings == [] and summary["windows"] >= 2000
        meta = open_corpus(out / "synth").metadata
        assert meta["params"]["road"]["delay_steps"] == 2 and meta["config"]["envelope_factor"] == factor
        runs[factor] = summary["coverage"]["road"]["lateral_accel_p95"]
    assert runs[1.0] < 3.0 < runs[None]
    for bad in (0.0, -1.0, float("inf"), True):
        with pytest.raises(ValueError, match="synth_envelope_factor must be None or a positive number"):
            adapt.AdaptConfig(synth_envelope_factor=bad)
