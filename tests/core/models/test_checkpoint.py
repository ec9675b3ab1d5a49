"""Tests for optcar_core.models.checkpoint: round trips and clear errors for bad files."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from optcar_core.models.checkpoint import FORMAT, VERSION, CheckpointError, load_checkpoint, save_checkpoint
from optcar_core.models.fkd import ARCHS, FKDConfig, Normalisation, Stats, build_model

M, N = 8, 4


def trained_looking(arch: str, seed: int = 0):
    """A small model with non-default weights and normalisation, as training would leave it."""
    torch.manual_seed(seed)
    model = build_model(FKDConfig(arch=arch, history=M, horizon=N, d_model=32, heads=2, ff=64))
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    stats = {name: Stats(torch.randn(len(mean)), 0.5 + torch.rand(len(mean)))
             for name, (mean, _) in Normalisation.identity()._asdict().items()}
    model.set_normalisation(Normalisation(**stats))
    return model.eval()


def inputs(arch: str, batch: int = 3):
    gen = torch.Generator().manual_seed(1)

    def states(*shape):
        return torch.cat([torch.randn(*shape, 3, generator=gen),
                          torch.nn.functional.normalize(torch.randn(*shape, 4, generator=gen), dim=-1),
                          torch.randn(*shape, 6, generator=gen)], -1)

    future = states(batch, N) if arch == "ikd" else torch.randn(batch, N, 2, generator=gen)
    return states(batch, M), torch.randn(batch, M, 2, generator=gen), states(batch), future


def run(model, arch):
    with torch.no_grad():
        out = model(*inputs(arch))
    return [out] if isinstance(out, torch.Tensor) else list(out)


@pytest.fixture
def saved(tmp_path):
    model = trained_looking("optcar")
    path = save_checkpoint(tmp_path / "model.pt", model, metadata={"epochs": 3, "losses": [0.5, 0.25]})
    return path, model


def rewrite(path, change):
    payload = torch.load(path, weights_only=True)
    change(payload)
    torch.save(payload, path)


def error_for(path, **kwargs) -> str:
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, **kwargs)
    assert str(path) in str(info.value)
    return str(info.value)


# --- round trip ---------------------------------------------------------------------------------


@pytest.mark.parametrize("arch", ARCHS)
def test_round_trip_gives_the_same_outputs_config_and_normalisation(tmp_path, arch):
    model = trained_looking(arch)
    meta = {"data_manifest": "sha256:abc", "git_commit": "0123abc", "epochs": 7, "losses": {"train": [1.0, 0.5]},
            "best": np.float32(0.25), "note": None}
    path = save_checkpoint(tmp_path / "sub" / f"{arch}.pt", model, metadata=meta)
    loaded, metadata = load_checkpoint(path, expect_arch=arch)
    assert loaded.config == model.config and not loaded.training
    for (name, a), (name2, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert name == name2 and torch.equal(a, b)
    for a, b in zip(run(model, arch), run(loaded, arch)):
        assert torch.equal(a, b)
    for (mean, std), (mean2, std2) in zip(model.normalisation(), loaded.normalisation()):
        assert torch.equal(mean, mean2) and torch.equal(std, std2)
    assert metadata["git_commit"] == "0123abc" and metadata["losses"] == {"train": [1.0, 0.5]}
    assert metadata["best"] == 0.25 and isinstance(metadata["best"], float)  # numpy became plain
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", metadata["created"])


def test_file_is_plain_and_loads_with_weights_only_and_no_temp_file_is_left(saved):
    path, model = saved
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == FORMAT and payload["version"] == VERSION == 1
    assert payload["config"]["arch"] == "optcar" and payload["config"]["history"] == M
    assert set(payload["state_dict"]) == set(model.state_dict())
    assert "norm_increment_std" in payload["state_dict"]
    # Saving again over the file replaces it atomically and leaves nothing beside it.
    save_checkpoint(path, model, metadata={"epochs": 4})
    assert [p.name for p in path.parent.iterdir()] == [path.name]
    assert load_checkpoint(path)[1]["epochs"] == 4


def test_metadata_must_be_plain(tmp_path):
    with pytest.raises(CheckpointError, match=r"metadata\['when'\]"):
        save_checkpoint(tmp_path / "m.pt", trained_looking("optcar"), metadata={"when": object()})
    assert not list(tmp_path.iterdir())


# --- errors -------------------------------------------------------------------------------------


def test_missing_file(tmp_path):
    assert "no such checkpoint file" in error_for(tmp_path / "absent.pt")


def test_truncated_and_garbage_files(saved, tmp_path):
    path, _ = saved
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert "not a readable checkpoint" in error_for(path)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"definitely not a checkpoint")
    assert "not a readable checkpoint" in error_for(garbage)


def test_wrong_format_and_version(saved, tmp_path):
    path, _ = saved
    rewrite(path, lambda p: p.update(version=2))
    assert "unsupported checkpoint version 2" in error_for(path)
    rewrite(path, lambda p: p.update(format="something-else", version=1))
    assert "field 'format'" in error_for(path)
    other = tmp_path / "weights_only.pt"
    torch.save(trained_looking("optcar").state_dict(), other)  # a bare state_dict is not a checkpoint
    assert "field 'format'" in error_for(other)


def test_config_that_fails_validation(saved):
    path, _ = saved
    rewrite(path, lambda p: p["config"].update(heads=3))
    message = error_for(path)
    assert "field 'config'" in message and "divisible" in message
    rewrite(path, lambda p: p["config"].update(heads=2, depth=4))
    assert "depth" in error_for(path)


def test_other_arch_than_expected(tmp_path):
    path = save_checkpoint(tmp_path / "anycar.pt", trained_looking("anycar"), metadata={})
    message = error_for(path, expect_arch="optcar")
    assert "config.arch" in message and "'anycar'" in message and "'optcar'" in message
    with pytest.raises(ValueError, match="expect_arch"):
        load_checkpoint(path, expect_arch="gpt")


def test_state_dict_that_does_not_fit_the_config(saved):
    path, _ = saved
    key = "decoder.0.mlp.net.0.weight"
    rewrite(path, lambda p: p["state_dict"].__setitem__(key, torch.zeros(3, 3)))
    message = error_for(path)
    assert "field 'state_dict'" in message and "shape mismatch" in message and key in message
    assert "(3, 3)" in message and "(64, 32)" in message

    def drop_and_add(p):
        p["state_dict"].pop("head.bias")
        p["state_dict"]["extra.weight"] = torch.zeros(1)

    rewrite(path, drop_and_add)
    message = error_for(path)
    assert "missing keys head.bias" in message and "unexpected keys extra.weight" in message


def test_checkpoint_of_a_bigger_model_lists_only_the_first_keys(tmp_path):
    path = save_checkpoint(tmp_path / "m.pt", trained_looking("optcar"), metadata={})
    rewrite(path, lambda p: p["config"].update(d_model=64, heads=4))
    message = error_for(path)
    assert "shape mismatch" in message and "more" in message and len(message) < 1000


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_map_location_cuda(saved):
    path, model = saved
    loaded, _ = load_checkpoint(path, map_location="cuda")
    assert all(p.is_cuda for p in loaded.parameters()) and loaded.norm_increment_std.is_cuda
