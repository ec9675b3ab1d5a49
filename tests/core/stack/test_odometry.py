import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from optcar_core.config import Bounds, field_bounds
from optcar_core.geometry import quat_from_axis_angle, quat_mul, yaw_from_quat
from optcar_core.stack.odometry import (
    DropReason,
    GridState,
    IngestConfig,
    OdometryIngest,
    OdomSample,
    Reset,
    ResetReason,
    grid_index,
)
from optcar_core.state import QUAT, from_planar

DT = 0.02
IMMEDIATE = IngestConfig(confirm=1)  # a discontinuity resets at its first sample (no confirmation)
T0 = 1000.0  # a start stamp on the grid (k = 50000), away from zero like a real clock

# The analytic trajectory: constant body velocity (V, 0) and constant yaw rate W, i.e. a circle of radius
# R = V / W through the origin with heading YAW0 at t = T0.
V, W, YAW0 = 3.0, 0.8, 0.3
R = V / W


def truth(t):
    """(px, py, yaw) at times t of the constant-velocity, constant-yaw-rate trajectory."""
    yaw = YAW0 + W * (np.asarray(t) - T0)
    return R * (np.sin(yaw) - np.sin(YAW0)), -R * (np.cos(yaw) - np.cos(YAW0)), yaw


def sample(t, *, frame="odom", child="base_link"):
    px, py, yaw = truth(t)
    return OdomSample(t, from_planar(np.float64(px), np.float64(py), np.float64(yaw), np.float64(V), np.float64(0.0),
                                     np.float64(W)), frame, child)


def grid_states(outputs):
    return [o for o in outputs if isinstance(o, GridState)]


def run(ingest, samples, **kw):
    out = []
    for s in samples:
        out += ingest.push(s, **kw)
    return out


def chord_bound(h):
    # Linear interpolation of a C2 curve over an interval h errs by at most h^2/8 max|p''|; on the circle
    # |p''| = V W (centripetal acceleration): V W h^2 / 8 = 3 * 0.8 * h^2 / 8 = 0.3 h^2
    # (7.5e-6 m at 200 Hz, 7.5e-4 m at 20 Hz). The small extra margin covers float rounding.
    return V * W * h * h / 8.0 * 1.01 + 1e-9


# --- pass-through and resampling ---------------------------------------------------------------------


def test_50hz_on_the_grid_passes_through_unchanged():
    ingest = OdometryIngest()
    samples = [sample((50000 + k) * DT) for k in range(100)]
    outs = [ingest.push(s) for s in samples]
    assert all(len(o) == 1 and isinstance(o[0], GridState) for o in outs)
    for s, (g,) in zip(samples, outs):
        assert g.stamp == s.stamp
        # bit-for-bit except the quaternion, which is divided by its norm (1 within 1 ulp or so)
        assert_array_equal(np.delete(g.state, np.r_[QUAT]), np.delete(s.state, np.r_[QUAT]))
        assert_allclose(g.state[QUAT], s.state[QUAT], rtol=0, atol=1e-15)
    assert ingest.counts.published == 100 and ingest.counts.accepted == 100


def test_on_grid_sample_with_an_exactly_unit_quaternion_is_bit_for_bit_and_its_stamp_snapped():
    ingest = OdometryIngest()
    state = np.array([1.0, 2.0, 0.1, 0, 0, 0, 1.0, 2.5, 0.1, 0, 0, 0, 0.2])
    out = []
    for k in range(5):
        s = state.copy()
        s[0] += 2.5 * k * DT
        # stamps 0.4 us off the grid are still on it (tolerance 1 us) and come out snapped
        out += ingest.push(OdomSample(T0 + k * DT + 4e-7, s, "odom", "base_link"))
        assert_array_equal(out[-1].state, s)
    assert [g.stamp for g in out] == [(50000 + k) * DT for k in range(5)]
    assert [grid_index(g.stamp) for g in out] == list(range(50000, 50005))


