"""Bag -> corpus: windows from 200 Hz odometry with jitter and a gap, ZOH actions, bad input, the CLI."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose, assert_array_equal

from optcar_core.bags import BagWriter, command_msg, odometry_msg
from optcar_core.cli import main
from optcar_core.data.from_bag import (
    ToDatasetConfig,
    bag_to_segments,
    bags_to_dataset,
    cut_trajectories,
    resample_odometry,
)
from optcar_core.data.store import open_corpus
from optcar_core.data.windows import WindowIndex, WindowSampler
from optcar_core.geometry import yaw_from_quat
from optcar_core.stack.odometry import IngestConfig

ODOM, CMD = "nav_msgs/msg/Odometry", "sensor_msgs/msg/JointState"
W, V = 0.3, 2.0  # yaw rate rad/s, world speed along x m/s
CONFIG = ToDatasetConfig(steps=350)  # M = 250, N = 50


def _state(t: float) -> np.ndarray:
    yaw = W * t
    return np.array([V * t, 0.0, 0.0, 0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2),
                     V * np.cos(yaw), -V * np.sin(yaw), 0.0, 0.0, 0.0, W])


def _odom_stamps() -> np.ndarray:
    rng = np.random.default_rng(0)
    a = 9.9995 + 0.005 * np.arange(1600)                  # segment A: 9.9995 .. 17.9945
    b = a[-1] + 0.5 + 0.005 * np.arange(600)              # a 0.5 s gap, then B: 18.4945 .. 21.4895
    t = np.concatenate([a, b])
    jitter = rng.uniform(-0.001, 0.001, t.size)
    jitter[[0, 1599, 1600, 2199]] = 0.0                    # the ends of both segments exactly as above
    return t + jitter


def _commands():
    """50 Hz commands stamped 7 ms after the grid, k = 500 .. 1079 (10.007 .. 21.587 s)."""
    stamps = {k: k * 0.02 + 0.007 for k in range(500, 1080)}
    return [(t, "/optcar/cmd", CMD, command_msg(t, 0.01 * k, -0.001 * k)) for k, t in stamps.items()]


def _write_records(path, records):
    """``(t, topic, msgtype, msg)`` records into a bag, in time order (log time = t)."""
    with BagWriter(path) as w:
        for t, topic, msgtype, msg in sorted(records, key=lambda r: r[0]):
            w.add(topic, msgtype, int(t * 1e9), msg)
    return path


def _write_drive(path, *, odom=True, cmd=True, odom_type=ODOM):
    """Odometry at ``_odom_stamps`` and 50 Hz commands stamped 7 ms after each grid time from 10.00 s
    (``v_cmd = 0.01 k``, ``steer = -0.001 k``), written interleaved in time order."""
    records = []
    if odom:
        for t in _odom_stamps():
            msg = odometry_msg(t, _state(t)) if odom_type == ODOM else command_msg(t, 0.0, 0.0)
            records.append((t, "/odom", odom_type, msg))
    return _write_records(path, records + (_commands() if cmd else []))


def test_jittered_200hz_with_a_gap_gives_the_expected_windows(tmp_path):
    segments, report = bag_to_segments(_write_drive(tmp_path / "bag"), CONFIG)
    # Segment A: odometry 9.9995 .. 17.9945 s -> grid 10.00 .. 17.98 (k = 500 .. 899, 400 states).
    # The first command is stamped 10.007, so 10.00 has none (1 state dropped, no_command) and
    # 10.02 .. 17.98 (399 states) is kept. Gap 0.5 s > 0.1 s: split. Segment B: 18.4945 .. 21.4895 s
    # -> grid 18.50 .. 21.48 (150 states) < M + N + 1 = 301: dropped (short).
    # Windows of A: 399 - (250 + 50) = 99.
    assert report.kept == [(pytest.approx(10.02), pytest.approx(17.98), 399)]
    assert [(d.reason, d.steps) for d in report.dropped] == [("no_command", 1), ("short", 150)]
    assert [r for _, r in report.splits] == ["gap"]
    assert report.counts["windows"] == 99
    assert report.counts["odom_messages"] == 2200 and report.counts["dropped"] == 0
    (seg,) = segments
    assert_allclose(seg.stamps, 0.02 * np.arange(501, 900), atol=1e-9)
    # Position is linear in time, and the orientation turns at a constant rate: both exact on the grid.
    assert_allclose(seg.states[:, 0], V * seg.stamps, atol=1e-9)
    dyaw = yaw_from_quat(seg.states[:, 3:7]) - W * seg.stamps
    # (slerp's small-angle series of geometry.quat_slerp is accurate to about 1e-8 rad here)
    assert_allclose(np.remainder(dyaw + np.pi, 2 * np.pi) - np.pi, 0.0, atol=1e-7)
    # ZOH: the action at g_k is the command stamped g_{k-1} + 0.007 s, v = 0.01 (k - 1), steer = -0.001 (k - 1).
    k = np.arange(501, 900) - 1
    assert_allclose(seg.actions, np.stack([0.01 * k, -0.001 * k], 1))


def test_to_dataset_writes_a_corpus_the_trainer_reads(tmp_path):
    bag = _write_drive(tmp_path / "bag")
    summary = bags_to_dataset([bag], tmp_path / "corpus", terrain="road", config=CONFIG, show_progress=False)
    # 399 states, T = 350, stride P = 350 - 300 = 50: a full piece at 0 (350 states, windows 0 .. 49) and
    # the remainder at 50 (399 - 50 = 349 states, padded to 350; windows 50 .. 98, 349 - 300 = 49 of them).
    # 50 + 49 = 99 windows stored, each once: the 399 - 300 = 99 distinct windows of the segment.
    assert cut_trajectories(399, steps=350, span=300) == [0, 50]
    assert (summary["trajectories"], summary["windows"], summary["stored_windows"]) == (2, 99, 99)
    corpus = open_corpus(tmp_path / "corpus", verify=True)
    assert corpus.steps == 350 and corpus.dt == 0.02
    assert_array_equal(corpus.lengths(), [350, 349])
    assert corpus.metadata["terrain"] == "road" and corpus.metadata["generator"] == "optcar bag to-dataset"
    assert list(corpus.labels("terrain")) == ["road", "road"]
    assert_allclose(corpus.labels("start_s"), [10.02, 10.02 + 50 * 0.02], atol=1e-9)
    index = WindowIndex(corpus, history=250, horizon=50)
    assert len(index) == 99
    traj, start = index[np.arange(99)]
    assert_array_equal(traj, [0] * 50 + [1] * 49)
    assert_array_equal(start, np.r_[np.arange(50), np.arange(49)])
    states, actions = corpus.trajectory(1)
    assert_allclose(states[:349, 0], V * (10.02 + 0.02 * (50 + np.arange(349))), atol=1e-4)  # float32
    assert_allclose(actions[0], [0.01 * 550, -0.001 * 550], rtol=1e-6)
    # The padding step 349: the last valid state again, a zero action.
    assert_array_equal(states[349], states[348])
    assert_array_equal(actions[349], [0.0, 0.0])


def test_cut_trajectories_counts_by_hand():
    # span 300 (M + N), T = 350, P = 50. A piece at s holds min(350, L - s) states, L - s - 300 windows.
    assert cut_trajectories(300, steps=350, span=300) == []          # 300 states: no window
    assert cut_trajectories(301, steps=350, span=300) == [0]         # one piece of 301: 1 window
    assert cut_trajectories(350, steps=350, span=300) == [0]         # exactly T: 50 windows
    assert cut_trajectories(351, steps=350, span=300) == [0, 50]     # 350 + 301 states: 50 + 1 = 51
    assert cut_trajectories(400, steps=350, span=300) == [0, 50]     # two full pieces: 100 = 400 - 300
    assert cut_trajectories(401, steps=350, span=300) == [0, 50, 100]  # 50 + 50 + 1 = 101
    for length in range(301, 1000, 7):  # every window once: the counts add up to L - 300
        starts = np.array(cut_trajectories(length, steps=350, span=300))
        assert (np.minimum(350, length - starts) - 300).min() >= 1
        assert (np.minimum(350, length - starts) - 300).sum() == length - 300


def _write_segment(path, n_odom: int):
    """Odometry at exactly 200 Hz from 9.9995 s (``n_odom`` samples) and the 50 Hz commands of ``_write_drive``."""
    records = [(t, "/odom", ODOM, odometry_msg(t, _state(t))) for t in 9.9995 + 0.005 * np.arange(n_odom)]
    return _write_records(path, records + _commands())


def test_segment_shorter_than_t_is_kept_padded(tmp_path):
    # 1402 odometry samples: 9.9995 .. 17.0045 s -> grid 10.00 .. 17.00 (351 states); 10.00 has no command,
    # so 10.02 .. 17.00 = 350 states are kept. With the default T = 500 (> 350) this was dropped before;
    # now it is one trajectory of length 350, padded to 500, holding 350 - (250 + 50) = 50 windows.
    bag = _write_segment(tmp_path / "bag", 1402)
    summary = bags_to_dataset([bag], tmp_path / "corpus", config=ToDatasetConfig(), show_progress=False)
    (report,) = summary["reports"]
    assert [k["steps"] for k in report["kept"]] == [350]
    assert [d["reason"] for d in report["dropped"]] == ["no_command"]
    assert (summary["trajectories"], summary["steps"], summary["windows"],
            summary["stored_windows"]) == (1, 500, 50, 50)
    corpus = open_corpus(tmp_path / "corpus")
    assert_array_equal(corpus.lengths(), [350])
    index = WindowIndex(corpus, history=250, horizon=50)
    assert len(index) == 50
    traj, start = index[np.arange(50)]
    assert_array_equal(traj, 0)
    assert_array_equal(start, np.arange(50))
    assert start.max() + index.span == 350  # the last window ends at the last valid state, none reaches 350+
    # Every window read through the sampler is recorded data: px = V t on the grid of the segment.
    windows = list(WindowSampler(corpus, index, batch_size=16, seed=0))
    assert sum(w.start.numel() for w in windows) == 50
    for w in windows:
        t = 10.02 + 0.02 * (w.start[:, None] + 250 + 1 + torch.arange(50))  # times of the future states
        assert_allclose(w.future_states[..., 0].numpy(), V * t.numpy(), atol=1e-4)
        assert (w.start + index.span <= 350).all()
    states, actions = corpus.trajectory(0)
    assert_array_equal(states[350:], np.broadcast_to(states[349], (150, 13)))
    assert_array_equal(actions[350:], 0.0)


def test_bad_input_is_reported_naming_bag_and_topic(tmp_path):
    no_cmd = _write_drive(tmp_path / "no_cmd", cmd=False)
    segments, report = bag_to_segments(no_cmd, CONFIG)
    assert segments == [] and any(str(no_cmd) in p and "/optcar/cmd" in p and "missing" in p for p in report.problems)
    wrong = _write_drive(tmp_path / "wrong", odom_type=CMD)
    segments, report = bag_to_segments(wrong, CONFIG)
    assert segments == [] and any("/odom has type sensor_msgs/msg/JointState, expected nav_msgs" in p
                                  for p in report.problems)
    segments, report = bag_to_segments(tmp_path / "nowhere", CONFIG)
    assert segments == [] and "no such file" in report.problems[0]


def test_truncated_bag_uses_the_readable_part(tmp_path):
    bag = _write_drive(tmp_path / "bag")
    (file,) = bag.glob("*.mcap")
    data = file.read_bytes()
    file.write_bytes(data[: int(len(data) * 0.7)])
    segments, report = bag_to_segments(bag, ToDatasetConfig(steps=301))
    assert any("truncated or damaged" in p for p in report.problems)
    assert 0 < report.counts["odom_messages"] < 2200 and len(segments) >= 1


def test_cli_exit_codes_and_json(tmp_path, capsys):
    good = _write_drive(tmp_path / "good")
    bad = _write_drive(tmp_path / "bad", cmd=False)
    rc = main(["bag", "to-dataset", str(good), str(bad), "--out", str(tmp_path / "c"), "--steps", "350",
               "--terrain", "road", "--json", "--no-progress"])
    out = capsys.readouterr()
    assert rc == 0
    summary = json.loads(out.out)
    assert summary["usable_bags"] == 1 and summary["trajectories"] == 2
    assert f"bag {bad}" in out.err and "/optcar/cmd" in out.err
    rc = main(["bag", "to-dataset", str(bad), "--out", str(tmp_path / "d"), "--no-progress"])
    assert rc == 1 and "nothing usable" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()
    assert main(["bag", "info", str(good), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert {t["name"]: t["count"] for t in info["topics"]} == {"/odom": 2200, "/optcar/cmd": 580}
    assert info["intact"] is True and info["damage"] == []


@pytest.mark.parametrize("rate", [20.0, 400.0])
def test_any_rate_and_the_vectorized_engine_equals_the_ingest(rate):
    # Messy odometry at `rate`: jitter, a NaN, a non-unit quaternion, a wrong frame, a reordered pair,
    # a localisation jump, a gap and a clock jump; both engines give the same grid, resets and counts.
    rng = np.random.default_rng(int(rate))
    n = int(rate * 12)
    h = 1.0 / rate
    t = 5.0 + h * np.arange(n) + rng.uniform(-0.1, 0.1, n) * h
    t[n // 2:] += 0.3
    t[3 * n // 4:] -= 4.0
    t[[10, 11]] = t[[11, 10]]
    states = np.stack([_state(x) for x in t])
    states[n // 3:, 1] += 1.0
    states[20, 0] = np.nan
    states[30, 6] = 1.2
    frames = np.array(["odom"] * n)
    frames[40] = "map"
    children = np.array(["base_link"] * n)
    cfg = IngestConfig(max_age=0.0, confirm=1)
    a_runs, a_resets, a_counts = resample_odometry(t, states, frames, children, cfg)
    b_runs, b_resets, b_counts = resample_odometry(t, states, frames, children, cfg, engine="ingest")
    assert a_counts.as_dict() == b_counts.as_dict()
    reasons = [r.reason.value for r in a_resets]
    assert reasons == [r.reason.value for r in b_resets]
    assert {"localisation_jump", "gap", "clock_jump"} <= set(reasons)
    assert_allclose([r.stamp for r in a_resets], [r.stamp for r in b_resets], rtol=0, atol=0)
    assert [r.k.tolist() for r in a_runs] == [r.k.tolist() for r in b_runs]
    for ra, rb in zip(a_runs, b_runs):
        assert_allclose(ra.states, rb.states, rtol=0, atol=1e-12)
    # 12 s of odometry: most of its 600 grid steps are emitted (the splits cost a few each).
    assert 0.8 * 600 < sum(r.k.size for r in a_runs) <= 600


def _write_long_drive(path, seconds=40):
    """``seconds`` of 200 Hz odometry from 10 s and 50 Hz commands (log time = stamp): seven MCAP
    chunks of 1 MiB for 40 s."""
    t = 10.0 + 0.005 * np.arange(int(seconds * 200))
    records = [(x, "/odom", ODOM, odometry_msg(x, _state(x))) for x in t]
    records += [(k * 0.02 + 0.007, "/optcar/cmd", CMD, command_msg(k * 0.02 + 0.007, 0.01 * k, -0.001 * k))
                for k in range(500, 500 + seconds * 50)]
    return _write_records(path, records)


def _flip_chunk(bag, number):
    """Flip a byte in the middle of chunk ``number``'s compressed data; returns the chunk's header."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    (file,) = bag.glob("*.mcap")
    found, start = [], 0
    with open(file, "rb") as f:
        for record in StreamReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                found.append((start + 9 + 8 + 8 + 8 + 4 + 4 + len(record.compression) + 8, record))
            start = f.tell()
    data_at, chunk = found[number]
    data = bytearray(file.read_bytes())
    data[data_at + len(chunk.data) // 2] ^= 0xFF
    file.write_bytes(bytes(data))
    return file, chunk


def test_a_damaged_chunk_is_salvaged_around_and_the_manifest_says_what_was_lost(tmp_path):
    bag = _write_long_drive(tmp_path / "bag")
    file, chunk = _flip_chunk(bag, 3)
    lo, hi = chunk.message_start_time / 1e9, chunk.message_end_time / 1e9
    segments, report = bag_to_segments(bag, CONFIG)
    (lost,) = report.lost
    assert (lost["kind"], lost["chunk"], lost["file"]) == ("chunk", 3, str(file))
    assert (lost["start_ns"], lost["end_ns"]) == (chunk.message_start_time, chunk.message_end_time)
    assert lost["messages"]["/odom"] > 1000
    assert any(f"bag file {file}: chunk 3" in p for p in report.problems)
    # The odometry before and after the lost span is kept (a gap split it), and nothing of the span.
    assert len(segments) == 2 and "gap" in [r for _, r in report.splits]
    for seg in segments:
        assert seg.stamps[-1] < lo or seg.stamps[0] > hi
    assert segments[0].stamps[0] < lo and segments[1].stamps[-1] > hi

    summary = bags_to_dataset([bag], tmp_path / "corpus", config=CONFIG, show_progress=False)
    assert summary["complete"] is False and summary["lost"] == [{"bag": str(bag), **lost}]
    manifest = json.loads((tmp_path / "corpus" / "manifest.json").read_text())
    assert manifest["complete"] is False and manifest["lost"] == summary["lost"]
    corpus = open_corpus(tmp_path / "corpus")  # written to its end: it reads without allow_incomplete
    assert corpus.complete is False and corpus.lost == summary["lost"]
    assert corpus.n_trajectories == summary["trajectories"] > 0


def test_a_whole_bag_gives_a_complete_corpus(tmp_path):
    summary = bags_to_dataset([_write_drive(tmp_path / "bag")], tmp_path / "c", config=CONFIG, show_progress=False)
    manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert summary["complete"] is True and summary["lost"] == [] and manifest["complete"] is True
    assert "lost" not in manifest


def test_a_truncated_bag_gives_an_incomplete_corpus(tmp_path):
    bag = _write_long_drive(tmp_path / "bag", seconds=20)
    (file,) = bag.glob("*.mcap")
    file.write_bytes(file.read_bytes()[: int(file.stat().st_size * 0.6)])
    summary = bags_to_dataset([bag], tmp_path / "c", config=CONFIG, show_progress=False)
    (lost,) = summary["lost"]
    assert lost["kind"] == "truncated" and lost["file"] == str(file) and lost["messages"] is None
    assert lost["offset"] < file.stat().st_size and lost["start_ns"] > 10 * 10**9
    manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert manifest["complete"] is False and manifest["lost"] == summary["lost"]


def test_cli_info_and_to_dataset_on_a_damaged_bag(tmp_path, capsys):
    bag = _write_long_drive(tmp_path / "bag")
    file, _ = _flip_chunk(bag, 3)
    assert main(["bag", "info", str(bag), "--json"]) == 1  # something is lost: not healthy
    info = json.loads(capsys.readouterr().out)
    assert info["intact"] is False and [(d["kind"], d["chunk"], d["file"]) for d in info["damage"]] == [
        ("chunk", 3, str(file))]
    assert info["files"][0]["chunks"] >= 6 and info["files"][0]["unchecked_chunks"] == 0
    assert main(["bag", "info", str(bag)]) == 1
    text = capsys.readouterr().out
    assert "DAMAGED" in text and f"bag file {file}: chunk 3" in text
    rc = main(["bag", "to-dataset", str(bag), "--out", str(tmp_path / "c"), "--steps", "350", "--no-progress"])
    out = capsys.readouterr()
    assert rc == 0 and f"bag file {file}: chunk 3" in out.err and "complete: false" in out.out
    assert "Traceback" not in out.err


def test_the_vectorized_engine_transcribes_the_ingest_without_confirmation():
    """Offline the ingest resets at the first discontinuous sample (confirm = 1); the vectorized
    engine knows no other value, and says so."""
    assert ToDatasetConfig().ingest.confirm == 1
    with pytest.raises(ValueError, match="ToDatasetConfig.ingest.confirm must be 1"):
        ToDatasetConfig(ingest=IngestConfig(max_age=0.0))
    ToDatasetConfig(ingest=IngestConfig(max_age=0.0), engine="ingest")
    t = 10.0 + 0.02 * np.arange(10)
    args = (t, np.stack([_state(x) for x in t]), np.array(["odom"] * 10), np.array(["base_link"] * 10))
    with pytest.raises(ValueError, match="IngestConfig.confirm = 3"):
        resample_odometry(*args, IngestConfig(max_age=0.0))
    runs, _, _ = resample_odometry(*args, IngestConfig(max_age=0.0), engine="ingest")
    assert [r.k.tolist() for r in runs] == [list(range(500, 510))]


# --------------------------------------------------------------------------- hand driving: teleop and pulses

TELEOP = "/optcar/teleop/cmd"


def test_a_teleop_bag_gives_its_commands(tmp_path):
    """Hand driving: the commands are on the teleop topic only (no controller ran); the same windows as
    the autonomy bag of the first test, from the same commands."""
    records = [(t, "/odom", ODOM, odometry_msg(t, _state(t))) for t in _odom_stamps()]
    records += [(t, TELEOP, CMD, msg) for t, _, _, msg in _commands()]
    segments, report = bag_to_segments(_write_records(tmp_path / "bag", records), CONFIG)
    assert report.commands == "teleop" and report.counts["teleop_messages"] == 580
    assert report.kept == [(pytest.approx(10.02), pytest.approx(17.98), 399)] and report.counts["windows"] == 99
    k = np.arange(501, 900) - 1
    assert_allclose(segments[0].actions, np.stack([0.01 * k, -0.001 * k], 1))


def test_teleop_wins_over_autonomy_as_in_the_mux():
    from optcar_core.bags import CommandArrays, merge_commands

    auto = CommandArrays(np.array([1.00, 1.02, 1.04, 1.06, 1.20]), np.array([[1.0, 0.0]] * 5))
    teleop = CommandArrays(np.array([1.01, 1.03]), np.array([[-1.0, 0.1]] * 2))
    merged = merge_commands(auto, teleop, timeout=0.1)
    # autonomy at 1.02, 1.04, 1.06 lies within 0.1 s after a teleop command (1.01 or 1.03): dropped;
    # 1.00 comes before any teleop and 1.20 is 0.17 s after the last one: kept
    assert_allclose(merged.stamps, [1.00, 1.01, 1.03, 1.20])
    assert_allclose(merged.actions[:, 0], [1.0, -1.0, -1.0, 1.0])


def test_a_bag_of_pulse_widths_only_inverts_the_calibrated_maps(tmp_path):
    from optcar_core.bags import pulses_msg
    from optcar_core.control.pwm import ActuationConfig, EscMap, PulseRange, ServoMap

    actuation = ActuationConfig(esc=EscMap(v_full=8.0, v_reverse=2.0),
                                servo=ServoMap(pulses=PulseRange(1500.0, 1100.0, 1900.0), steer_max=0.4,
                                               reversed=True))
    records = [(t, "/odom", ODOM, odometry_msg(t, _state(t))) for t in _odom_stamps()]
    # esc 1750 us = effort +0.5 -> 4 m/s; servo 1300 us = unit -0.5, reversed -> +0.2 rad
    records += [(t, "/optcar/pwm", CMD, pulses_msg(t, 1750.0, 1300.0)) for t, _, _, _ in _commands()]
    bag = _write_records(tmp_path / "bag", records)
    segments, report = bag_to_segments(bag, dataclasses.replace(CONFIG, actuation=actuation))
    assert report.commands == "pwm" and report.counts["pwm_messages"] == 580 and report.counts["windows"] == 99
    assert_allclose(segments[0].actions, [[4.0, 0.2]] * 399)
    # the same bag with commands: cmd finds none and says which topics it tried
    _, report = bag_to_segments(bag, dataclasses.replace(CONFIG, commands="cmd"))
    assert any("commands missing: none on /optcar/cmd, /optcar/teleop/cmd (topics:" in p for p in report.problems)


def test_cli_reads_the_actuation_from_a_parameters_file(tmp_path, capsys):
    from optcar_core.bags import pulses_msg

    params = tmp_path / "car.yaml"
    params.write_text("/**:\n  ros__parameters:\n    actuation:\n      esc: {v_full: 6.0}\n")
    records = [(t, "/odom", ODOM, odometry_msg(t, _state(t))) for t in _odom_stamps()]
    records += [(t, "/optcar/pwm", CMD, pulses_msg(t, 1750.0, 1500.0)) for t, _, _, _ in _commands()]
    bag = _write_records(tmp_path / "bag", records)
    out = tmp_path / "corpus"
    assert main(["bag", "to-dataset", str(bag), "--out", str(out), "--steps", "350", "--actuation", str(params),
                 "--no-progress", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["reports"][0]["commands"] == "pwm"
    _, actions = open_corpus(out).trajectory(0)
    assert_allclose(actions[0], [0.5 * 6.0, 0.0], rtol=1e-6)  # effort 0.5 x v_full 6 m/s
    bad = tmp_path / "bad.yaml"
    bad.write_text("pwm_output:\n  ros__parameters:\n    backend: topic\n")
    assert main(["bag", "to-dataset", str(bag), "--out", str(tmp_path / "c2"), "--actuation", str(bad)]) == 2
    assert "no actuation: block" in capsys.readouterr().err
