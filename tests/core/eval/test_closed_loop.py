import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from optcar_core.control.mppi import MPPIConfig
from optcar_core.eval.closed_loop import ClosedLoopConfig, run_closed_loop
from optcar_core.models.checkpoint import save_checkpoint
from optcar_core.models.fkd import FKDConfig, build_model


@pytest.mark.slow
def test_dbm_mppi_tracks_the_figure8_on_the_true_dbm():
    # The paper's DBM baseline with the plant's own parameters: 8 s at 2 m/s from rest on the road figure-8
    # (through its first bend), at Table 1's K = 128.
    cfg = ClosedLoopConfig(controller="dbm", plant="dbm", speed=2.0, seconds=8.0,
                           mppi=dataclasses.replace(MPPIConfig(), samples=128))
    run = run_closed_loop(cfg)
    assert run.states.shape == (400, 13) and np.all(np.isfinite(run.states))
    assert run.tte <= 0.05, run.tte
    assert abs(np.hypot(*run.states[-1, 7:9]) - 2.0) < 0.2
    # actions stayed within the paper's limits
    assert run.actions[:, 0].min() >= -2.0 and run.actions[:, 0].max() <= 8.0
    assert np.abs(run.actions[:, 1]).max() <= 0.41 + 1e-6


def test_runs_are_deterministic_for_a_seed():
    cfg = ClosedLoopConfig(controller="dbm", plant="plant", speed=3.0, seconds=0.6, history=20,
                           mppi=dataclasses.replace(MPPIConfig(), samples=32, horizon=20))
    a, b = run_closed_loop(cfg), run_closed_loop(cfg)
    np.testing.assert_array_equal(a.actions, b.actions)
    c = run_closed_loop(dataclasses.replace(cfg, mppi=dataclasses.replace(cfg.mppi, seed=1)))
    assert not np.array_equal(a.actions, c.actions)


@pytest.fixture
def random_checkpoint(tmp_path):
    torch.manual_seed(0)
    model = build_model(FKDConfig(arch="optcar", history=20, horizon=20, d_model=32, ff=64))
    return save_checkpoint(tmp_path / "random.pt", model, metadata={"note": "untrained"})


def test_fkd_path_runs_with_a_random_model(random_checkpoint):
    cfg = ClosedLoopConfig(controller="fkd", plant="plant", speed=2.0, seconds=0.4, history=20,
                           mppi=dataclasses.replace(MPPIConfig(), samples=16, horizon=20))
    run = run_closed_loop(cfg, model=random_checkpoint)
    assert run.actions.shape == (20, 2) and np.all(np.isfinite(run.actions))


@pytest.mark.slow
def test_command_line_json_and_plot(tmp_path):
    out = subprocess.run([sys.executable, "-m", "optcar_core.cli", "eval", "closed-loop", "--controller", "dbm",
                          "--plant", "dbm", "--speed", "2", "--seconds", "1", "--repeats", "2", "--samples", "32",
                          "--plot", str(tmp_path / "bev.png"), "--json"], capture_output=True, text=True, check=True)
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert [r["seed"] for r in summary["runs"]] == [0, 1]
    assert (tmp_path / "bev.png").stat().st_size > 5000


def test_fkd_without_a_model_is_a_clear_error():
    with pytest.raises(ValueError, match="--model"):
        run_closed_loop(ClosedLoopConfig(controller="fkd", seconds=0.1))


@pytest.mark.slow
def test_closed_loop_through_the_pwm_chain_still_tracks():
    cfg = ClosedLoopConfig(controller="dbm", plant="dbm", speed=2.0, seconds=6.0, actuation="pwm",
                           mppi=dataclasses.replace(MPPIConfig(), samples=128))
    run = run_closed_loop(cfg)
    assert run.tte < 0.1, run.tte
    assert abs(np.hypot(*run.states[-1, 7:9]) - 2.0) < 0.3


# --- DBM parameters from a file (optcar sysid's output) and the MPPI selection -------------------------

SHORT = dict(plant="plant", speed=3.0, seconds=0.2, history=10,
             mppi=dataclasses.replace(MPPIConfig(), samples=16, horizon=10))


@pytest.fixture
def identified(tmp_path):
    """A params file as ``optcar sysid`` writes it (``dbm.save_params`` with a comment header): the road
    plant's linearisation with the cornering stiffnesses and the drive constant far off."""
    from optcar_core.dynamics import dbm, plant

    truth = plant.TerrainPlant(terrain="road").dbm_params()
    params = dataclasses.replace(truth, cornering_stiffness_front=0.2 * truth.cornering_stiffness_front,
                                 cornering_stiffness_rear=0.2 * truth.cornering_stiffness_rear,
                                 drive_constant=0.3 * truth.drive_constant)
    path = tmp_path / "road.yaml"
    dbm.save_params(params, path, header="optcar sysid (a test stand-in)")
    return path, params, truth


def spy_on_dbm(monkeypatch):
    """The parameters every DBMDynamics of the closed loop is built with (by the one controller builder)."""
    from optcar_core.stack import builder

    built = []

    class Spy(builder.DBMDynamics):
        def __init__(self, params, **kwargs):
            built.append(params)
            super().__init__(params, **kwargs)

    monkeypatch.setattr(builder, "DBMDynamics", Spy)
    return built