def _check_against_truth(gs, h):
    stamps = np.array([g.stamp for g in gs])
    states = np.stack([g.state for g in gs])
    px, py, yaw = truth(stamps)
    # A sample within GRID_TOLERANCE = 1 us of a grid time is emitted as it is, at the grid time: that
    # adds up to V * 1e-6 = 3e-6 m and W * 1e-6 = 8e-7 rad to the interpolation error.
    snap = 1e-6
    assert_allclose(states[:, 0], px, rtol=0, atol=chord_bound(h) + V * snap)
    assert_allclose(states[:, 1], py, rtol=0, atol=chord_bound(h) + V * snap)
    # Slerp about the fixed z axis is linear in the angle: exact up to rounding (and the snap).
    assert_allclose(np.unwrap(yaw_from_quat(states[:, QUAT])), yaw, rtol=0, atol=W * snap + 1e-9)
    assert_allclose(np.linalg.norm(states[:, QUAT], axis=1), 1.0, rtol=0, atol=1e-12)
    # a constant body twist interpolates to itself
    assert_allclose(states[:, 7:], np.tile([V, 0, 0, 0, 0, W], (len(gs), 1)), rtol=0, atol=1e-12)


def test_200hz_gives_every_grid_point_once_matching_the_trajectory():
    h, offset = 1 / 200, 0.0013  # samples off the grid
    ingest = OdometryIngest()
    times = T0 + offset + h * np.arange(400)
    outs = [grid_states(ingest.push(sample(t))) for t in times]
    gs = [g for o in outs for g in o]
    # every grid time in (t_first, t_last]: k = 50001 .. floor((T0 + 0.0013 + 1.995) / 0.02) = 50099
    assert [grid_index(g.stamp) for g in gs] == list(range(50001, 50100))
    assert_allclose([g.stamp for g in gs], DT * np.arange(50001, 50100), rtol=0, atol=1e-9)
    # four samples per grid point: one of each four pushes emits
    assert sum(len(o) for o in outs[1:]) == len(gs) and max(len(o) for o in outs) == 1
    _check_against_truth(gs, h)


def test_20hz_gives_two_or_three_grid_points_per_sample():
    h, offset = 1 / 20, 0.007
    ingest = OdometryIngest()
    times = T0 + offset + h * np.arange(60)
    outs = [grid_states(ingest.push(sample(t))) for t in times]
    assert outs[0] == [] and {len(o) for o in outs[1:]} == {2, 3}
    gs = [g for o in outs for g in o]
    # every grid time in (T0 + 0.007, T0 + 0.007 + 59 * 0.05 = T0 + 2.957]: k = 50001 .. 50147
    assert [grid_index(g.stamp) for g in gs] == list(range(50001, 50148))
    _check_against_truth(gs, h)


@settings(max_examples=40, deadline=None)
@given(rate=st.floats(20.0, 400.0), offset=st.floats(0.0, 0.02), jitter_seed=st.integers(0, 2**16))
def test_any_rate_20_to_400hz_gives_consecutive_grid_states_on_the_trajectory(rate, offset, jitter_seed):
    h = 1.0 / rate
    jitter = np.random.default_rng(jitter_seed).uniform(-0.1, 0.1, 80) * h  # +-10 % stamp jitter
    times = T0 + offset + h * np.arange(80) + jitter
    ingest = OdometryIngest()
    gs = grid_states(run(ingest, [sample(t) for t in times]))
    ks = [grid_index(g.stamp) for g in gs]
    assert ks == list(range(ks[0], ks[0] + len(ks)))  # consecutive, none twice
    assert ks[0] * DT >= times[0] - 1e-6 and ks[-1] * DT <= times[-1] + 1e-6
    assert ingest.counts.resets == {r: 0 for r in ResetReason}
    _check_against_truth(gs, 1.2 * h)  # the longest interval is at most 1.2 h


