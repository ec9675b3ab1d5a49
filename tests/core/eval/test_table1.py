"""eval/table1.py: the table says how many repeats it holds."""

from __future__ import annotations

import csv

from optcar_core.eval.table1 import Table1Config, read_results, repeats_driven, write_outputs

FIELDS = ["method", "terrain", "speed", "repeat", "tte", "vte", "steps", "solve_ms_p50", "seconds", "model",
          "dbm_params"]


def _row(method: str, speed: float, repeat: int, tte: float) -> dict[str, object]:
    return {"method": method, "terrain": "road", "speed": speed, "repeat": repeat, "tte": tte, "vte": 0.1,
            "steps": 750, "solve_ms_p50": 1.0, "seconds": 1.0, "model": "", "dbm_params": ""}


def test_repeats_driven_counts_per_condition():
    full = [_row("DBM", 2.0, k, 0.01) for k in range(3)]
    assert repeats_driven(full, 3) == "3 repeats"
    assert repeats_driven(full[:1], 3) == "1 of 3 repeats"
    # DBM at 2 m/s has 3, FT-R at 2 m/s 1: the table holds 1 to 3 of each condition.
    assert repeats_driven(full + [_row("OptCar FT-R", 2.0, 0, 0.02)], 3) == "1-3 of 3 repeats"
    assert repeats_driven([], 3) == "0 of 3 repeats"


def test_the_table_title_names_the_repeats_it_holds_and_means_them(tmp_path):
    rows = [_row("DBM", 2.0, 0, 0.010), _row("DBM", 2.0, 1, 0.030)]
    with open(tmp_path / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    write_outputs(tmp_path, scale="cpu", config=Table1Config(terrains=("road",), speeds=(2.0,), repeats=3))
    table = (tmp_path / "table1.md").read_text()
    assert "2 of 3 repeats of 15 s per condition" in table
    # The mean of the two repeats: (0.010 + 0.030) / 2 = 0.020.
    assert "| road | DBM | **0.020** |" in table
    assert len(read_results(tmp_path / "results.csv")) == 2


def test_each_repeat_drives_with_its_own_mppi_seed(tmp_path):
    """Repeat k samples with MPPI seed k (the plant has no noise): two repeats of one condition are two
    different runs, and a rerun of the table finds both done. (Before, the repeat's seed went to a field
    that nothing read, and every repeat was the run of seed 0.)"""
    from optcar_core.eval.table1 import Method, run_table1

    config = Table1Config(terrains=("road",), speeds=(2.0,), repeats=2, seconds=0.4, samples=16)
    run_table1([Method("DBM", "dbm")], config, tmp_path, device="cpu")
    rows = read_results(tmp_path / "results.csv")
    assert [r["repeat"] for r in rows] == [0, 1]
    assert rows[0]["tte"] != rows[1]["tte"]
    again = run_table1([Method("DBM", "dbm")], config, tmp_path, device="cpu")
    assert again["episodes_run"] == 0
