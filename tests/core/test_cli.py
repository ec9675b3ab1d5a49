import json
import subprocess
import sys

import pytest

from optcar_core import cli


def run_optcar(*args, check=True):
    return subprocess.run([sys.executable, "-m", "optcar_core.cli", *args], capture_output=True, text=True,
                          check=check, cwd="/")


def test_bench_dynamics_json_summary_is_the_last_stdout_line():
    out = run_optcar("bench", "dynamics", "--batch", "1", "8", "--min-seconds", "0.01", "--repeats", "1",
                     "--json")
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert summary["benchmark"] == "dynamics" and summary["dt"] == 0.02
    rows = summary["results"]
    models = {r["model"] for r in rows}
    assert "dbm" in models
    assert {(r["backend"], r["batch"]) for r in rows if r["model"] == "dbm"} == {
        ("numpy", 1), ("numpy", 8), ("torch-cpu", 1), ("torch-cpu", 8)}
    for r in rows:
        assert r["vehicle_steps_per_s"] > 0 and r["calls"] >= 4
        assert r["vehicle_steps_per_s"] == pytest.approx(r["batch"] / (r["us_per_call"] * 1e-6))
    assert summary["hardware"]["cores"] >= 1


def test_bad_batch_is_a_clear_error():
    out = run_optcar("bench", "dynamics", "--batch", "0", check=False)
    assert out.returncode != 0 and "--batch" in out.stderr


def test_parser_lists_the_subcommands():
    help_text = cli.build_parser().format_help()
    assert "bench" in help_text and "demo" in help_text