def test_slerp_output_is_unit_for_a_tumbling_body_and_a_sign_flipped_quaternion():
    axis = np.array([0.3, -0.5, 0.8])
    ingest = OdometryIngest(IngestConfig(jump_yaw=math.inf))
    out = []
    for i, t in enumerate(T0 + 0.003 + np.arange(30) / 100):
        state = np.zeros(13)
        state[QUAT] = quat_from_axis_angle(axis, np.float64(1.5 * (t - T0)))
        if i % 2:
            state[QUAT] *= -1.0  # the same rotation: slerp must take the short way
        out += ingest.push(OdomSample(t, state, "odom", "base_link"))
    qs = np.stack([g.state[QUAT] for g in grid_states(out)])
    assert len(qs) == 14
    assert_allclose(np.linalg.norm(qs, axis=1), 1.0, rtol=0, atol=1e-12)
    # the rotation angle from the first grid output grows by 1.5 rad/s * 0.02 s = 0.03 rad per step
    rel = quat_mul(qs[:1] * [-1, -1, -1, 1], qs)
    angle = 2 * np.arctan2(np.linalg.norm(rel[:, :3], axis=1), np.abs(rel[:, 3]))
    assert_allclose(angle, 0.03 * np.arange(14), rtol=0, atol=1e-9)


# --- drops -------------------------------------------------------------------------------------------


def _bad(kind, t):
    s = sample(t)
    if kind == "nan_state":
        st_ = s.state.copy()
        st_[8] = np.nan
        return s._replace(state=st_)
    if kind == "inf_stamp":
        return s._replace(stamp=math.inf)
    if kind == "long_quaternion":
        return s._replace(state=np.r_[s.state[:3], 1.05 * s.state[QUAT], s.state[7:]])
    if kind == "wrong_frame":
        return s._replace(frame_id="map")
    if kind == "wrong_child":
        return s._replace(child_frame_id="imu_link")
    if kind == "empty_frame":
        return s._replace(frame_id="")
    raise AssertionError(kind)


@pytest.mark.parametrize("kind, reason", [
    ("nan_state", DropReason.NON_FINITE), ("inf_stamp", DropReason.NON_FINITE),
    ("long_quaternion", DropReason.NOT_UNIT_QUATERNION),
    ("wrong_frame", DropReason.WRONG_FRAME), ("wrong_child", DropReason.WRONG_FRAME),
    ("empty_frame", DropReason.WRONG_FRAME),
])
def test_invalid_samples_are_dropped_counted_and_do_not_change_the_output(kind, reason):
    times = T0 + 0.004 + np.arange(40) / 100
    clean = run(OdometryIngest(), [sample(t) for t in times])
    ingest = OdometryIngest()
    out = []
    for i, t in enumerate(times):
        if i in (0, 7, 21):  # one bad sample before the first good one too
            assert ingest.push(_bad(kind, t + 0.001)) == []
            assert ingest.last_drop is reason
        out += ingest.push(sample(t))
        assert ingest.last_drop is None
    assert ingest.counts.dropped[reason] == 3 and sum(ingest.counts.dropped.values()) == 3
    assert ingest.counts.received == 43 and ingest.counts.accepted == 40
    assert len(out) == len(clean) == ingest.counts.published
    for a, b in zip(out, clean):
        assert a.stamp == b.stamp
        assert_array_equal(a.state, b.state)


def test_clock_jump_threshold_separates_a_jump_from_an_out_of_order_sample():
    ingest = OdometryIngest(IMMEDIATE)
    t_a = T0 + 0.01
    run(ingest, [sample(T0), sample(t_a)])
    assert ingest.push(sample(t_a - 0.99)) == [] and ingest.last_drop is DropReason.OUT_OF_ORDER  # < 1 s behind
    out = ingest.push(sample(t_a - 1.0))  # exactly clock_jump = 1 s behind: a jump
    assert out == [Reset(t_a - 1.0, ResetReason.CLOCK_JUMP)]  # off the grid: no state yet
    assert ingest.counts.dropped[DropReason.OUT_OF_ORDER] == 1 and ingest.counts.resets[ResetReason.CLOCK_JUMP] == 1


