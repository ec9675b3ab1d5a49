import argparse

import pytest

from optcar_core.commands.pretrain import add_arguments, config_from_args
from optcar_core.train import COMPILE_MODES, TrainConfig


def test_compile_mode_reaches_the_config_and_a_bad_one_is_refused():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["--data", "d", "--out", "o.pt"]
    cfg = config_from_args(parser.parse_args(base + ["--compile-mode", "max-autotune-no-cudagraphs"]))
    assert cfg.compile and cfg.compile_mode == "max-autotune-no-cudagraphs"  # the mode implies --compile
    cfg = config_from_args(parser.parse_args(base + ["--compile"]))
    assert cfg.compile and cfg.compile_mode == "default"
    assert not config_from_args(parser.parse_args(base)).compile
    with pytest.raises(SystemExit):
        parser.parse_args(base + ["--compile-mode", "fastest"])
    with pytest.raises(ValueError, match="compile_mode must be one of"):
        TrainConfig(compile_mode="fastest")
    assert "reduce-overhead" in COMPILE_MODES


def test_arch_ikd_makes_an_ikd_that_reads_no_history_commands():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["--data", "d", "--out", "o.pt"]
    assert config_from_args(parser.parse_args(base + ["--arch", "ikd"])).model.history_actions is False
    assert config_from_args(parser.parse_args(base + ["--arch", "anycar"])).model.history_actions is True
    assert config_from_args(parser.parse_args(base)).model.history_actions is True  # optcar, the default
