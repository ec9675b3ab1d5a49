"""The experiments' scales and the resumable training chain, at the ci scale (a smoke run: every
stage runs and writes its outputs; the result is not checked)."""

import json

import pytest

from optcar_core import cli, experiments
from optcar_core.config import ConfigError
from optcar_core.data.store import open_corpus
from optcar_core.models import shipped
from optcar_core.models.checkpoint import load_checkpoint


def test_without_shipped_checkpoints_the_default_model_is_the_dbm(tmp_path, monkeypatch):
    monkeypatch.setattr(shipped, "SHIPPED_DIR", tmp_path)
    assert shipped.shipped_names() == [] and shipped.default_model() == "dbm"
    (tmp_path / "optcar-ft-rs.pt").write_bytes(b"x")  # no card: not shipped
    assert shipped.default_model() == "dbm"
    assert shipped.resolve("runs/x.pt") == shipped.Path("runs/x.pt")


def test_every_named_scale_loads_and_names_itself():
    for name in ("paper", "gpu", "cpu", "ci"):
        scale = experiments.load_scale(name)
        assert scale.name == name
    paper, gpu = experiments.load_scale("paper"), experiments.load_scale("gpu")
    assert paper.corpus.vehicles == 2_000_000 and paper.pretrain.optcar_epochs == 500 and paper.finetune.epochs == 200
    assert gpu.corpus.vehicles < paper.corpus.vehicles


def test_bad_scales_are_clear_errors(tmp_path):
    with pytest.raises(ConfigError, match="named scales are .*ci.*gpu"):
        experiments.load_scale("huge")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\npretrain: {optcar_epochs: 0}\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*optcar_epochs must be positive"):
        experiments.load_scale(bad)
    bad.write_text("name: bad\ncorpus: {vehicle: 3}\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*unknown field.*vehicle"):
        experiments.load_scale(bad)
    with pytest.raises(ValueError, match=r"--methods \['Magic'\]: the methods are DBM, IKD FT-R"):
        experiments.table1(experiments.load_scale("ci"), work=tmp_path, out=tmp_path / "t", methods=("Magic",))
    with pytest.raises(ValueError, match="missing .*ft-rs/model.pt; run experiments train first"):
        experiments.table1(experiments.load_scale("ci"), work=tmp_path, out=tmp_path / "t", methods=("OptCar FT-RS",))
    with pytest.raises(ValueError, match="unknown pretrain-foo"):
        experiments.train_stages(experiments.load_scale("ci"), work=tmp_path, stages=("pretrain-foo",))


def test_the_specialist_drives_as_many_bags_as_its_minutes_need(tmp_path):
    plan = experiments.collect_plan(experiments.load_scale("gpu").collect, tmp_path)
    road = [job for name, job in plan.items() if name.startswith("specialist-")]
    assert len(road) == 6 and sum(job[2] for job in road) == pytest.approx(30.0)
    assert {job[1] for job in road} == {"road"} and len({job[3] for job in plan.values()}) == len(plan)
    assert {plan[t][1] for t in experiments.FT_TERRAINS} == set(experiments.FT_TERRAINS)
    assert not set(experiments.FT_TERRAINS) & (set(experiments.EVAL_TERRAINS) - {"road"})


