import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays
from numpy.testing import assert_allclose, assert_array_equal

from optcar_core import state as state13
from optcar_core.stack.history import (
    FIELDS,
    HistoryAssembler,
    HistoryRing,
    HistorySnapshot,
    pack,
    parse_step_label,
    step_label,
    unpack,
)

DT = 0.02


def s13(i):
    """A distinct 13-D state per index i (px = i)."""
    x = np.zeros(13)
    x[0], x[6], x[7] = i, 1.0, 0.1 * i
    return x


def grid(k):
    return (50000 + k) * DT


def test_fields_are_the_state_fields_then_the_action():
    assert FIELDS == ("px", "py", "pz", "qx", "qy", "qz", "qw", "vx", "vy", "vz", "wx", "wy", "wz", "v_cmd", "steer")
    assert FIELDS[:13] == state13.FIELDS


# --- ring ----------------------------------------------------------------------------------------------


def test_ring_wraps_around_oldest_first():
    ring = HistoryRing(4)
    for i in range(10):
        ring.push(float(i), s13(i), [i, -i])
        assert len(ring) == min(i + 1, 4) and ring.full == (i >= 3)
        stamps, states, actions = ring.arrays()
        # after pushing 0..i the ring holds the last min(i + 1, 4) of them, oldest first
        expected = np.arange(max(0, i - 3), i + 1, dtype=float)
        assert_array_equal(stamps, expected)
        assert_array_equal(states[:, 0], expected)
        assert_array_equal(actions, np.stack([expected, -expected], 1))


def test_ring_push_writes_in_place_and_arrays_are_copies():
    ring = HistoryRing(250)
    buffers = (ring._stamps, ring._states, ring._actions)
    for i in range(1000):
        ring.push(i * DT, s13(i), [1.0, 0.1])
    assert all(a is b for a, b in zip(buffers, (ring._stamps, ring._states, ring._actions)))
    stamps, states, actions = ring.arrays()
    assert states.shape == (250, 13) and actions.shape == (250, 2)
    assert_allclose(states[:, 0], np.arange(750, 1000))
    states[:] = np.nan  # a copy: the ring is untouched
    assert np.isfinite(ring.arrays()[1]).all()


@pytest.mark.parametrize("stamp, state, action, field", [
    (math.nan, s13(0), [0, 0], "stamp"),
    (0.0, np.r_[s13(0)[:12], np.inf], [0, 0], "state"),
    (0.0, s13(0), [np.nan, 0], "action"),
    (0.0, s13(0)[:12], [0, 0], "state"),
    (0.0, s13(0), [0, 0, 0], "action"),
])
def test_ring_rejects_bad_rows_and_stays_unchanged(stamp, state, action, field):
    ring = HistoryRing(2)
    ring.push(0.0, s13(0), [1, 2])
    ring.push(DT, s13(1), [3, 4])
    with pytest.raises(ValueError, match=field):
        ring.push(stamp, state, action)
    stamps, states, actions = ring.arrays()
    assert_array_equal(stamps, [0.0, DT])
    assert_array_equal(actions, [[1, 2], [3, 4]])


def test_ring_clear():
    ring = HistoryRing(3)
    for i in range(5):
        ring.push(float(i), s13(i), [0, 0])
    ring.clear()
    assert len(ring) == 0 and not ring.full and ring.steps == 3
    stamps, states, actions = ring.arrays()
    assert stamps.shape == (0,) and states.shape == (0, 13) and actions.shape == (0, 2)
    ring.push(9.0, s13(9), [1, 1])
    assert_array_equal(ring.arrays()[0], [9.0])


def test_ring_fill_gives_a_full_history_at_rest_on_the_grid():
    """fill: the car held one state and action for the whole history (a simulated run starting at rest);
    later pushes overwrite the oldest rows as usual."""
    ring = HistoryRing(4)
    ring.push(0.0, s13(7), [5, 5])
    ring.fill(10.0, s13(1), [0, 0], dt=DT)
    assert ring.full and len(ring) == 4
    stamps, states, actions = ring.arrays()
    assert_allclose(stamps, 10.0 - DT * np.array([4, 3, 2, 1]))
    assert_array_equal(states, np.tile(s13(1), (4, 1)))
    assert_array_equal(actions, np.zeros((4, 2)))
    ring.push(10.0, s13(2), [1, 2])
    stamps, states, actions = ring.arrays()
    assert_array_equal(states[:, 0], [1, 1, 1, 2])
    assert_array_equal(actions[-1], [1, 2])
    with pytest.raises(ValueError, match="state"):
        ring.fill(0.0, s13(0)[:12], [0, 0], dt=DT)
    with pytest.raises(ValueError, match="dt"):
        ring.fill(0.0, s13(0), [0, 0], dt=0.0)
    assert_array_equal(ring.arrays()[1][:, 0], [1, 1, 1, 2])  # unchanged by the refused fills