def test_out_of_order_counts_and_output():
    ingest = OdometryIngest()
    out = run(ingest, [sample(T0), sample(T0 + 0.01)])
    for t in (T0 + 0.01, T0 + 0.005, T0 - 0.5):  # a duplicate, 5 ms and 0.51 s behind (< clock_jump = 1 s)
        assert ingest.push(sample(t)) == [] and ingest.last_drop is DropReason.OUT_OF_ORDER
    out += ingest.push(sample(T0 + 0.02))
    assert ingest.counts.dropped[DropReason.OUT_OF_ORDER] == 3
    assert [g.stamp for g in out] == [T0, T0 + 0.02]
    assert_allclose(out[1].state, sample(T0 + 0.02).state, atol=1e-15)


def test_stale_samples_are_dropped_only_with_now():
    ingest = OdometryIngest()
    assert ingest.push(sample(T0), now=T0 + 0.51) == [] and ingest.last_drop is DropReason.STALE
    assert len(ingest.push(sample(T0), now=T0 + 0.49)) == 1
    assert len(ingest.push(sample(T0 + 0.02))) == 1  # no now: no age check
    no_age = OdometryIngest(IngestConfig(max_age=0.0))
    assert len(no_age.push(sample(T0), now=T0 + 100.0)) == 1
    assert ingest.counts.dropped[DropReason.STALE] == 1


def test_quaternion_within_tolerance_is_normalised():
    s = sample(T0)
    scaled = s._replace(state=np.r_[s.state[:3], 1.008 * s.state[QUAT], s.state[7:]])
    (g,) = OdometryIngest().push(scaled)
    assert_allclose(g.state[QUAT], s.state[QUAT], rtol=0, atol=1e-15)


def test_empty_expected_frames_accept_any():
    ingest = OdometryIngest(IngestConfig(frame_id="", child_frame_id=""))
    assert len(ingest.push(sample(T0, frame="map", child="imu"))) == 1


# --- resets at once (confirm = 1) ----------------------------------------------------------------------


def test_localisation_jump_in_position_resets_and_restarts_from_the_sample():
    ingest = OdometryIngest(IMMEDIATE)
    run(ingest, [sample(T0 + k * DT) for k in range(5)])
    jumped = sample(T0 + 5 * DT)
    jumped.state[1] += 0.6  # 0.6 m off the constant-velocity prediction (> 0.5)
    out = ingest.push(jumped)
    assert out[0] == Reset(T0 + 5 * DT, ResetReason.LOCALISATION_JUMP)
    assert len(out) == 2 and grid_index(out[1].stamp) == 50005
    assert_array_equal(out[1].state[:3], jumped.state[:3])
    assert ingest.counts.resets[ResetReason.LOCALISATION_JUMP] == 1
    # the next sample continues from the jumped pose without a second reset
    nxt = sample(T0 + 6 * DT)
    nxt.state[1] += 0.6
    assert [type(o) for o in ingest.push(nxt)] == [GridState]


def test_localisation_jump_in_yaw_resets_but_a_fast_turn_does_not():
    ingest = OdometryIngest(IMMEDIATE)
    run(ingest, [sample(T0 + k * DT) for k in range(3)])
    turned = sample(T0 + 3 * DT)
    # yaw 0.6 rad off the prediction yaw_a + W dt (> 0.5): the quaternion about z by 0.6 rad more
    turned.state[QUAT] = quat_mul(turned.state[QUAT], np.array([0, 0, math.sin(0.3), math.cos(0.3)]))
    assert ingest.push(turned)[0].reason is ResetReason.LOCALISATION_JUMP
    # 6 m/s at 3 rad/s at 20 Hz moves 0.3 m and turns 0.15 rad per sample, beyond these thresholds; the
    # constant-twist prediction from a errs by only about v w h^2 / 2 = 0.0225 m and 0 rad.
    fast = OdometryIngest(IngestConfig(jump_distance=0.2, jump_yaw=0.1, confirm=1))
    for i, t in enumerate(T0 + np.arange(20) / 20):
        yaw = 3.0 * i / 20
        p = 2.0 * np.array([math.sin(yaw), 1 - math.cos(yaw)])  # R = 6 / 3 = 2 m
        fast.push(OdomSample(t, from_planar(*map(np.float64, (p[0], p[1], yaw, 6.0, 0.0, 3.0))), "odom", "base_link"))
    assert fast.counts.resets == {r: 0 for r in ResetReason} and fast.counts.published == 48
    # a sample that stands still while the twist says 6 m/s is 0.3 m off the prediction
    still = OdomSample(T0 + 1.0, from_planar(*map(np.float64, (p[0], p[1], yaw, 6.0, 0.0, 3.0))), "odom", "base_link")
    assert fast.push(still)[0] == Reset(T0 + 1.0, ResetReason.LOCALISATION_JUMP)