def test_help_lists_every_command_without_importing_torch_or_any_command():
    probe = ("import sys\nfrom optcar_core import cli\ntry:\n    cli.main(['--help'])\nexcept SystemExit:\n    pass\n"
             "print(sorted(m for m in sys.modules if m == 'torch' or m in {mod for mod, _ in cli.COMMANDS.values()}))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd="/")
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout
    assert all(name in out.stdout for name in cli.COMMANDS)


def test_a_command_imports_its_own_module_only():
    probe = ("import sys\nfrom optcar_core import cli\ntry:\n    cli.main(['sysid', '--help'])\nexcept SystemExit:\n"
             "    pass\nprint(sorted(m for m in sys.modules if m in {mod for mod, _ in cli.COMMANDS.values()}))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd="/")
    assert out.stdout.strip().splitlines()[-1] == "['optcar_core.commands.sysid']", out.stdout[-500:]
    assert "--data" in out.stdout  # sysid's own arguments are in its help


def test_the_commands_without_torch_load_no_torch():
    """``optcar eval``, ``experiments`` and ``bench soak`` (and the commands package itself) import no torch
    before a command runs: their library modules do not need it either."""
    modules = ["optcar_core.commands", "optcar_core.commands.eval", "optcar_core.commands.experiments",
               "optcar_core.commands.bench_soak"]
    probe = f"import importlib, sys\nfor m in {modules!r}: importlib.import_module(m)\nprint('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd="/")
    assert out.stdout.strip() == "False"


@pytest.mark.slow
def test_bench_train_reports_bare_and_trainer_throughput(tmp_path):
    corpus = tmp_path / "c"
    run_optcar("generate", "--out", str(corpus), "--vehicles", "4", "--seconds", "8", "--seed", "0", "--json")
    out = run_optcar("bench", "train", "--batch", "8", "--steps", "2", "--device", "cpu", "--data", str(corpus),
                     "--json")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["bare_windows_per_s"] > 0 and result["trainer_windows_per_s"] > 0
    assert result["trainer_over_bare"] == pytest.approx(result["trainer_windows_per_s"] / result["bare_windows_per_s"])
    assert result["data_path"] == "memory-mapped" and result["parameters"] > 100_000


def check_bench_mppi_contract(result, attention):
    """The fields every ``bench mppi --json`` summary has (the FKD one is checked with ``--profile``)."""
    for key in ("p50_ms", "p99_ms", "model_forward_p50_ms", "samples", "horizon", "device", "model"):
        assert key in result
    assert result["samples"] == 8 and result["horizon"] == 5 and result["steps"] >= 200
    assert 0 < result["p50_ms"] <= result["p99_ms"]
    assert result["attention"] == attention and result["selection"] == "weighted"


@pytest.mark.slow
def test_bench_mppi_json_has_the_contract_fields():
    out = run_optcar("bench", "mppi", "--model", "dbm", "--samples", "8", "--horizon", "5", "--json")
    check_bench_mppi_contract(json.loads(out.stdout.strip().splitlines()[-1]), None)


@pytest.mark.slow
def test_bench_mppi_times_the_best_sample_selection():
    out = run_optcar("bench", "mppi", "--model", "dbm", "--samples", "8", "--horizon", "5", "--selection", "best",
                     "--json")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["selection"] == "best" and 0 < result["p50_ms"] <= result["p99_ms"]
    out = run_optcar("bench", "mppi", "--selection", "median", check=False)
    assert out.returncode == 2 and "--selection" in out.stderr


@pytest.mark.slow
def test_bench_mppi_profile_counts_the_ops_of_a_step(tmp_path):
    """--profile: 20 more steps under torch.profiler; the FKD step's table names the attention op (the math
    kernel that --attention asked for), the bare transformer yardstick is timed in the same run, and the
    summary has the contract fields."""
    table = tmp_path / "profile.txt"
    out = run_optcar("bench", "mppi", "--model", "optcar", "--samples", "8", "--horizon", "5", "--profile", str(table),
                     "--attention", "math", "--json")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    check_bench_mppi_contract(result, "math")
    profile = result["profile"]
    assert profile["steps"] == 20 and profile["ops_per_step"] > 100 and len(profile["top"]) == 10
    assert all(t["ms_per_step"] >= 0 for t in profile["top"])
    assert "scaled_dot_product_attention_math" in table.read_text()
    assert result["bare_transformer_p50_ms"] > 0 and result["step_over_bare_transformer_p50"] > 0


def test_bench_mppi_refuses_fewer_than_200_steps():
    out = run_optcar("bench", "mppi", "--steps", "10", check=False)
    assert out.returncode == 2 and "200" in out.stderr


@pytest.mark.slow
def test_bench_mppi_scaling_sweeps_both_axes_and_plots(tmp_path):
    out = run_optcar("bench", "mppi-scaling", "--models", "dbm", "--samples", "8", "16", "--horizons", "5", "10",
                     "--base-samples", "8", "--steps", "2", "--plot", str(tmp_path / "s.png"), "--json")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert [(r["sweep"], r["samples"], r["horizon"]) for r in result["rows"]] == [
        ("samples", 8, 50), ("samples", 16, 50), ("horizon", 8, 5), ("horizon", 8, 10)]
    assert (tmp_path / "s.png").stat().st_size > 5000


def test_an_error_is_one_line_without_traceback_and_debug_adds_it(tmp_path):
    """A corrupt bag: exit 1 (the bag command's own status) with one error line; ``--debug`` prints
    the traceback before the same line."""
    bag = tmp_path / "x.mcap"
    bag.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 8)  # the magic, then garbage
    args = ("bag", "to-dataset", str(bag), "--out", str(tmp_path / "c"), "--no-progress")
    out = run_optcar(*args, check=False)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert [line for line in lines if ": error: " in line] == [lines[-1]]
    assert lines[-1].startswith("optcar bag to-dataset: error: nothing usable in")
    assert any(str(bag) in line and "truncated or damaged" in line for line in lines)
    debug = run_optcar("--debug", *args, check=False)
    assert debug.returncode == 1 and "Traceback (most recent call last)" in debug.stderr
    assert debug.stderr.strip().splitlines()[-1] == lines[-1]


def test_bad_input_exits_2_with_one_line(tmp_path):
    out = run_optcar("bag", "to-dataset", str(tmp_path), "--out", str(tmp_path / "c"), "--steps", "5", check=False)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines() == [
        "optcar bag: error: ToDatasetConfig.steps must be at least history + horizon + 1 = 301, got 5"]


def test_an_unexpected_exception_is_one_line_exit_1(monkeypatch, capsys):
    import types

    broken = types.ModuleType("optcar_broken")
    broken.add_arguments = lambda parser: None

    def run(args):
        raise RuntimeError("something broke\nin two lines")

    broken.run = run
    monkeypatch.setitem(sys.modules, "optcar_broken", broken)
    monkeypatch.setitem(cli.COMMANDS, "broken", ("optcar_broken", "always fails"))
    monkeypatch.delenv("OPTCAR_DEBUG", raising=False)
    assert cli.main(["broken"]) == 1
    err = capsys.readouterr().err
    assert err.splitlines() == ["optcar broken: error: unexpected RuntimeError: something broke; in two lines "
                                "(optcar --debug ... prints the traceback)"]
    assert cli.main(["--debug", "broken"]) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and 'raise RuntimeError("something broke' in err
    monkeypatch.setenv("OPTCAR_DEBUG", "1")
    assert cli.main(["broken"]) == 1 and "Traceback" in capsys.readouterr().err