@pytest.mark.parametrize("steps", [0, -3, 2.5, True])
def test_ring_size_must_be_a_positive_integer(steps):
    with pytest.raises(ValueError, match="steps"):
        HistoryRing(steps)


# --- assembler -----------------------------------------------------------------------------------------


def test_assembler_zero_order_hold_pairs_each_state_with_the_command_applied_in_it():
    asm = HistoryAssembler(10, dt=DT)
    assert asm.snapshot() is None
    asm.on_state(grid(0), s13(0))       # no command yet: neutral
    asm.on_state(grid(1), s13(1))
    asm.on_command(grid(1), [2.0, 0.1])  # planned from s_1
    asm.on_state(grid(2), s13(2))
    asm.on_command(grid(2) + 0.004, [3.0, 0.2])  # stamp jitter below dt/2: still s_2's
    asm.on_command(grid(2) + 0.011, [9.0, 0.9])  # above dt/2 = 0.01: applies from s_3 on
    asm.on_state(grid(3), s13(3))
    asm.on_state(grid(4), s13(4))       # nothing new for s_3: the 9.0 command is held
    asm.on_state(grid(5), s13(5))       # and still held in s_4
    asm.on_command(grid(5), [4.0, -0.1])
    snap = asm.snapshot()
    assert_array_equal(snap.stamps, [grid(k) for k in range(5)])
    assert_array_equal(snap.states[:, 0], np.arange(5))
    assert_array_equal(snap.actions, [[0, 0], [2.0, 0.1], [3.0, 0.2], [9.0, 0.9], [9.0, 0.9]])
    assert snap.current_stamp == grid(5) and snap.current_state[0] == 5
    assert not snap.valid  # 5 of 10 rows
    assert asm.counts == {"states": 6, "commands": 4, "clears": 0, "gaps": 0, "ignored": 0}


def test_commands_out_of_order_and_duplicates_pick_the_largest_stamp_then_the_latest_arrival():
    asm = HistoryAssembler(5, dt=DT)
    asm.on_state(grid(0), s13(0))
    asm.on_command(grid(0), [1.0, 0.0])
    asm.on_command(grid(0) - DT, [5.0, 0.0])  # older, arriving late: never chosen over the newer one
    asm.on_command(grid(0), [2.0, 0.0])       # same stamp, later arrival: replaces 1.0
    asm.on_state(grid(1), s13(1))
    assert_array_equal(asm.snapshot().actions, [[2.0, 0.0]])


def test_a_gap_clears_the_ring_and_drops_the_state_before_it():
    asm = HistoryAssembler(5, dt=DT)
    for k in range(4):
        asm.on_state(grid(k), s13(k))
    asm.on_state(grid(4) + 0.004, s13(4))  # within dt/4 = 5 ms: consecutive
    assert len(asm.snapshot().states) == 4
    asm.on_state(grid(6), s13(6))  # one step missing
    snap = asm.snapshot()
    assert len(snap.states) == 0 and snap.current_stamp == grid(6) and asm.counts["gaps"] == 1
    for k in range(7, 12):
        asm.on_state(grid(k), s13(k))
    snap = asm.snapshot()
    assert snap.valid and len(snap.states) == 5
    assert_array_equal(snap.states[:, 0], np.arange(6, 11))  # s_5 never existed, s_4 was dropped


def test_stamps_not_after_the_current_state_are_ignored():
    asm = HistoryAssembler(3, dt=DT)
    asm.on_state(grid(0), s13(0))
    asm.on_state(grid(1), s13(1))
    asm.on_state(grid(1), s13(99))   # duplicate
    asm.on_state(grid(0), s13(98))   # older
    snap = asm.snapshot()
    assert snap.current_state[0] == 1 and len(snap.states) == 1
    assert asm.counts["ignored"] == 2 and asm.counts["gaps"] == 0


def test_valid_only_when_full_and_consecutive():
    asm = HistoryAssembler(3, dt=DT)
    valid = []
    for k in range(6):
        asm.on_state(grid(k), s13(k))
        valid.append(asm.snapshot().valid)
    # rows: 0, 1, 2, 3 (full with k = 3), ...
    assert valid == [False, False, False, True, True, True]