def test_clock_jump_resets_and_restarts_from_the_sample():
    ingest = OdometryIngest(IMMEDIATE)
    run(ingest, [sample(T0 + k * DT) for k in range(10)])
    back = T0 - 5.0  # 5.18 s behind: a clock jump (>= 1 s)
    out = ingest.push(sample(back))
    assert out[0] == Reset(back, ResetReason.CLOCK_JUMP)
    assert len(out) == 2 and grid_index(out[1].stamp) == 49750
    assert_allclose(out[1].stamp, back, rtol=0, atol=1e-9)
    assert len(ingest.push(sample(back + DT))) == 1  # time runs on from the new stamp
    assert ingest.counts.resets[ResetReason.CLOCK_JUMP] == 1


def test_gap_resets_and_is_not_interpolated_across():
    ingest = OdometryIngest(IMMEDIATE)
    out = run(ingest, [sample(T0 + 0.005 + k / 100) for k in range(5)])  # up to T0 + 0.045
    out += ingest.push(sample(T0 + 0.205))  # 0.16 s later (> max_gap = 0.1), off the grid: nothing yet
    out += ingest.push(sample(T0 + 0.215))
    resets = [o for o in out if isinstance(o, Reset)]
    assert resets == [Reset(T0 + 0.205, ResetReason.GAP)]
    # T0 + 0.02 and 0.04 from the first segment; the new one starts off the grid at T0 + 0.205 and
    # T0 + 0.22 (k = 50011) comes only with the sample after T0 + 0.215
    assert [grid_index(g.stamp) - 50000 for g in grid_states(out)] == [1, 2]
    out += ingest.push(sample(T0 + 0.225))
    assert grid_index(out[-1].stamp) - 50000 == 11


def test_reset_forgets_the_segment_but_keeps_the_counts():
    ingest = OdometryIngest()
    run(ingest, [sample(T0 + 0.005), sample(T0 + 0.015)])
    ingest.reset()
    # a new segment starts at T0 + 0.025 (off grid): T0 + 0.02 is not interpolated across the reset
    out = run(ingest, [sample(T0 + 0.025), sample(T0 + 0.045)])
    assert [grid_index(g.stamp) - 50000 for g in out] == [2]
    assert ingest.counts.received == 4 and ingest.counts.published == 1


# --- one outlier is not the truth (the default, confirm = 3) -------------------------------------------


def far(t, dx=16.0):
    """The sample of the trajectory at ``t`` moved ``dx`` m along x: a pose no car can reach."""
    s = sample(t)
    s.state[0] += dx
    return s


def clean_run(stamps):
    return run(OdometryIngest(), [sample(t) for t in stamps])


def assert_same_grid(out, expected):
    got = grid_states(out)
    assert [g.stamp for g in got] == [g.stamp for g in expected]
    for a, b in zip(got, expected):
        assert_array_equal(a.state, b.state)