def test_by_default_the_dbm_controller_gets_the_plants_own_linearisation(monkeypatch, identified):
    _, _, truth = identified
    built = spy_on_dbm(monkeypatch)
    run = run_closed_loop(ClosedLoopConfig(controller="dbm", **SHORT))
    assert built == [truth]
    assert run.dbm_params == "plant:road" and run.dbm_params_source == "plant linearisation (oracle)"


def test_dbm_params_file_is_the_controllers_model(monkeypatch, identified):
    path, params, truth = identified
    built = spy_on_dbm(monkeypatch)
    run = run_closed_loop(ClosedLoopConfig(controller="dbm", dbm_params=str(path), **SHORT))
    assert built == [params] and params != truth
    assert run.dbm_params == str(path) and run.dbm_params_source == "file"
    # and it changes what the controller does: the same seed on the oracle's model drives otherwise
    oracle = run_closed_loop(ClosedLoopConfig(controller="dbm", **SHORT))
    assert not np.allclose(run.actions, oracle.actions)


def test_ikd_controller_plans_with_the_dbm_params_file(monkeypatch, identified, tmp_path):
    path, params, _ = identified
    torch.manual_seed(0)
    ikd = save_checkpoint(tmp_path / "ikd.pt", build_model(FKDConfig(arch="ikd", history=10, horizon=10, d_model=32,
                                                                     ff=64)), metadata={"note": "untrained"})
    built = spy_on_dbm(monkeypatch)
    run = run_closed_loop(ClosedLoopConfig(controller="ikd", dbm_params=path, **SHORT), model=ikd)
    assert built == [params] and run.dbm_params_source == "file"


def test_bad_dbm_params_files_are_clear_errors(tmp_path, identified):
    from optcar_core.config import ConfigError

    missing = tmp_path / "nosuch.yaml"
    with pytest.raises(ConfigError, match=r"dbm_params.*nosuch\.yaml: cannot read"):
        run_closed_loop(ClosedLoopConfig(controller="dbm", dbm_params=str(missing), **SHORT))
    broken = tmp_path / "broken.yaml"
    broken.write_text("mass: [12.0\n")
    with pytest.raises(ConfigError, match=r"broken\.yaml: not valid YAML"):
        run_closed_loop(ClosedLoopConfig(controller="dbm", dbm_params=str(broken), **SHORT))
    path, _, _ = identified
    typo = tmp_path / "typo.yaml"
    typo.write_text(path.read_text().replace("drag_coefficient", "drag_coeficient"))
    with pytest.raises(ConfigError, match=r"typo\.yaml: unknown field\(s\) drag_coeficient"):
        run_closed_loop(ClosedLoopConfig(controller="dbm", dbm_params=str(typo), **SHORT))
    negative = tmp_path / "negative.yaml"
    negative.write_text(path.read_text().replace("mass: ", "mass: -"))
    with pytest.raises(ConfigError, match=r"negative\.yaml: DBMParams\.mass must be positive"):
        run_closed_loop(ClosedLoopConfig(controller="dbm", dbm_params=str(negative), **SHORT))
    with pytest.raises(ValueError, match="dbm_params is for the dbm and ikd controllers"):
        ClosedLoopConfig(controller="fkd", dbm_params=str(path))


@pytest.mark.slow
def test_command_line_dbm_params_and_selection(tmp_path, identified):
    path, _, _ = identified
    cmd = [sys.executable, "-m", "optcar_core.cli", "eval", "closed-loop", "--controller", "dbm", "--plant", "plant",
           "--speed", "3", "--seconds", "0.2", "--repeats", "1", "--samples", "16", "--json"]
    out = subprocess.run([*cmd, "--dbm-params", str(path), "--selection", "best"], capture_output=True, text=True,
                         check=True)
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert summary["dbm_params"] == str(path) and summary["dbm_params_source"] == "file"
    assert summary["selection"] == "best"
    bad = subprocess.run([*cmd, "--dbm-params", str(tmp_path / "nosuch.yaml")], capture_output=True, text=True)
    assert bad.returncode == 2 and "nosuch.yaml" in bad.stderr and "Traceback" not in bad.stderr
    bad = subprocess.run([*cmd, "--selection", "median"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--selection" in bad.stderr


def test_best_selection_reaches_the_closed_loop_mppi(monkeypatch):
    from optcar_core.stack import builder

    configs = []

    class Spy(builder.MPPI):
        def __init__(self, config, *args, **kwargs):
            configs.append(config)
            super().__init__(config, *args, **kwargs)

    monkeypatch.setattr(builder, "MPPI", Spy)
    base = ClosedLoopConfig(controller="dbm", **SHORT)
    best = run_closed_loop(dataclasses.replace(base, mppi=dataclasses.replace(base.mppi, selection="best")))
    weighted = run_closed_loop(base)
    assert [c.selection for c in configs] == ["best", "weighted"]
    assert not np.allclose(best.actions, weighted.actions)