@pytest.mark.slow
def test_the_ci_chain_makes_every_model_and_a_rerun_does_nothing_again(tmp_path, capsys, monkeypatch):
    work = tmp_path / "work"
    argv = ["experiments", "train", "--scale", "ci", "--work", str(work), "--device", "cpu", "--json"]
    assert cli.main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["finished"] is True
    assert set(summary["stages"]) == set(experiments.TRAIN_STAGES)
    corpus = open_corpus(work / "corpus")
    # The pretraining world holds no test terrain and no cart.
    assert set(corpus.labels("terrain")) == {"procedural"}
    for arch in ("optcar", "anycar", "ikd"):
        model, meta = load_checkpoint(work / "pretrain" / f"{arch}.pt")
        assert model.config.arch == arch and meta["epochs"] == 1
    for recipe, arch in experiments.RECIPE_INIT.items():
        assert (work / "adapt" / recipe / "report.md").is_file(), recipe
        assert load_checkpoint(work / "adapt" / recipe / "model.pt")[0].config.arch == arch
    assert (work / "bags_specialist" / "road").is_dir()
    assert (work / "bags" / "mulch" / "bag" / "metadata.yaml").is_file()
    # Ship: every model of the chain, each with a card read from the file itself.
    into = tmp_path / "checkpoints"
    shipped_summary = experiments.ship(work, experiments.load_scale("ci"), into=into)
    assert set(shipped_summary["shipped"]) == set(experiments.SHIPPED) | {
        f"sysid/{t}.yaml" for t in experiments.FT_TERRAINS}
    card = (into / "optcar-ft-rs.md").read_text()
    assert "**scale: ci**" in card and shipped.sha256(into / "optcar-ft-rs.pt") in card
    assert "| ade_pos_50 |" in card and "synthetic windows" in card
    assert "| mae_v_" in (into / "ikd-ft-r.md").read_text()  # IKD's validation: command errors
    # Ship again: nothing changed, so each card stays as the run that trained the model wrote it.
    (into / "optcar-ft-rs.md").write_text(card + "kept\n")
    again_shipped = experiments.ship(work, experiments.load_scale("ci"), into=into)["shipped"]
    assert again_shipped["optcar-ft-rs"]["status"] == "unchanged"
    assert (into / "optcar-ft-rs.md").read_text().endswith("kept\n")
    # A shipped model put back into a fresh work folder counts as pretrained, from its metadata.
    (tmp_path / "fresh" / "pretrain").mkdir(parents=True)
    (tmp_path / "fresh" / "pretrain" / "optcar.pt").write_bytes((into / "optcar-pretrained.pt").read_bytes())
    fresh = experiments.train_stages(experiments.load_scale("ci"), work=tmp_path / "fresh", device="cpu",
                                     quiet=True, stages=("pretrain-optcar",))
    assert fresh["stages"]["pretrain-optcar"] == {"status": "present", "checkpoint": str(
        tmp_path / "fresh" / "pretrain" / "optcar.pt"), "epochs": 1, "seconds": pytest.approx(0, abs=5)}
    monkeypatch.setattr(shipped, "SHIPPED_DIR", into)
    assert shipped.default_model() == "optcar-ft-rs"
    model, _ = load_checkpoint("optcar-ft-rs")  # a shipped name stands for its file
    assert model.config.arch == "optcar"
    with pytest.raises(ValueError, match="no shipped checkpoint 'nope'; shipped: anycar-ft-r"):
        shipped.shipped_path("nope")
    # Table 1 at the ci scale: one episode per method, every output written.
    out = tmp_path / "table1"
    t = experiments.table1(experiments.load_scale("ci"), work=work, out=out, device="cpu", quiet=True)
    assert t["episodes_run"] == 6 and t["finished"] is True
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 7 and rows[0].startswith("method,terrain,speed,repeat,tte,vte")
    table = (out / "table1.md").read_text()
    assert table.count("| road |") == 6 and "**" in table and "| 0.016 | 0.013 |" in table  # the paper: FT-RS, 2 m/s
    assert (out / "tte_bars.png").stat().st_size > 5000 and (out / "birdseye_road_2.png").is_file()
    # The baselines drove the identified road DBM, not the plant's own.
    assert all("sysid/road.yaml" in r for r in rows[1:3])
    again = experiments.table1(experiments.load_scale("ci"), work=work, out=out, device="cpu", quiet=True)
    assert again["episodes_run"] == 0 and len((out / "results.csv").read_text().splitlines()) == 7
    # No time left (scripts/gpu_table1.sh merges its parts this way): no episode starts.
    late = experiments.table1(experiments.load_scale("ci"), work=work, out=tmp_path / "late-table", device="cpu",
                              quiet=True, deadline=0.0)
    assert late["episodes_run"] == 0 and late["episodes_left"] == 6 and late["finished"] is False
    # The context analysis of the FT-RS model: PCA and LDA of c_t, by terrain.
    c = experiments.context(experiments.load_scale("ci"), model=work / "adapt" / "ft-rs" / "model.pt",
                            out=tmp_path / "context", device="cpu", quiet=True)
    assert c["classes"] == ["mulch", "road"] and c["points"] == 10 and len(c["pca_explained_variance"]) == 2
    assert 0.0 <= c["terrain_accuracy"] <= 1.0 and (tmp_path / "context" / "context_projections.png").is_file()
    # Run again: every stage finds its outputs.
    again = experiments.train_stages(experiments.load_scale("ci"), work=work, device="cpu", quiet=True)
    assert {v["status"] for v in again["stages"].values()} == {"present"}
    # No time left: nothing starts.
    none = experiments.train_stages(experiments.load_scale("ci"), work=tmp_path / "late", device="cpu", quiet=True,
                                    deadline=0.0)
    assert {v["status"] for v in none["stages"].values()} == {"skipped"}


def test_an_ikd_that_read_the_history_commands_is_moved_aside_for_a_new_one(tmp_path):
    """A work folder's IKD from before ``FKDConfig.for_arch`` turned the history's commands off is
    superseded (moved aside with its log, so pretraining starts over); a model of the wanted kind stays."""
    from optcar_core.models.checkpoint import save_checkpoint
    from optcar_core.models.fkd import FKDConfig, build_model

    sizes = {"history": 10, "horizon": 5, "d_model": 32, "ff": 64}
    old, new = tmp_path / "ikd.pt", tmp_path / "optcar.pt"
    save_checkpoint(old, build_model(FKDConfig(arch="ikd", **sizes)))
    old.with_name("ikd.pt.log.jsonl").write_text('{"epoch": 8}\n')
    save_checkpoint(new, build_model(FKDConfig.for_arch("optcar", **sizes)))
    assert experiments._supersede(new, FKDConfig.for_arch("optcar", **sizes)) is None and new.is_file()
    moved = experiments._supersede(old, FKDConfig.for_arch("ikd", **sizes))
    assert moved == str(tmp_path / "ikd.pt.superseded") and not old.is_file()
    assert (tmp_path / "ikd.pt.superseded").is_file() and (tmp_path / "ikd.pt.superseded.log.jsonl").is_file()
    assert experiments._epochs_done(old) == 0
    assert experiments._supersede(tmp_path / "none.pt", FKDConfig.for_arch("ikd")) is None