def test_a_stamp_from_the_future_is_refused_against_now():
    ingest = OdometryIngest()
    assert len(ingest.push(sample(T0), now=T0)) == 1
    assert ingest.push(sample(T0 + 0.2), now=T0) == [] and ingest.last_drop is DropReason.FUTURE
    assert len(ingest.push(sample(T0 + 0.02), now=T0 - 0.03)) == 1  # within max_future = 0.05 s
    assert len(ingest.push(sample(T0 + 0.04))) == 1  # no now: no check
    assert len(OdometryIngest(IngestConfig(max_future=0.0)).push(sample(T0), now=T0 - 100.0)) == 1
    assert ingest.counts.dropped[DropReason.FUTURE] == 1 and ingest.counts.resets == {r: 0 for r in ResetReason}


@pytest.mark.parametrize("outlier", [
    pytest.param(lambda t: far(t + 0.2), id="0.2 s ahead, 16 m away"),
    pytest.param(lambda t: far(t + DT / 4), id="16 m away"),
    pytest.param(lambda t: sample(t - 5.0), id="5 s in the past"),
    pytest.param(lambda t: sample(t + 0.5), id="0.5 s ahead, on the trajectory"),
])
def test_one_outlier_causes_no_reset_is_never_emitted_and_costs_no_real_sample(outlier):
    """200 Hz odometry with one outlier after sample 10 (pushed without ``now``, so that only the
    confirmation stands between it and the history): the output is bit for bit that of the clean
    run, and the outlier alone is dropped, as unconfirmed."""
    stamps = [T0 + 0.003 + k * 0.005 for k in range(40)]
    ingest = OdometryIngest()
    out = run(ingest, [sample(t) for t in stamps[:10]])
    out += ingest.push(outlier(stamps[9]))
    assert ingest.pending == 1 and ingest.counts.published == len(grid_states(out))
    for t in stamps[10:]:  # the next real samples: every one accepted
        before = ingest.counts.accepted
        out += ingest.push(sample(t))
        assert ingest.counts.accepted == before + 1
    assert not [o for o in out if isinstance(o, Reset)]
    assert_same_grid(out, clean_run(stamps))
    c = ingest.counts
    assert (c.received, c.accepted, c.dropped[DropReason.UNCONFIRMED], sum(c.dropped.values())) == (41, 40, 1, 1)
    assert sum(c.resets.values()) == 0 and ingest.pending == 0


def test_two_consistent_outliers_are_still_refused_but_three_confirm():
    stamps = [T0 + k * DT for k in range(20)]
    ingest = OdometryIngest()
    out = run(ingest, [sample(t) for t in stamps[:5]])
    out += run(ingest, [far(t) for t in stamps[5:7]])  # two samples of a jumped track, consistent
    out += run(ingest, [sample(t) for t in stamps[7:]])
    assert not [o for o in out if isinstance(o, Reset)]
    # Steps 5 and 6 are interpolated from the real samples 4 and 7 (0.06 s apart, within max_gap),
    # so they lie on the chord of the true circle, nowhere near the outliers.
    grid = grid_states(out)
    assert [grid_index(g.stamp) - 50000 for g in grid] == list(range(20))
    px, py, _ = truth(np.array([g.stamp for g in grid]))
    err = np.hypot(np.array([g.state[0] for g in grid]) - px, np.array([g.state[1] for g in grid]) - py)
    assert err.max() <= chord_bound(3 * DT)
    assert ingest.counts.dropped[DropReason.UNCONFIRMED] == 2


def test_a_real_localisation_jump_is_confirmed_by_its_third_sample():
    ingest = OdometryIngest()
    run(ingest, [sample(T0 + k * DT) for k in range(5)])
    jumped = [far(T0 + k * DT) for k in range(5, 9)]
    assert ingest.push(jumped[0]) == [] and ingest.pending == 1
    assert ingest.push(jumped[1]) == [] and ingest.pending == 2
    out = ingest.push(jumped[2])  # confirmed: the reset, then the new segment from its first sample
    assert out[0] == Reset(T0 + 5 * DT, ResetReason.LOCALISATION_JUMP) and ingest.pending == 0
    assert [grid_index(g.stamp) - 50000 for g in out[1:]] == [5, 6, 7]
    for g, j in zip(out[1:], jumped):
        assert_array_equal(g.state, j.state)
    assert [type(o) for o in ingest.push(jumped[3])] == [GridState]  # the new segment goes on
    c = ingest.counts
    assert c.resets[ResetReason.LOCALISATION_JUMP] == 1 and c.accepted == 9 and sum(c.dropped.values()) == 0


