"""Tests for optcar_core.data.store: the sharded trajectory corpus, its manifest, hashing and reads."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from numpy.testing import assert_array_equal

from optcar_core.data import store
from optcar_core.data.store import CorpusError, CorpusWriter, open_corpus

T = 12


def batch(rng: np.random.Generator, n: int, steps: int = T) -> tuple[np.ndarray, np.ndarray]:
    return rng.normal(size=(n, steps, 13)), rng.normal(size=(n, steps, 2))


def write_example(path: Path, *, seed: int = 0, metadata: dict | None = None):
    """Three writes of 5, 2 and 4 trajectories (torch float64, numpy float64, numpy float32) into
    shards of 3: shards of 3, 3, 3 and 2. Returns the expected float32 arrays and labels."""
    rng = np.random.default_rng(seed)
    s1, a1 = batch(rng, 5)
    s2, a2 = batch(rng, 2)
    s3, a3 = batch(rng, 4)
    with CorpusWriter(path, shard_trajectories=3, metadata=metadata or {"seed": seed}) as w:
        w.add(torch.from_numpy(s1).requires_grad_(), torch.from_numpy(a1),
              labels={"mass": torch.arange(5.0), "code": np.arange(5), "model": "dbm",
                      "terrain": ["road", "grass", "road", "dirt", "grass"]})
        w.add(s2, a2, labels={"mass": [10.0, 11.0], "code": [7, 8], "model": ["plant", "dbm"], "terrain": "mud"})
        w.add(s3.astype(np.float32), a3.astype(np.float32),
              labels={"mass": np.full(4, 2.5), "code": np.zeros(4, dtype=np.int8), "model": "plant",
                      "terrain": np.array(["dirt", "road", "mud", "ice"])})
    states = np.concatenate([s1, s2, s3]).astype(np.float32)
    actions = np.concatenate([a1, a2, a3]).astype(np.float32)
    labels = {
        "mass": np.array([0, 1, 2, 3, 4, 10, 11, 2.5, 2.5, 2.5, 2.5]),
        "code": np.array([0, 1, 2, 3, 4, 7, 8, 0, 0, 0, 0]),
        "model": np.array(["dbm"] * 5 + ["plant", "dbm"] + ["plant"] * 4),
        "terrain": np.array(["road", "grass", "road", "dirt", "grass", "mud", "mud", "dirt", "road", "mud", "ice"]),
    }
    return states, actions, labels


@pytest.fixture
def corpus_dir(tmp_path):
    path = tmp_path / "corpus"
    return path, write_example(path)


def test_round_trip_through_open_corpus_is_bit_exact(corpus_dir):
    path, (states, actions, labels) = corpus_dir
    c = open_corpus(path, verify=True)
    assert (c.n_trajectories, c.steps, c.dt, len(c)) == (11, T, 0.02, 11)
    assert [s.n for s in c.shards] == [3, 3, 3, 2]
    assert [s.offset for s in c.shards] == [0, 3, 6, 9]
    for i in range(11):
        s, a = c.trajectory(i)
        assert_array_equal(s, states[i])
        assert_array_equal(a, actions[i])
    assert c.labels("mass").dtype == np.float64 and c.labels("code").dtype == np.int64
    for name, expected in labels.items():
        assert_array_equal(c.labels(name), expected)
    # Vocabularies in order of first appearance; codes index into them.
    assert c.vocabulary("model") == ("dbm", "plant")
    assert c.vocabulary("terrain") == ("road", "grass", "dirt", "mud", "ice")
    assert_array_equal(c.label_codes("terrain"), [0, 1, 0, 2, 1, 3, 3, 2, 0, 3, 4])
    assert c.label_names == ("code", "mass", "model", "terrain")
    assert c.metadata == {"seed": 0}
    assert c.manifest["complete"] is True and c.manifest["n_states"] == 11 * T


def test_second_reader_plain_numpy_memmap_matches(corpus_dir):
    """The format is readable without optcar: manifest + np.load(mmap_mode='r') per shard."""
    path, (states, actions, labels) = corpus_dir
    manifest = json.loads((path / "manifest.json").read_text())
    got_s, got_a, got_terrain = [], [], []
    for shard in manifest["shards"]:
        d = path / shard["name"]
        s = np.load(d / "states.npy", mmap_mode="r")
        assert isinstance(s, np.memmap) and s.shape == (shard["n"], manifest["steps"], 13) and s.dtype == np.float32
        got_s.append(s)
        got_a.append(np.load(d / "actions.npy", mmap_mode="r"))
        codes = np.load(d / "labels" / "terrain.npy", mmap_mode="r")
        got_terrain.append(np.array(manifest["labels"]["terrain"]["vocabulary"])[codes])
    assert_array_equal(np.concatenate(got_s), states)
    assert_array_equal(np.concatenate(got_a), actions)
    assert_array_equal(np.concatenate(got_terrain), labels["terrain"])


def test_arrays_are_memory_mapped_not_loaded(corpus_dir):
    path, _ = corpus_dir
    c = open_corpus(path)
    for s in c.shards:
        assert isinstance(s.states, np.memmap) and isinstance(s.actions, np.memmap)
        assert not s.states.flags.writeable
    s, a = c.trajectory(4)
    assert isinstance(s, np.memmap) and isinstance(a, np.memmap)


def test_gather_matches_per_window_slices_across_shards(corpus_dir):
    path, (states, actions, _) = corpus_dir
    c = open_corpus(path)
    rng = np.random.default_rng(1)
    length = 5
    traj = rng.integers(0, 11, size=64)
    start = rng.integers(0, T - length + 1, size=64)
    gs, ga = c.gather(traj, start, length)
    assert gs.shape == (64, length, 13) and ga.shape == (64, length, 2) and gs.dtype == np.float32
    for b in range(64):
        assert_array_equal(gs[b], states[traj[b], start[b]:start[b] + length])
        assert_array_equal(ga[b], actions[traj[b], start[b]:start[b] + length])
    # Full-length segment and an empty batch.
    full, _ = c.gather([10, 0], [0, 0], T)
    assert_array_equal(full, states[[10, 0]])
    assert c.gather([], [], 3)[0].shape == (0, 3, 13)


def test_gather_rejects_out_of_range(corpus_dir):
    c = open_corpus(corpus_dir[0])
    with pytest.raises(IndexError, match="trajectory index"):
        c.gather([11], [0], 2)
    with pytest.raises(IndexError, match="leaves the trajectory"):
        c.gather([0], [T - 1], 2)
    with pytest.raises(ValueError, match="length"):
        c.gather([0], [0], T + 1)
    with pytest.raises(IndexError):
        c.trajectory(-1)


def test_hash_depends_on_data_not_on_metadata_or_time(tmp_path):
    base = write_example(tmp_path / "a", metadata={"seed": 0, "note": "first"})
    write_example(tmp_path / "b", metadata={"seed": 0, "note": "second"})
    h_a = open_corpus(tmp_path / "a").manifest_hash
    assert h_a == open_corpus(tmp_path / "b").manifest_hash
    assert len(h_a) == 64

    states, actions, labels = base
    states = states.copy()
    states[7, 3, 2] = np.nextafter(states[7, 3, 2], np.float32(np.inf))  # one ulp in one value
    with CorpusWriter(tmp_path / "c", shard_trajectories=3) as w:
        w.add(states, actions, labels=labels)
    with CorpusWriter(tmp_path / "d", shard_trajectories=3) as w:
        w.add(base[0], actions, labels=labels)
    h_c, h_d = open_corpus(tmp_path / "c").manifest_hash, open_corpus(tmp_path / "d").manifest_hash
    assert h_c != h_d
    assert h_d == h_a  # same arrays and labels written in one add: same shards, same hash

    labels2 = dict(labels, terrain=labels["terrain"][::-1])
    with CorpusWriter(tmp_path / "e", shard_trajectories=3) as w:
        w.add(base[0], actions, labels=labels2)
    assert open_corpus(tmp_path / "e").manifest_hash != h_a


def test_writer_close_returns_the_manifest_hash(tmp_path):
    rng = np.random.default_rng(2)
    w = CorpusWriter(tmp_path / "c")
    w.add(*batch(rng, 3))
    h = w.close()
    assert h == open_corpus(tmp_path / "c").manifest_hash == w.manifest_hash
    assert w.close() == h  # closing twice is harmless


def test_write_after_close_errors(tmp_path):
    rng = np.random.default_rng(3)
    with CorpusWriter(tmp_path / "c") as w:
        w.add(*batch(rng, 2))
    with pytest.raises(RuntimeError, match="closed"):
        w.add(*batch(rng, 2))


def test_refuses_non_empty_output_unless_overwrite(tmp_path):
    path = tmp_path / "c"
    write_example(path)
    with pytest.raises(FileExistsError, match=str(path)):
        CorpusWriter(path)
    rng = np.random.default_rng(4)
    with CorpusWriter(path, overwrite=True) as w:
        w.add(*batch(rng, 1, steps=5))
    c = open_corpus(path)
    assert (c.n_trajectories, c.steps, len(c.shards)) == (1, 5, 1)
    assert not (path / "shard_00001").exists()

    foreign = tmp_path / "home"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not part of a corpus"):
        CorpusWriter(foreign, overwrite=True)
    assert (foreign / "notes.txt").read_text() == "keep me"
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileExistsError, match="not a directory"):
        CorpusWriter(tmp_path / "file")


def test_exception_in_with_block_keeps_what_was_added(tmp_path):
    path = tmp_path / "c"
    rng = np.random.default_rng(5)
    s, a = batch(rng, 5)
    with pytest.raises(KeyError):
        with CorpusWriter(path, shard_trajectories=2) as w:
            w.add(s, a, labels={"model": "dbm"})
            raise KeyError("generator failed")
    manifest = json.loads((path / "manifest.json").read_text())
    assert manifest["complete"] is False and "generator failed" in manifest["error"]
    with pytest.raises(CorpusError, match="'complete' is false"):
        open_corpus(path)
    c = open_corpus(path, allow_incomplete=True, verify=True)
    assert [sh.n for sh in c.shards] == [2, 2, 1]  # the buffered fifth trajectory was written too
    assert_array_equal(c.gather(np.arange(5), np.zeros(5), T)[0], s.astype(np.float32))


def test_killed_writer_leaves_a_readable_prefix(tmp_path):
    """The manifest is rewritten after each shard, so a writer that never closes (killed) still
    leaves the finished shards readable as an incomplete corpus."""
    path = tmp_path / "c"
    rng = np.random.default_rng(6)
    w = CorpusWriter(path, shard_trajectories=2)
    s, a = batch(rng, 5)
    w.add(s, a)
    c = open_corpus(path, allow_incomplete=True)
    assert c.n_trajectories == 4 and c.manifest["complete"] is False


def test_a_source_that_lost_data_gives_a_finished_but_incomplete_corpus(tmp_path):
    """``lost``: the writer finished, its source did not give everything. The final manifest says
    ``complete: false`` and what was lost; the corpus reads without allow_incomplete, and the
    data hash is that of the same arrays written without ``lost``."""
    rng = np.random.default_rng(8)
    s, a = batch(rng, 5)
    lost = [{"bag": "b", "kind": "chunk", "chunk": 3, "start_ns": 1, "end_ns": 2, "messages": {"/odom": 9}}]
    w = CorpusWriter(tmp_path / "c", shard_trajectories=2, lost=lost)
    w.add(s, a)
    # Until close, the manifest is that of an unfinished write, which open_corpus refuses.
    assert "lost" not in json.loads((tmp_path / "c" / "manifest.json").read_text())
    with pytest.raises(CorpusError, match="'complete' is false"):
        open_corpus(tmp_path / "c")
    w.close()
    manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert manifest["complete"] is False and manifest["lost"] == lost and "error" not in manifest
    c = open_corpus(tmp_path / "c", verify=True)
    assert c.complete is False and c.lost == lost and c.n_trajectories == 5
    with CorpusWriter(tmp_path / "whole", shard_trajectories=2) as whole:
        whole.add(s, a)
    assert open_corpus(tmp_path / "whole").complete is True and open_corpus(tmp_path / "whole").lost == []
    assert whole.manifest_hash == c.manifest_hash
    # What a source lost is lost from a concatenation too.
    both = store.concat_corpora([tmp_path / "whole", tmp_path / "c"], tmp_path / "both")
    assert both.complete is False and both.lost == [{"corpus": str(tmp_path / "c"), **lost[0]}]
    with pytest.raises(ValueError, match="lost must be JSON"):
        CorpusWriter(tmp_path / "bad", lost=[{"x": object()}])


def test_an_error_with_lost_data_is_still_refused(tmp_path):
    rng = np.random.default_rng(9)
    s, a = batch(rng, 3)
    with pytest.raises(KeyError):
        with CorpusWriter(tmp_path / "c", lost=[{"kind": "truncated"}]) as w:
            w.add(s, a)
            raise KeyError("stop")
    with pytest.raises(CorpusError, match="did not finish"):
        open_corpus(tmp_path / "c")


def test_add_validates_inputs(tmp_path):
    rng = np.random.default_rng(7)
    w = CorpusWriter(tmp_path / "c")
    s, a = batch(rng, 2)
    with pytest.raises(ValueError, match=r"states must have shape \(n, T, 13\)"):
        w.add(s[..., :12], a)
    with pytest.raises(ValueError, match="actions must have shape"):
        w.add(s, a[:, :-1])
    bad = s.copy()
    bad[1, 3, 0] = np.nan
    with pytest.raises(ValueError, match="states of 1 of 2 trajectories are not finite"):
        w.add(bad, a)
    with pytest.raises(ValueError, match=r"label 'mass' must have shape \(2,\)"):
        w.add(s, a, labels={"mass": [1.0, 2.0, 3.0]})
    with pytest.raises(ValueError, match="identifier"):
        w.add(s, a, labels={"../x": 1.0})
    w.add(s, a, labels={"mass": [1.0, 2.0], "model": "dbm"})
    with pytest.raises(ValueError, match="same T"):
        w.add(*batch(rng, 2, steps=T + 1), labels={"mass": 1.0, "model": "dbm"})
    with pytest.raises(ValueError, match="same labels"):
        w.add(s, a, labels={"mass": 1.0})
    with pytest.raises(ValueError, match="label 'mass' holds float64"):
        w.add(s, a, labels={"mass": "heavy", "model": "dbm"})
    with pytest.raises(ValueError, match="label 'model' holds strings"):
        w.add(s, a, labels={"mass": 1.0, "model": 3})
    w.add(s[0], a[0], labels={"mass": 3, "model": "plant"})  # one trajectory, integer into a float column
    w.close()
    c = open_corpus(tmp_path / "c")
    assert_array_equal(c.labels("mass"), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="dt"):
        CorpusWriter(tmp_path / "d", metadata={"dt": -1.0})
    with pytest.raises(ValueError, match="JSON"):
        CorpusWriter(tmp_path / "e", metadata={"fn": print})


def test_dt_comes_from_metadata(tmp_path):
    rng = np.random.default_rng(8)
    with CorpusWriter(tmp_path / "c", metadata={"dt": 0.05, "seed": np.int64(3)}) as w:
        w.add(*batch(rng, 1))
    c = open_corpus(tmp_path / "c")
    assert c.dt == 0.05 and c.metadata["seed"] == 3


# --- corrupt or missing files ---------------------------------------------------------------------


def edit_manifest(path: Path, change) -> None:
    m = json.loads((path / "manifest.json").read_text())
    change(m)
    m["manifest_hash"] = store.content_hash(m)
    (path / "manifest.json").write_text(json.dumps(m))


def test_missing_manifest(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(CorpusError, match=r"empty/manifest\.json: no corpus manifest"):
        open_corpus(tmp_path / "empty")


def test_manifest_not_json(corpus_dir):
    path, _ = corpus_dir
    (path / "manifest.json").write_text("{ not json")
    with pytest.raises(CorpusError, match="not valid JSON"):
        open_corpus(path)


def test_wrong_format_and_version(corpus_dir):
    path, _ = corpus_dir
    edit_manifest(path, lambda m: m.update(version=99))
    with pytest.raises(CorpusError, match=r"manifest\.json: manifest field 'version' is 99"):
        open_corpus(path)
    edit_manifest(path, lambda m: m.update(version=store.VERSION, format="something-else"))
    with pytest.raises(CorpusError, match="field 'format'"):
        open_corpus(path)


def test_missing_field(corpus_dir):
    path, _ = corpus_dir
    m = json.loads((path / "manifest.json").read_text())
    del m["labels"]
    (path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(CorpusError, match="field 'labels' is missing"):
        open_corpus(path)


def test_missing_shard_file(corpus_dir):
    path, _ = corpus_dir
    (path / "shard_00002" / "actions.npy").unlink()
    with pytest.raises(CorpusError, match=r"shard_00002/actions\.npy is missing"):
        open_corpus(path)


def test_shape_mismatch(corpus_dir):
    path, _ = corpus_dir
    np.save(path / "shard_00001" / "states.npy", np.zeros((3, T - 1, 13), dtype=np.float32))
    with pytest.raises(CorpusError, match=r"shard_00001/states\.npy holds <f4 \(3, 11, 13\)"):
        open_corpus(path)


def test_truncated_file(corpus_dir):
    path, _ = corpus_dir
    f = path / "shard_00000" / "states.npy"
    f.write_bytes(f.read_bytes()[:-100])
    with pytest.raises(CorpusError, match=r"shard_00000/states\.npy"):
        open_corpus(path)


def test_verify_detects_changed_bytes(corpus_dir):
    path, _ = corpus_dir
    f = path / "shard_00003" / "actions.npy"
    raw = bytearray(f.read_bytes())
    raw[-1] ^= 0x01  # same shape and dtype, one bit of data changed
    f.write_bytes(bytes(raw))
    open_corpus(path)  # the cheap checks pass
    with pytest.raises(CorpusError, match=r"shard_00003/actions\.npy does not match its sha256"):
        open_corpus(path, verify=True)


def test_edited_manifest_fails_the_content_hash(corpus_dir):
    path, _ = corpus_dir
    m = json.loads((path / "manifest.json").read_text())
    m["labels"]["terrain"]["vocabulary"][0] = "ice rink"
    (path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(CorpusError, match="'manifest_hash' does not match"):
        open_corpus(path)


def test_codes_outside_vocabulary(corpus_dir):
    path, _ = corpus_dir
    edit_manifest(path, lambda m: m["labels"]["terrain"].update(vocabulary=["road"]))
    with pytest.raises(CorpusError, match="outside its vocabulary"):
        open_corpus(path)


def test_open_by_manifest_path_and_empty_corpus(tmp_path):
    write_example(tmp_path / "c")
    assert open_corpus(tmp_path / "c" / "manifest.json").n_trajectories == 11
    with CorpusWriter(tmp_path / "e"):
        pass
    e = open_corpus(tmp_path / "e")
    assert e.n_trajectories == 0 and e.shards == ()


# --- per-trajectory valid lengths -----------------------------------------------------------------


def test_lengths_round_trip_with_padding(tmp_path):
    rng = np.random.default_rng(11)
    s1, a1 = batch(rng, 3)
    s2, a2 = batch(rng, 3)
    s1[2, 2:] = np.nan  # padding past L = 2 may hold anything: the writer overwrites it
    given = s1.copy()
    with CorpusWriter(tmp_path / "c", shard_trajectories=2) as w:
        w.add(s1, a1, lengths=np.array([T, 5, 2], dtype=np.int32))
        w.add(s2, a2)  # no lengths: all T
    assert_array_equal(s1, given, strict=True)  # the caller's array is not modified
    c = open_corpus(tmp_path / "c", verify=True)
    # Shards of 2: [T, 5], [2, T], [T, T]; only the first two hold a shorter trajectory.
    assert_array_equal(c.lengths(), [T, 5, 2, T, T, T])
    assert c.lengths().dtype == np.int64 and c.variable_length
    assert [store._LENGTHS in s["files"] for s in c.manifest["shards"]] == [True, True, False]
    assert [s.lengths is not None for s in c.shards] == [True, True, False]
    states = np.concatenate([s1, s2]).astype(np.float32)
    actions = np.concatenate([a1, a2]).astype(np.float32)
    for j, length in enumerate([T, 5, 2, T, T, T]):
        got_s, got_a = c.trajectory(j)
        assert_array_equal(got_s[:length], states[j, :length])  # the valid part bit-exact
        assert_array_equal(got_a[:length], actions[j, :length])
        assert_array_equal(got_s[length:], np.broadcast_to(states[j, length - 1], (T - length, 13)))
        assert_array_equal(got_a[length:], np.zeros((T - length, 2)))
    with pytest.raises(ValueError):
        c.lengths()[0] = 3  # read-only


def test_corpus_without_lengths_opens_as_before(tmp_path):
    # A writer never given lengths (or given all T) writes no lengths.npy: the same files, manifest and
    # content hash as before lengths existed, and readers see L = T everywhere.
    write_example(tmp_path / "old")
    rng = np.random.default_rng(0)
    s1, a1 = batch(rng, 5)
    c = open_corpus(tmp_path / "old")
    assert all(set(s["files"]) == {"states.npy", "actions.npy", "labels/code.npy", "labels/mass.npy",
                                   "labels/model.npy", "labels/terrain.npy"} for s in c.manifest["shards"])
    assert not any((tmp_path / "old" / s.name / "lengths.npy").exists() for s in c.shards)
    assert_array_equal(c.lengths(), np.full(11, T))
    assert not c.variable_length
    with CorpusWriter(tmp_path / "a", shard_trajectories=2) as w:
        w.add(s1, a1)
    with CorpusWriter(tmp_path / "b", shard_trajectories=2) as w:
        w.add(s1, a1, lengths=T)
    assert open_corpus(tmp_path / "a").manifest_hash == open_corpus(tmp_path / "b").manifest_hash
    with CorpusWriter(tmp_path / "e"):
        pass
    assert open_corpus(tmp_path / "e").lengths().shape == (0,)


def test_lengths_are_validated(tmp_path):
    rng = np.random.default_rng(12)
    s, a = batch(rng, 2)
    w = CorpusWriter(tmp_path / "c")
    for bad, match in (([T, T + 1], r"lengths must be in \[2, T = 12\]"), ([1, T], r"lengths must be in"),
                       ([T], r"lengths must have shape \(2,\)"), ([5.0, 6.0], "lengths must be integers")):
        with pytest.raises(ValueError, match=match):
            w.add(s, a, lengths=np.array(bad))
    nan = s.copy()
    nan[0, 3, 0] = np.nan  # inside the valid part of L = 5: still refused
    with pytest.raises(ValueError, match="states of 1 of 2 trajectories are not finite"):
        w.add(nan, a, lengths=[5, T])
    w.close()


def test_lengths_outside_the_trajectory_are_refused(tmp_path):
    rng = np.random.default_rng(13)
    path = tmp_path / "c"
    with CorpusWriter(path) as w:
        w.add(*batch(rng, 2), lengths=[4, T])
    np.save(path / "shard_00000" / "lengths.npy", np.array([4, T + 1], dtype=np.int64))
    edit_manifest(path, lambda m: m["shards"][0]["files"]["lengths.npy"].update(
        sha256=store.file_sha256(path / "shard_00000" / "lengths.npy")))
    with pytest.raises(CorpusError, match=r"lengths in .*shard_00000/lengths.npy fall outside \[2, steps = 12\]"):
        open_corpus(path, verify=True)


def test_segment_pieces_group_by_source_bag_and_segment_in_start_order(tmp_path):
    states = np.zeros((7, 4, 13), dtype=np.float32)
    states[..., 6] = 1.0
    actions = np.zeros((7, 4, 2), dtype=np.float32)
    labels = {"source": np.array(["a", "a", "b", "a", "b", "a", "a"]), "bag": np.array(["run1"] * 7),
              "segment": np.array([0, 0, 0, 1, 0, 0, 0]),
              "start_s": np.array([4.0, 0.0, 0.0, 0.0, 2.0, 2.0, np.nan])}  # 6: no start, not a bag piece
    with CorpusWriter(tmp_path / "c", shard_trajectories=4) as w:
        w.add(states, actions, labels=labels)
    corpus = open_corpus(tmp_path / "c")
    # the same bag and segment in sources a and b are different recordings; in each, ordered by start_s
    assert sorted(corpus.segment_pieces()) == sorted([[1, 5, 0], [2, 4], [3], [6]])
    assert sorted(corpus.segment_pieces(np.array([0, 2, 4, 5]))) == sorted([[5, 0], [2, 4]])
    with CorpusWriter(tmp_path / "plain", shard_trajectories=4) as w:
        w.add(states, actions)
    assert open_corpus(tmp_path / "plain").segment_pieces() is None  # no segment labels: not bag pieces
