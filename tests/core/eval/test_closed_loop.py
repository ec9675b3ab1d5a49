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


def test_dbm_mppi_tracks_the_figure8_on_the_true_dbm():
    # The paper's DBM baseline with the plant's own parameters: 15 s at 2 m/s from rest on the road figure-8.
    cfg = ClosedLoopConfig(controller="dbm", plant="dbm", speed=2.0, seconds=15.0,
                           mppi=dataclasses.replace(MPPIConfig(), samples=256))
    run = run_closed_loop(cfg)
    assert run.states.shape == (750, 13) and np.all(np.isfinite(run.states))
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


def test_closed_loop_through_the_pwm_chain_still_tracks():
    cfg = ClosedLoopConfig(controller="dbm", plant="dbm", speed=2.0, seconds=6.0, actuation="pwm",
                           mppi=dataclasses.replace(MPPIConfig(), samples=128))
    run = run_closed_loop(cfg)
    assert run.tte < 0.1, run.tte
    assert abs(np.hypot(*run.states[-1, 7:9]) - 2.0) < 0.3