def test_a_real_gap_and_a_real_clock_jump_are_confirmed():
    ingest = OdometryIngest()
    out = run(ingest, [sample(T0 + k * DT) for k in range(5)])
    resumed = [sample(T0 + 0.5 + k * DT) for k in range(3)]  # 0.42 s of silence, then odometry again
    out += run(ingest, resumed)
    assert [o for o in out if isinstance(o, Reset)] == [Reset(T0 + 0.5, ResetReason.GAP)]
    assert [grid_index(g.stamp) - 50000 for g in grid_states(out)] == [0, 1, 2, 3, 4, 25, 26, 27]
    back = [sample(T0 - 5.0 + k * DT) for k in range(3)]  # the clock went back 5.5 s, and stays there
    assert run(ingest, back[:2]) == []
    out = ingest.push(back[2])
    assert out[0] == Reset(T0 - 5.0, ResetReason.CLOCK_JUMP) and len(grid_states(out)) == 3
    assert ingest.counts.resets[ResetReason.GAP] == ingest.counts.resets[ResetReason.CLOCK_JUMP] == 1


def test_an_inconsistent_sample_starts_a_new_candidate_run():
    ingest = OdometryIngest()
    run(ingest, [sample(T0 + k * DT) for k in range(5)])
    assert ingest.push(far(T0 + 5 * DT, 16.0)) == []
    assert ingest.push(far(T0 + 6 * DT, -30.0)) == []  # continues neither: the first is dropped
    assert ingest.pending == 1 and ingest.counts.dropped[DropReason.UNCONFIRMED] == 1
    out = run(ingest, [far(T0 + k * DT, -30.0) for k in (7, 8)])
    assert out[0] == Reset(T0 + 6 * DT, ResetReason.LOCALISATION_JUMP)
    assert [grid_index(g.stamp) - 50000 for g in grid_states(out)] == [6, 7, 8]


def test_held_samples_are_dropped_by_reset_and_the_counts_add_up():
    rng = np.random.default_rng(3)
    ingest = OdometryIngest()
    t = T0
    for _ in range(400):
        t += 0.005
        r = rng.uniform()
        s = far(t) if r < 0.05 else sample(t - 3.0) if r < 0.08 else sample(t)
        ingest.push(s)
        c = ingest.counts
        assert c.received == c.accepted + sum(c.dropped.values()) + ingest.pending
    ingest.push(far(t + 0.005))
    ingest.reset()
    c = ingest.counts
    assert ingest.pending == 0 and c.received == c.accepted + sum(c.dropped.values())


# --- config, counts, errors --------------------------------------------------------------------------


@pytest.mark.parametrize("field, value", [
    ("dt", 0.0), ("dt", math.inf), ("max_age", math.nan), ("quaternion_tolerance", -0.1),
    ("quaternion_tolerance", 1.0), ("jump_distance", 0.0), ("jump_yaw", -1.0), ("clock_jump", math.nan),
    ("max_gap", 0.01), ("max_gap", math.inf), ("frame_id", None), ("max_future", math.inf), ("confirm", 0),
    ("confirm", 1.5), ("confirm", True),
])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"IngestConfig.{field}"):
        IngestConfig(**{field: value})


@pytest.mark.parametrize("field, value, message", [
    ("jump_distance", 1001.0, "IngestConfig.jump_distance must be a number in [0.001, 1000] or inf (off), got 1001.0"),
    ("jump_yaw", -math.inf, "IngestConfig.jump_yaw must be a number in [0.001, 10] or inf (off), got -inf"),
    ("max_age", -1.0, "IngestConfig.max_age must be a number in [0, 60] (0: off), got -1.0"),
    ("confirm", 101, "IngestConfig.confirm must be an integer in [1, 100], got 101"),
    ("max_gap", 0.01, "IngestConfig.max_gap must be at least dt = 0.02, got 0.01"),  # the cross-field check
])
def test_a_number_out_of_its_bounds_is_refused_with_the_field_the_range_and_the_value(field, value, message):
    with pytest.raises(ValueError) as info:
        IngestConfig(**{field: value})
    assert str(info.value) == message


