import collections
import dataclasses
import json

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose
from torch.utils._python_dispatch import TorchDispatchMode

from optcar_core import cli, state
from optcar_core.data.generate import (
    DT,
    GenerateConfig,
    ProceduralTerrainConfig,
    RandomisationConfig,
    _chunk,
    _control_step,
    _plant_params,
    _push_delayed,
    _Stepper,
    default_chunk_size,
    generate_corpus,
    randomised_terrains,
    resolve_device,
    sample_vehicles,
)
from optcar_core.data.store import open_corpus
from optcar_core.dynamics import dbm, plant
from optcar_core.dynamics.terrain import FrictionPatch, Terrain, load_terrain, surface_at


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
    # The phases add up to no more than the whole run; on a CPU nothing is compiled by default.
    assert set(summary["time_s"]) == {"setup", "first_step", "simulate", "export", "write"}
    assert sum(v for k, v in summary["time_s"].items() if k != "first_step") <= summary["elapsed_s"]
    assert summary["simulate_vehicle_steps_per_s"] >= summary["vehicle_steps_per_s"]
    assert summary["compiled"] is False


def test_labels_and_variety(corpus):
    _, c = corpus
    states, _ = _arrays(c)
    for name in ("model", "driver", "terrain", "mass", "mu", "delay_steps", "yaw_inertia", "l_f", "l_r",
                 "cornering_stiffness_front", "drive_constant", "wheel_time_constant", "initial_speed", "vehicle"):
        assert c.labels(name).shape == (8,), name
    assert set(c.labels("model")) == {"dbm", "plant"}
    assert set(c.labels("driver")) == {"random_walk", "pure_pursuit"}
    # The default pretraining world is procedural: no vehicle drives on a shipped (test) preset.
    assert set(c.labels("terrain")) == {"procedural"} and len(set(c.labels("mu"))) >= 3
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


@pytest.mark.parametrize("kind", ["torch", "numpy"])
def test_delay_applies_the_command_issued_d_steps_earlier(kind):
    # The command issued at step k is v = 10 + k; with delay d the one applied at step k is
    # 10 + k - d, or the initial command 5 while k < d. The line holds D + 1 = 4 commands.
    delays = np.array([0, 1, 3])
    d_max = 3
    line = np.tile([5.0, 0.0], (3, d_max + 1, 1))
    pick = np.broadcast_to((d_max - delays)[:, None, None], (3, 1, 2)).copy()
    if kind == "torch":
        line, pick = torch.tensor(line), torch.tensor(pick)
    for k in range(8):
        u = np.tile([10.0 + k, 0.1 * k], (3, 1))
        line, applied = _push_delayed(line, torch.tensor(u) if kind == "torch" else u, pick)
        expect = np.where(k >= delays, 10.0 + k - delays, 5.0)
        assert_allclose(np.asarray(applied)[:, 0], expect, atol=0.0, err_msg=f"step {k}")
        assert_allclose(np.asarray(applied)[:, 1], np.where(k >= delays, 0.1 * (k - delays), 0.0), atol=1e-12)
    assert tuple(line.shape) == (3, 4, 2)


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


def test_procedural_terrains_are_never_presets_and_never_pull_a_cart():
    rng = np.random.default_rng(3)
    cfg = ProceduralTerrainConfig()
    terrains = randomised_terrains(200, rng, RandomisationConfig())
    assert all(t.name == "procedural" and t.cart is None for t in terrains)
    mus = np.array([t.mu for t in terrains])
    assert mus.min() >= cfg.mu[0] and mus.max() <= cfg.mu[1] and np.ptp(mus) > 0.5
    grades = np.array([t.slope.grade for t in terrains])
    # About half sloped (binomial(200, 0.5): 70..130 holds with overwhelming probability), within 0.1 rad.
    assert 70 <= np.count_nonzero(grades) <= 130 and grades.max() <= cfg.grade[1]
    counts = [len(t.patches) for t in terrains]
    assert min(counts) == 0 and max(counts) == cfg.patches[1]
    kinds = {p.circle is None for t in terrains for p in t.patches}
    assert kinds == {True, False}  # both rectangles and circles
    # The same seed draws the same terrains.
    assert randomised_terrains(5, np.random.default_rng(9)) == randomised_terrains(5, np.random.default_rng(9))
    with pytest.raises(ValueError, match="ProceduralTerrainConfig.patches"):
        ProceduralTerrainConfig(patches=(3, 1))
    with pytest.raises(ValueError, match="ProceduralTerrainConfig.grade"):
        ProceduralTerrainConfig(grade=(0.0, 1.5))


