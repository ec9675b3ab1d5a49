import dataclasses
import json
import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from optcar_core import cli, state
from optcar_core.data.generate import (
    RandomisationConfig,
    _simulate,
    generate_corpus,
    randomised_terrains,
    resolve_device,
    sample_vehicles,
)
from optcar_core.data.store import open_corpus
from optcar_core.dynamics import dbm, plant
from optcar_core.dynamics.terrain import load_terrain, terrain_presets


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen") / "corpus"
    summary = generate_corpus(out, vehicles=8, seconds=4.0, seed=0, device="cpu", progress_bar=False)
    return summary, open_corpus(out)


def _arrays(c):
    pairs = [c.trajectory(i) for i in range(c.n_trajectories)]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


def test_shapes_finiteness_and_summary(corpus):
    summary, c = corpus
    states, actions = _arrays(c)
    assert c.n_trajectories == 8 and c.steps == 200  # 4 s at dt = 0.02 s
    assert states.shape == (8, 200, 13) and actions.shape == (8, 200, 2)
    assert states.dtype == np.float32 and actions.dtype == np.float32
    assert np.isfinite(states).all() and np.isfinite(actions).all()
    assert_allclose(np.linalg.norm(states[..., state.QUAT], axis=-1), 1.0, atol=1e-5)
    assert actions[..., 0].min() >= -2.0 and actions[..., 0].max() <= 8.0
    assert np.abs(actions[..., 1]).max() <= 0.41
    assert summary["trajectories"] == 8 and summary["steps"] == 200
    assert summary["vehicle_steps"] == 8 * 199 and summary["vehicle_steps_per_s"] > 0
    assert summary["manifest_hash"] == c.manifest_hash and summary["bytes"] > states.nbytes
    assert summary["models"] == {"dbm": 4, "plant": 4}


def test_labels_and_variety(corpus):
    _, c = corpus
    states, _ = _arrays(c)
    for name in ("model", "driver", "terrain", "mass", "mu", "delay_steps", "yaw_inertia", "l_f", "l_r",
                 "cornering_stiffness_front", "drive_constant", "wheel_time_constant", "initial_speed", "vehicle"):
        assert c.labels(name).shape == (8,), name
    assert set(c.labels("model")) == {"dbm", "plant"}
    assert set(c.labels("driver")) == {"random_walk", "pure_pursuit"}
    assert len(set(c.labels("terrain"))) >= 3 and set(c.labels("terrain")) <= set(terrain_presets())
    assert c.labels("vehicle").tolist() == list(range(8))
    mass = c.labels("mass")
    assert mass.min() >= 12.0 * 0.7 and mass.max() <= 12.0 * 1.5 and np.ptp(mass) > 0.5
    # Each trajectory starts at its labelled speed (at rest, or rolling straight).
    assert_allclose(states[:, 0, state.VX], c.labels("initial_speed"), atol=1e-6)
    speed = np.hypot(states[..., state.VX], states[..., state.VY])
    assert speed.max() > 3.0 and speed.min() < 0.5
    # Vehicles move and turn.
    travelled = np.linalg.norm(states[:, -1, :2] - states[:, 0, :2], axis=-1)
    assert np.median(travelled) > 1.0 and np.abs(states[..., state.WZ]).max() > 0.3


def test_models_differ_where_they_should(corpus):
    _, c = corpus
    states, _ = _arrays(c)
    model, terrain = c.labels("model"), c.labels("terrain")
    # The DBM is planar; the plant on the slope is exported tilted onto it (z changes as it drives).
    assert np.all(states[model == "dbm"][..., state.PZ] == 0.0)
    sloped = (model == "plant") & (terrain == "wet_grass_slope")
    if sloped.any():
        assert np.abs(states[sloped][..., state.PZ]).max() > 0.0


def test_same_seed_same_arrays_other_seed_differs(tmp_path):
    kwargs = dict(vehicles=6, seconds=1.0, device="cpu", progress_bar=False)
    a = generate_corpus(tmp_path / "a", seed=3, **kwargs)
    b = generate_corpus(tmp_path / "b", seed=3, **kwargs)
    assert a["manifest_hash"] == b["manifest_hash"]
    sa, aa = _arrays(open_corpus(tmp_path / "a"))
    sb, ab = _arrays(open_corpus(tmp_path / "b"))
    np.testing.assert_array_equal(sa, sb)
    np.testing.assert_array_equal(aa, ab)
    # Another seed, written over "a" (overwrite), in chunks of 4: a different corpus, same layout.
    c = generate_corpus(tmp_path / "a", seed=4, overwrite=True, chunk_size=4, **kwargs)
    assert c["manifest_hash"] != a["manifest_hash"] and c["chunks"] == 2
    corpus_c = open_corpus(tmp_path / "a")
    assert corpus_c.n_trajectories == 6 and corpus_c.labels("vehicle").tolist() == list(range(6))
    assert not np.array_equal(_arrays(corpus_c)[0], sa)