def test_the_off_values_are_accepted_and_turn_their_checks_off():
    off = IngestConfig(max_age=0.0, max_future=0.0, jump_distance=math.inf, jump_yaw=math.inf, clock_jump=math.inf)
    assert (off.jump_distance, off.jump_yaw, off.clock_jump) == (math.inf,) * 3
    ingest = OdometryIngest(dataclasses.replace(off, confirm=1))
    assert grid_states(ingest.push(sample(T0), now=T0 - 30.0))  # 30 s ahead of the receiver's clock
    far = sample(T0 + 0.02)
    state = far.state.copy()
    state[0] += 500.0  # a 500 m step, stamped a minute before the receiver's clock
    assert grid_states(ingest.push(far._replace(state=state), now=T0 + 60.0))
    assert ingest.push(sample(T0 - 1e6), now=T0) == []  # a million seconds back: out of order, no clock jump
    c = ingest.counts
    assert sum(c.resets.values()) == 0 and c.accepted == 2 and c.dropped[DropReason.OUT_OF_ORDER] == 1


def test_the_bounds_are_the_ranges_the_node_declared_before_with_the_off_values_added():
    # odom_ingest's former RANGES; where a range's low end was 0 but the record refused 0 (jumps), the record's
    # bounds start at 0.001 and take inf (its "off", which no ROS range could hold) besides; 0 turns the
    # max_age and max_future checks off, as before ("<= 0": a negative value is now refused).
    was = {"dt": (0.001, 1.0), "max_age": (0.0, 60.0), "quaternion_tolerance": (0.0, 0.5),
           "jump_distance": (0.0, 1000.0), "jump_yaw": (0.0, 10.0), "clock_jump": (0.0, 1e9), "max_gap": (0.001, 10.0),
           "max_future": (0.0, 60.0), "confirm": (1, 100)}
    off = {"max_age": 0.0, "max_future": 0.0, "jump_distance": math.inf, "jump_yaw": math.inf, "clock_jump": math.inf}
    low = {"jump_distance": 0.001, "jump_yaw": 0.001, "clock_jump": 0.001}
    assert field_bounds(IngestConfig) == {name: Bounds(low.get(name, lo), hi, off.get(name))
                                          for name, (lo, hi) in was.items()}


def test_counts_as_dict_is_flat_json_with_string_keys():
    ingest = OdometryIngest(IMMEDIATE)
    run(ingest, [sample(T0), sample(T0 + 0.02), sample(T0 + 0.02), sample(T0 + 0.5)])
    d = json.loads(json.dumps(ingest.counts.as_dict()))
    assert d["received"] == 4 and d["accepted"] == 3 and d["published"] == 3
    assert d["dropped"] == 1 and d["dropped_out_of_order"] == 1 and d["dropped_stale"] == 0
    assert d["resets"] == 1 and d["reset_gap"] == 1 and d["reset_clock_jump"] == 0
    assert set(d) >= {f"dropped_{r.value}" for r in DropReason} | {f"reset_{r.value}" for r in ResetReason}


def test_a_state_of_the_wrong_shape_is_an_error_naming_the_field():
    with pytest.raises(ValueError, match="OdomSample.state"):
        OdometryIngest().push(OdomSample(T0, np.zeros(12), "odom", "base_link"))


def test_the_caller_may_reuse_its_state_buffer():
    ingest = OdometryIngest()
    buf = sample(T0).state.copy()
    (g,) = ingest.push(OdomSample(T0, buf, "odom", "base_link"))
    buf[:] = np.nan
    assert np.isfinite(g.state).all()
    assert len(ingest.push(sample(T0 + DT))) == 1