def test_randomised_terrains_cycle_the_named_presets_and_scale_mu():
    rng = np.random.default_rng(1)
    names = ("road", "wet_grass_slope", "vegetation_dirt", "cart_pulling")
    cfg = RandomisationConfig(mu_scale=(0.5, 0.5), terrains=names)
    terrains = randomised_terrains(4, rng, cfg)
    assert sorted(t.name for t in terrains) == sorted(names)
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
            "--config", str(config), "--no-progress", "--json", "--no-compile"]
    assert cli.main(argv) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    summary = json.loads(lines[0])
    assert summary["trajectories"] == 4 and summary["steps"] == 50 and summary["seed"] == 2
    assert summary["terrains"] == {"road": 4} and summary["drivers"] == {"random_walk": 4}
    assert summary["compiled"] is False
    assert open_corpus(out).metadata["config"]["randomisation"]["terrains"] == ["road"]
    assert summary["manifest_hash"] == open_corpus(out).manifest_hash
    assert cli.main(argv) == 2
    assert "--overwrite" in capsys.readouterr().err


# --- the batched control step ---------------------------------------------------------------------------


class _Bar:
    def update(self, n):
        pass


def _run_chunk(n=24, steps=6, seed=0, config=GenerateConfig(), **kwargs):
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0,)))
    gen = torch.Generator().manual_seed(int(rng.integers(0, 2**63 - 1)))
    with torch.inference_mode():
        return _chunk(n, 0, steps, rng, gen, torch.device("cpu"), config, _Bar(), **kwargs)


def test_friction_lookup_matches_surface_at_per_vehicle_terrain():
    # Three terrains in one batch: flat road, the patchy vegetation_dirt, and one where a circle
    # (mu 0.3, no rolling resistance of its own) lies inside a rectangle (mu 0.5, c_rr 0.2): inside
    # the circle the circle's mu wins and the rectangle's c_rr is kept (0.3, 0.2).
    nested = Terrain(name="nested", mu=0.8, rolling_resistance=0.01, patches=(
        FrictionPatch(mu=0.5, rect=(-5.0, -5.0, 5.0, 5.0), rolling_resistance=0.2),
        FrictionPatch(mu=0.3, circle=(0.0, 0.0, 2.0))))
    terrains = [load_terrain("road"), load_terrain("vegetation_dirt"), nested]
    rng = np.random.default_rng(3)
    n = 600
    variant_of = np.arange(n) % 3
    pb = plant.plant_batch(_plant_params(sample_vehicles(n, rng), np.arange(n)), terrains, variant_of,
                           torch.zeros((), dtype=torch.float64))
    px, py = rng.uniform(-16.0, 16.0, n), rng.uniform(-8.0, 8.0, n)
    px[2], py[2] = 0.5, 0.5   # a "nested" vehicle (2 % 3 == 2) inside both of its patches
    mu, crr = (t.numpy() for t in pb.surface_at(torch.tensor(px), torch.tensor(py)))
    for v, t in enumerate(terrains):
        sel = variant_of == v
        want = surface_at(t, px[sel], py[sel])
        np.testing.assert_array_equal(mu[sel], want.mu, err_msg=t.name)
        np.testing.assert_array_equal(crr[sel], want.rolling_resistance, err_msg=t.name)
    assert_allclose([mu[2], crr[2]], [0.3, 0.2])
    assert len(np.unique(mu[variant_of == 1])) >= 4  # the lookup did hit several dirt patches


def test_batched_plant_matches_plant_step_on_every_terrain():
    # One plant.step_batch over vehicles on all four mu-scaled presets (patches, slope, cart) equals
    # plant.step of each terrain's vehicles on their own, in float64, to rounding.
    rng = np.random.default_rng(7)
    n = 48
    vehicles = sample_vehicles(n, rng)
    terrains = randomised_terrains(4, rng)
    variant_of = rng.permutation(np.arange(n) % 4)
    rows = np.arange(n)
    ref = torch.zeros((), dtype=torch.float64)
    params = _plant_params(vehicles, rows)
    pb = plant.plant_batch(params, terrains, variant_of, ref)
    x = plant.initial_state(params, (n,), px=rng.uniform(-14, 14, n), py=rng.uniform(-7, 7, n),
                            yaw=rng.uniform(-3, 3, n), v_long=rng.uniform(0, 6, n))
    xt = torch.tensor(x)
    expect = x.copy()
    for k in range(8):
        u = np.stack([rng.uniform(-3.0, 9.0, n), rng.uniform(-0.5, 0.5, n)], -1)  # beyond the limits too
        xt = plant.step_batch(xt, torch.tensor(u), pb)
        for v, terrain in enumerate(terrains):
            sel = np.flatnonzero(variant_of == v)
            expect[sel] = plant.step(expect[sel], u[sel], _plant_params(vehicles, sel), terrain, DT)
    assert_allclose(xt.numpy(), expect, rtol=1e-10, atol=1e-10)
    assert np.ptp(expect[:, 3]) > 1.0  # they moved differently