def test_clear_forgets_states_and_commands():
    asm = HistoryAssembler(3, dt=DT)
    asm.on_state(grid(0), s13(0))
    asm.on_command(grid(0), [5.0, 0.3])
    asm.on_state(grid(1), s13(1))
    asm.clear()
    assert asm.snapshot() is None and asm.counts["clears"] == 1
    # after a clock jump, time restarts earlier: accepted, and the old command is not held
    asm.on_state(grid(-100), s13(7))
    asm.on_state(grid(-99), s13(8))
    snap = asm.snapshot()
    assert_array_equal(snap.actions, [[0.0, 0.0]])
    assert snap.current_state[0] == 8


def test_snapshot_is_a_copy():
    asm = HistoryAssembler(3, dt=DT)
    asm.on_state(grid(0), s13(0))
    asm.on_state(grid(1), s13(1))
    snap = asm.snapshot()
    snap.states[:] = -1.0
    snap.current_state[:] = -1.0
    again = asm.snapshot()
    assert again.states[0, 0] == 0 and again.current_state[0] == 1


def test_non_finite_inputs_are_errors_naming_the_call():
    asm = HistoryAssembler(3, dt=DT)
    with pytest.raises(ValueError, match="on_state state"):
        asm.on_state(0.0, np.full(13, np.nan))
    with pytest.raises(ValueError, match="on_command action"):
        asm.on_command(0.0, [np.inf, 0.0])
    with pytest.raises(ValueError, match="on_command stamp"):
        asm.on_command(math.nan, [0.0, 0.0])
    assert asm.snapshot() is None


# --- pack / unpack ---------------------------------------------------------------------------------------


def _snapshot(states, actions, current):
    n = len(states)
    return HistorySnapshot(np.arange(n) * DT, states, actions, n * DT, current, False)


finite = st.floats(-1e3, 1e3, allow_nan=False, width=64)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 12).flatmap(lambda n: st.tuples(
    arrays(np.float64, (n, 13), elements=finite), arrays(np.float64, (n, 2), elements=finite),
    arrays(np.float64, (13,), elements=finite))))
def test_pack_unpack_round_trip(parts):
    states, actions, current = parts
    n = len(states)
    packed = pack(_snapshot(states, actions, current))
    assert packed.dtype == np.float32 and packed.shape == (n + 1, 15)
    assert_array_equal(packed[n, 13:], [0.0, 0.0])  # the current state carries no action
    back = unpack(packed)
    # exact up to the float32 cast of the message
    assert_array_equal(back.states, states.astype(np.float32))
    assert_array_equal(back.actions, actions.astype(np.float32))
    assert_array_equal(back.current_state, current.astype(np.float32))
    flat = unpack(packed.ravel())  # Float32MultiArray.data is flat, row-major
    assert_array_equal(flat.current_state, back.current_state)
    assert flat.states.shape == (n, 13)


def test_pack_layout_by_hand():
    states = np.arange(26, dtype=float).reshape(2, 13)
    actions = np.array([[1.5, -0.25], [2.5, 0.125]])
    packed = pack(_snapshot(states, actions, np.full(13, 7.0)))
    # row 1 = s_{t-1} then a_{t-1}; row 2 = s_t, then zeros
    assert_array_equal(packed[1], np.r_[np.arange(13, 26), 2.5, 0.125])
    assert_array_equal(packed[2], np.r_[np.full(13, 7.0), 0.0, 0.0])
    states_b, actions_b, current_b = unpack(packed)
    assert_array_equal(actions_b, actions)
    assert_array_equal(current_b, np.full(13, 7.0))


@pytest.mark.parametrize("shape", [(3, 14), (0, 15), (2, 3, 15), (31,)])
def test_unpack_rejects_wrong_shapes(shape):
    with pytest.raises(ValueError, match="history array"):
        unpack(np.zeros(shape, dtype=np.float32))


def test_step_label_round_trip():
    assert step_label((1700000000, 5)) == "step;stamp=1700000000.000000005"
    assert parse_step_label("step;stamp=1700000000.000000005") == (1700000000, 5)
    # 12.34 s: sec 12, nanosec 340000000 (float rounding below 1 ns is rounded away)
    assert step_label(12.34) == "step;stamp=12.340000000"
    assert step_label(2.9999999999) == "step;stamp=3.000000000"  # the rounding carries into sec
    with pytest.raises(ValueError, match="label"):
        parse_step_label("step")
    with pytest.raises(ValueError, match="stamp"):
        step_label(-1.0)


def test_history_config_bounds_name_the_field():
    from optcar_core.stack.history import HistoryConfig

    assert (HistoryConfig().steps, HistoryConfig().dt) == (250, 0.02)
    for changes, field in (({"steps": 0}, "steps"), ({"steps": 5001}, "steps"), ({"dt": 0.0}, "dt"),
                           ({"steps": 2.5}, "steps")):
        with pytest.raises(ValueError, match=f"HistoryConfig.{field}"):
            HistoryConfig(**changes)
