import json
import subprocess
import sys

import numpy as np
import pytest

from optcar_core.eval.world_demo import run_demo


def test_road_demo_tracks_on_both_models_and_they_agree():
    path, runs = run_demo(terrain="road", v_ref=3.0, seconds=6.0)
    by_name = {r.name: r for r in runs}
    assert set(by_name) == {"dbm", "plant"}
    for r in runs:
        assert r.states.shape == (300, 13) and np.all(np.isfinite(r.states))
        summary = r.summary(path, 3.0)
        assert summary["tte_m"] < 0.1, summary
        assert 12.0 < summary["distance_m"] < 18.0, summary  # about 6 s at up to 3 m/s, after the launch
    gap = np.linalg.norm(by_name["dbm"].states[:, :2] - by_name["plant"].states[:, :2], axis=1)
    assert gap.max() < 1.0


@pytest.mark.slow
def test_demo_command_writes_a_plot_and_a_json_summary(tmp_path):
    out = subprocess.run([sys.executable, "-m", "optcar_core.cli", "demo", "--terrain", "wet_grass_slope",
                          "--speed", "6", "--seconds", "12", "--out", str(tmp_path), "--json"],
                         capture_output=True, text=True, check=True)
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert (tmp_path / "demo.png").stat().st_size > 10_000
    runs = {r["model"]: r for r in summary["runs"]}
    # At 6 m/s on wet grass the plant's tires saturate and it slides off the line the DBM holds.
    assert runs["plant"]["tte_m"] > 3 * runs["dbm"]["tte_m"]


def test_demo_rejects_a_bad_speed_and_an_unknown_terrain():
    bad = subprocess.run([sys.executable, "-m", "optcar_core.cli", "demo", "--speed", "-1"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "--speed" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "optcar_core.cli", "demo", "--terrain", "moon"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "road" in bad.stderr and "Traceback" not in bad.stderr