def test_bad_arguments_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="vehicles"):
        generate_corpus(tmp_path / "x", vehicles=0, seconds=1.0, device="cpu")
    with pytest.raises(ValueError, match="seconds"):
        generate_corpus(tmp_path / "x", vehicles=1, seconds=-1.0, device="cpu")
    with pytest.raises(ValueError, match="two states"):
        generate_corpus(tmp_path / "x", vehicles=1, seconds=0.02, device="cpu")
    with pytest.raises(ValueError, match="device"):
        resolve_device("tpu")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="--overwrite"):
        generate_corpus(tmp_path / "full", vehicles=1, seconds=1.0, device="cpu")
    with pytest.raises(ValueError, match="not part of a corpus"):  # overwrite never deletes foreign files
        generate_corpus(tmp_path / "full", vehicles=1, seconds=1.0, device="cpu", overwrite=True)
    assert (tmp_path / "full" / "notes.txt").read_text() == "keep me"
    with pytest.raises(ValueError, match="mass_scale"):
        RandomisationConfig(mass_scale=(1.5, 0.7))
    with pytest.raises(ValueError, match="delay_steps"):
        RandomisationConfig(delay_steps=(-1, 2))


def test_delay_applies_the_command_issued_d_steps_earlier():
    # A fake model that records the applied command: x_{k+1} = applied v_cmd. Commands issued at
    # step k are v = 10 + k; with delay d the state after step k is 10 + k - d, or the initial
    # command 5 while k < d.
    steps, delays = 8, torch.tensor([0, 1, 3])
    commands = torch.zeros((3, steps, 2))
    commands[..., 0] = 10.0 + torch.arange(steps, dtype=torch.float32)
    x0 = torch.zeros((3, 1))

    class Bar:
        def update(self, n):
            pass

    states, actions = _simulate(lambda x, u: u[:, :1].clone(), x0,
                                lambda x: x.expand(-1, 13), commands, delays,
                                torch.tensor([[5.0, 0.0]] * 3), None, None, None, 0.41, Bar())
    assert torch.equal(actions, commands)
    k = torch.arange(steps - 1, dtype=torch.float32)
    for i, d in enumerate(delays.tolist()):
        expect = torch.where(k >= d, 10.0 + k - d, torch.tensor(5.0))
        assert torch.equal(states[i, 1:, 0], expect), (d, states[i, :, 0])


def test_target_is_the_linearised_default_plant_on_the_road():
    # The randomisation is centred on the target: the default plant linearised on the road is
    # vehicles/target.yaml (C_r = 0.051 * 12 kg * 9.80665 = 6.0017 N vs 6.0 N; the rest exact).
    lin = plant.linearised_dbm_params(plant.PlantParams(), load_terrain("road"))
    target = dbm.load_params("target")
    for f in dataclasses.fields(target):
        assert_allclose(getattr(lin, f.name), getattr(target, f.name), rtol=1e-3, err_msg=f.name)


def test_sampled_vehicles_stay_in_their_ranges():
    rng = np.random.default_rng(0)
    cfg = RandomisationConfig()
    v = sample_vehicles(500, rng, cfg)
    wheelbase = v["l_f"] + v["l_r"]
    assert_allclose([wheelbase.min(), wheelbase.max()], [0.54 * 0.85, 0.54 * 1.15], rtol=0.02)
    assert np.all((v["l_f"] / wheelbase >= 0.4) & (v["l_f"] / wheelbase <= 0.6))
    assert np.all((v["esc_time_constant"] >= 0.1) & (v["esc_time_constant"] <= 0.45))
    assert set(v["delay_steps"].tolist()) == {0, 1, 2, 3, 4} and v["delay_steps"].dtype == np.int64
    # The inertia follows m L^2: a vehicle twice as heavy at the same size has about twice the inertia.
    ratio = v["yaw_inertia"] / (0.8425 * (v["mass"] / 12.0) * (wheelbase / 0.54) ** 2)
    assert ratio.min() >= 0.8 - 1e-9 and ratio.max() <= 1.25 + 1e-9
    plant.PlantParams(**{k: a for k, a in v.items() if k != "delay_steps"})  # valid plant parameters


def test_randomised_terrains_cycle_the_presets_and_scale_mu():
    rng = np.random.default_rng(1)
    cfg = RandomisationConfig(mu_scale=(0.5, 0.5))
    terrains = randomised_terrains(4, rng, cfg)
    assert sorted(t.name for t in terrains) == terrain_presets()
    dirt = next(t for t in terrains if t.name == "vegetation_dirt")
    base = load_terrain("vegetation_dirt")
    # Every coefficient halved (0.6 -> 0.3; the 0.35 patches -> 0.175), none under mu_limits[0] = 0.15.
    assert_allclose(dirt.mu, 0.3)
    assert_allclose([p.mu for p in dirt.patches], [max(0.5 * p.mu, 0.15) for p in base.patches])


def test_cli_json_summary_with_a_config_file(tmp_path, capsys):
    out = tmp_path / "cli"
    config = tmp_path / "generate.yaml"
    config.write_text("pursuit_fraction: 0.0\nrandomisation:\n  terrains: [road]\n")
    argv = ["generate", "--out", str(out), "--vehicles", "4", "--seconds", "1", "--device", "cpu", "--seed", "2",
            "--config", str(config), "--no-progress", "--json"]
    assert cli.main(argv) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    summary = json.loads(lines[0])
    assert summary["trajectories"] == 4 and summary["steps"] == 50 and summary["seed"] == 2
    assert summary["terrains"] == {"road": 4} and summary["drivers"] == {"random_walk": 4}
    assert open_corpus(out).metadata["config"]["randomisation"]["terrains"] == ["road"]
    assert summary["manifest_hash"] == open_corpus(out).manifest_hash
    assert cli.main(argv) == 2
    assert "--overwrite" in capsys.readouterr().err