class _Ops(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.counts = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.counts[func.overloadpacket.__name__] += 1
        return func(*args, **(kwargs or {}))


class _CountThirdStep:
    def __init__(self):
        self.calls, self.ops = 0, None

    def __call__(self, *args):
        self.calls += 1
        if self.calls != 3:
            return _control_step(*args)
        with _Ops() as m:
            out = _control_step(*args)
        self.ops = m.counts
        return out


def test_one_control_step_is_the_same_few_ops_whatever_the_paths_terrains_and_vehicles():
    # The torch step (as on a GPU) runs the same aten operations for 24 vehicles on 1 path and 4
    # terrain variants as for 96 vehicles on 6 paths and 8 variants: nothing loops over them.
    # It reads no value back to the host and copies nothing from it.
    small, large = _CountThirdStep(), _CountThirdStep()
    _run_chunk(24, config=GenerateConfig(paths_per_chunk=1, terrain_variants=4), stepper=small, backend="torch")
    _run_chunk(96, config=GenerateConfig(paths_per_chunk=6, terrain_variants=8), stepper=large, backend="torch")
    assert small.ops == large.ops
    assert not {"_local_scalar_dense", "item", "nonzero", "is_nonzero", "lift_fresh"} & set(small.ops)
    assert 1000 < sum(small.ops.values()) < 2500   # the two models' arithmetic, once (was ~9000, growing)


def test_numpy_and_torch_backends_agree():
    # The same draws run on numpy views or as torch ops: float32 rounding apart, the same corpus.
    # The plant agrees tightly; the DBM amplifies rounding at standstill (its signed-v_long slip
    # angle), so only most of its vehicles do.
    a = _run_chunk(32, steps=25, seed=5, backend="numpy")
    b = _run_chunk(32, steps=25, seed=5, backend="torch")
    err = np.abs(a[0] - b[0]).max(axis=(1, 2))
    model = a[2]["model"]
    assert err[model == "plant"].max() < 1e-4
    assert np.median(err[model == "dbm"]) < 1e-4
    open_loop = a[2]["driver"] == "random_walk"
    np.testing.assert_array_equal(a[1][open_loop], b[1][open_loop])


def test_the_control_step_compiles_as_one_graph_reused_across_chunks():
    graphs = []

    def backend(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    torch._dynamo.reset()
    try:
        stepper = _Stepper(True, backend=backend)
        first = _run_chunk(16, steps=4, seed=0, stepper=stepper)
        second = _run_chunk(16, steps=4, seed=1, stepper=stepper)
    finally:
        torch._dynamo.reset()
    assert stepper.compiled and len(graphs) == 1  # fullgraph: no breaks; a new chunk reuses it
    eager = _run_chunk(16, steps=4, seed=1, backend="torch")
    np.testing.assert_array_equal(second[0], eager[0])
    assert not np.array_equal(first[0], second[0])


def test_a_failing_compile_falls_back_to_eager_with_a_warning():
    stepper = _Stepper(False)

    def broken(*args):
        raise RuntimeError("no compiler here")

    stepper.compiled, stepper._fn = True, broken
    with pytest.warns(RuntimeWarning, match="no compiler here"):
        states, _, _ = _run_chunk(8, steps=3, stepper=stepper, backend="torch")
    assert not stepper.compiled
    np.testing.assert_array_equal(states, _run_chunk(8, steps=3, backend="torch")[0])


def test_default_chunk_sizes():
    # CPU: 4096. CUDA: the largest power of two <= 2^20 with chunk * steps * 100 B <= 16 GiB:
    # 500 steps -> 2^34 / 5e4 = 343,597 -> 262,144; 100 steps -> 1.7 M -> capped at 1,048,576;
    # 3000 steps -> 57,266 -> 32,768.
    assert default_chunk_size(torch.device("cpu"), 500) == 4096
    cuda = torch.device("cuda")
    assert [default_chunk_size(cuda, s) for s in (500, 100, 3000)] == [262_144, 1_048_576, 32_768]


def test_pretraining_vehicles_are_drawn_around_the_simulator_car_not_the_target():
    from optcar_core.data.generate import base_vehicle
    target, sim = plant.PlantParams(), base_vehicle("simulator")
    # Spec-sheet values agree (the randomisation ranges are multipliers of them) ...
    assert (sim.mass, sim.l_f, sim.steer_max) == (target.mass, target.l_f, target.steer_max)
    # ... the fixed tire and drivetrain physics do not, for every vehicle drawn.
    v = sample_vehicles(50, np.random.default_rng(0))
    for name in ("tire_e_lat", "tire_c_lat", "relaxation_length_lat", "drivetrain_inertia"):
        assert np.all(v[name] == getattr(sim, name)) and getattr(sim, name) != getattr(target, name), name
    assert base_vehicle("target") == target
    v = sample_vehicles(5, np.random.default_rng(0), RandomisationConfig(base_vehicle="target"))
    assert np.all(v["tire_e_lat"] == target.tire_e_lat)
