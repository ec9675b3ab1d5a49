"""scripts/device_files.py: a folder packed into volumes under the size limit comes back whole."""

from __future__ import annotations

import importlib.util
import os
import tarfile
from pathlib import Path

import pytest

_SPEC = importlib.util.spec_from_file_location(
    "device_files", Path(__file__).resolve().parents[2] / "scripts" / "device_files.py")
assert _SPEC is not None and _SPEC.loader is not None
device_files = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(device_files)


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_pack_splits_under_the_limit_and_unpack_restores(tmp_path: Path) -> None:
    src = tmp_path / "work"
    (src / "pretrain").mkdir(parents=True)
    (src / "adapt" / "ft-rs" / "plots").mkdir(parents=True)
    (src / "pretrain" / "optcar.pt").write_bytes(os.urandom(600_000))
    (src / "pretrain" / "optcar.pt.train-state.pt").write_bytes(os.urandom(500_000))
    (src / "adapt" / "ft-rs" / "report.md").write_text("# report\n")
    (src / "adapt" / "ft-rs" / "plots" / "ade.png").write_bytes(os.urandom(1000))
    # A limit of 1 MB: 600 K + 500 K cannot share a volume, so the 600 K file is alone in its own
    # (files go in sorted order: adapt/... (~1 K) and pretrain/optcar.pt (600 K) fill volume 0, the
    # train state (500 K) starts volume 1).
    volumes = device_files.pack(src, tmp_path / "out" / "work", max_bytes=1_000_000)
    assert [v.name for v in volumes] == ["work-0.tar", "work-1.tar"]
    for v in volumes:
        with tarfile.open(v) as tar:
            assert sum(m.size for m in tar.getmembers()) <= 1_000_000
    back = tmp_path / "back"
    assert device_files.unpack(back, volumes) == 4
    assert _tree(back) == _tree(src)


def test_a_file_over_the_limit_gets_a_volume_of_its_own(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    (src / "a.bin").write_bytes(b"x" * 10)
    (src / "b.bin").write_bytes(b"y" * 5000)
    (src / "c.bin").write_bytes(b"z" * 10)
    volumes = device_files.pack(src, tmp_path / "t1", max_bytes=100)
    assert len(volumes) == 3  # a | b (over the limit, alone) | c


def test_errors_name_the_path(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="is not a folder"):
        device_files.pack(tmp_path / "missing", tmp_path / "w", max_bytes=10)
    with pytest.raises(SystemExit, match="no such volume"):
        device_files.main(["unpack", str(tmp_path / "d"), str(tmp_path / "nope-0.tar")])
