"""Tests for optcar_core.geometry: quaternion algebra, slerp, geodesic and SE(3) body-frame increments."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from numpy.testing import assert_allclose

from optcar_core import geometry as g, state as S

PROPS = settings(max_examples=40, deadline=None)
seeds = st.integers(0, 2**32 - 1)
batch_shapes = st.lists(st.integers(1, 3), max_size=2).map(tuple)
lengths = st.integers(1, 40)

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def random_quats(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Uniform random unit quaternions (full 3-D rotations, both signs of the double cover)."""
    q = rng.normal(size=shape + (4,))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def random_unit_vectors(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    v = rng.normal(size=shape + (3,))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_trajectory(rng: np.random.Generator, batch: tuple[int, ...], steps: int):
    p = rng.normal(scale=5.0, size=batch + (steps, 3))
    q = random_quats(rng, batch + (steps,))
    # Repeat some poses so zero increments (dq = identity, the geodesic/slerp edge case) occur too.
    if steps > 1:
        repeat = rng.random(steps) < 0.2
        repeat[0] = False
        idx = np.arange(steps)
        idx = np.maximum.accumulate(np.where(repeat, 0, idx))
        p, q = p[..., idx, :], q[..., idx, :]
    return p, q


def assert_quat_close(a, b, atol: float) -> None:
    """Equal as rotations: ``a == b`` or ``a == -b``, picked per quaternion."""
    a, b = np.asarray(a), np.asarray(b)
    sign = np.where((a * b).sum(-1, keepdims=True) < 0, -1.0, 1.0)
    assert_allclose(a, sign * b, rtol=0, atol=atol)


def loop_integrate(dp: np.ndarray, dq: np.ndarray, p0: np.ndarray, q0: np.ndarray):
    """Eq. euler written out step by step with rotation matrices (reference for g.integrate)."""
    p, q = [p0], [q0]
    for k in range(dp.shape[-2]):
        rot = g.quat_to_matrix(q[-1])
        p.append(p[-1] + (rot @ dp[..., k, :, None])[..., 0])
        q.append(g.quat_mul(q[-1], dq[..., k, :]))
    return np.stack(p, -2), np.stack(q, -2)


# --- body-frame increments -----------------------------------------------------------------------


@PROPS
@given(seeds, batch_shapes, lengths)
def test_integrate_inverts_increments(seed, batch, steps):
    p, q = random_trajectory(np.random.default_rng(seed), batch, steps)
    dp, dq = g.increments(p, q)
    assert dp.shape == batch + (steps - 1, 3) and dq.shape == batch + (steps - 1, 4)
    p_back, q_back = g.integrate(dp, dq, p0=p[..., 0, :], q0=q[..., 0, :])
    assert p_back.shape == p.shape and q_back.shape == q.shape
    assert_allclose(p_back, p, rtol=0, atol=1e-9)
    assert_quat_close(q_back, q, atol=1e-9)


@PROPS
@given(seeds, batch_shapes, lengths)
def test_integrate_matches_step_by_step_eq_euler(seed, batch, steps):
    rng = np.random.default_rng(seed)
    dp = rng.normal(size=batch + (steps, 3))
    dq = random_quats(rng, batch + (steps,))
    p0, q0 = rng.normal(size=batch + (3,)), random_quats(rng, batch)
    p_ref, q_ref = loop_integrate(dp, dq, p0, q0)
    p, q = g.integrate(dp, dq, p0=p0, q0=q0)
    assert_allclose(p, p_ref, rtol=0, atol=1e-9)
    assert_allclose(q, q_ref, rtol=0, atol=1e-12)  # same products, only associated differently


@PROPS
@given(seeds, batch_shapes, lengths)
def test_integrate_from_origin_is_the_trajectory_relative_to_its_start(seed, batch, steps):
    p, q = random_trajectory(np.random.default_rng(seed), batch, steps)
    p_int, q_int = g.integrate(*g.increments(p, q))
    p_rel, q_rel = g.relative_to(p, q, p[..., :1, :], q[..., :1, :])
    assert_allclose(p_int, p_rel, rtol=0, atol=1e-9)
    assert_quat_close(q_int, q_rel, atol=1e-9)
    assert_allclose(p_int[..., 0, :], 0.0, atol=0)
    assert_allclose(q_int[..., 0, :], np.broadcast_to(IDENTITY, batch + (4,)), atol=0)


@PROPS
@given(seeds, batch_shapes, st.integers(2, 40))
def test_increments_invariant_under_world_rigid_motion(seed, batch, steps):
    rng = np.random.default_rng(seed)
    p, q = random_trajectory(rng, batch, steps)
    r0 = random_quats(rng, batch)[..., None, :]  # one rigid motion per trajectory
    t0 = rng.normal(scale=100.0, size=batch + (1, 3))
    p_moved = g.quat_rotate(r0, p) + t0
    q_moved = g.quat_mul(r0, q)
    dp, dq = g.increments(p, q)
    dp_moved, dq_moved = g.increments(p_moved, q_moved)
    assert_allclose(dp_moved, dp, rtol=0, atol=1e-9)
    # (r0 q_{k-1})^-1 (r0 q_k) = q_{k-1}^-1 q_k with the same sign, so no sign ambiguity here.
    assert_allclose(dq_moved, dq, rtol=0, atol=1e-9)


def test_integrate_hand_derived_square():
    # Each step: 1 m forward in the body frame, then a left turn by pi/2. Eq. euler moves with the
    # previous orientation: (0,0) -> (1,0) [yaw 0] -> (1,1) [yaw pi/2] -> (0,1) [yaw pi] -> (0,0).
    dp = np.tile([1.0, 0.0, 0.0], (4, 1))
    dq = np.tile(g.quat_from_yaw(math.pi / 2), (4, 1))
    p, q = g.integrate(dp, dq)
    assert_allclose(p, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0]], atol=1e-12)
    assert_allclose(g.yaw_from_quat(q), [0.0, math.pi / 2, math.pi, -math.pi / 2, 0.0], atol=1e-12)


def test_increments_hand_derived_forward_step():
    # Heading +y (yaw pi/2) at (1, 2, 0), then at (1, 3, 0) heading -x (yaw pi): in the body frame
    # of the first pose the car moved 1 m forward (+x) and turned left by pi/2.
    p = np.array([[1.0, 2.0, 0.0], [1.0, 3.0, 0.0]])
    q = g.quat_from_yaw(np.array([math.pi / 2, math.pi]))
    dp, dq = g.increments(p, q)
    assert_allclose(dp, [[1.0, 0.0, 0.0]], atol=1e-12)
    assert_allclose(dq, [[0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)]], atol=1e-12)


def test_integrate_broadcasts_and_returns_writable_arrays():
    rng = np.random.default_rng(0)
    dp = rng.normal(size=(2, 1, 5, 3))  # batch (2, 1)
    dq = random_quats(rng, (3, 5))  # batch (3,)
    p, q = g.integrate(dp, dq, p0=np.zeros(3), q0=IDENTITY)
    assert p.shape == (2, 3, 6, 3) and q.shape == (2, 3, 6, 4)
    p_ref, q_ref = loop_integrate(
        np.broadcast_to(dp, (2, 3, 5, 3)), np.broadcast_to(dq, (2, 3, 5, 4)), np.zeros((2, 3, 3)),
        np.broadcast_to(IDENTITY, (2, 3, 4)),
    )
    assert_allclose(p, p_ref, atol=1e-12)
    assert_allclose(q, q_ref, atol=1e-12)
    q[..., 0, :] = 0.0  # outputs are fresh arrays, not read-only broadcast views
    p[..., 0, :] = 0.0


def test_single_pose_trajectory_has_no_increments():
    p, q = np.array([[1.0, 2.0, 3.0]]), random_quats(np.random.default_rng(1), (1,))
    dp, dq = g.increments(p, q)
    assert dp.shape == (0, 3) and dq.shape == (0, 4)
    p_back, q_back = g.integrate(dp, dq, p0=p[0], q0=q[0])
    assert_allclose(p_back, p, atol=0)
    assert_allclose(q_back, q, atol=0)


def test_state_increments_use_the_pose_slices():
    rng = np.random.default_rng(2)
    states = rng.normal(size=(3, 8, S.STATE_DIM))
    states[..., S.QUAT] = random_quats(rng, (3, 8))
    dp, dq = g.state_increments(states)
    dp_ref, dq_ref = g.increments(states[..., 0:3], states[..., 3:7])
    assert_allclose(dp, dp_ref, atol=0)
    assert_allclose(dq, dq_ref, atol=0)


def test_shape_errors_name_the_argument():
    with pytest.raises(ValueError, match="q must have shape"):
        g.increments(np.zeros((4, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="same number"):
        g.increments(np.zeros((4, 3)), np.zeros((5, 4)))
    with pytest.raises(ValueError, match="dp and dq"):
        g.integrate(np.zeros((4, 3)), np.zeros((5, 4)))
    with pytest.raises(ValueError, match="q2"):
        g.quat_mul(np.zeros(4), np.zeros(3))


# --- frames ------------------------------------------------------------------------------------


@PROPS
@given(seeds, batch_shapes)
def test_compose_inverts_relative_to(seed, batch):
    rng = np.random.default_rng(seed)
    p, q = rng.normal(size=batch + (3,)), random_quats(rng, batch)
    p_ref, q_ref = rng.normal(size=batch + (3,)), random_quats(rng, batch)
    p_rel, q_rel = g.relative_to(p, q, p_ref, q_ref)
    p_back, q_back = g.compose(p_rel, q_rel, p_ref, q_ref)
    assert_allclose(p_back, p, rtol=0, atol=1e-12)
    assert_allclose(q_back, q, rtol=0, atol=1e-12)
    p_self, q_self = g.relative_to(p_ref, q_ref, p_ref, q_ref)
    assert_allclose(p_self, 0.0, atol=1e-12)
    assert_quat_close(q_self, np.broadcast_to(IDENTITY, batch + (4,)), atol=1e-12)


def test_relative_to_hand_derived():
    # Reference at (1, 1, 0) heading +y (yaw pi/2). The world point (1, 3, 0) is 2 m straight
    # ahead: body (2, 0, 0). A world heading of yaw pi is a relative yaw of pi/2.
    p_rel, q_rel = g.relative_to(
        np.array([1.0, 3.0, 0.0]), g.quat_from_yaw(math.pi),
        np.array([1.0, 1.0, 0.0]), g.quat_from_yaw(math.pi / 2),
    )
    assert_allclose(p_rel, [2.0, 0.0, 0.0], atol=1e-12)
    assert_allclose(g.yaw_from_quat(q_rel), math.pi / 2, atol=1e-12)


@PROPS
@given(seeds, st.integers(1, 20))
def test_state_relative_to_keeps_velocities_and_ignores_the_world_frame(seed, steps):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(2, steps, S.STATE_DIM))
    states[..., S.QUAT] = random_quats(rng, (2, steps))
    ref = states[:, -1:, :]
    rel = g.state_relative_to(states, ref)
    assert rel.shape == states.shape
    assert_allclose(rel[..., S.LIN_VEL.start:], states[..., S.LIN_VEL.start:], atol=0)
    assert_allclose(rel[:, -1, S.POS], 0.0, atol=1e-12)
    # Moving the world frame moves states and reference alike: the relative states do not change.
    r0, t0 = random_quats(rng, ()), rng.normal(size=3)
    moved = states.copy()
    moved[..., S.POS] = g.quat_rotate(r0, states[..., S.POS]) + t0
    moved[..., S.QUAT] = g.quat_mul(r0, states[..., S.QUAT])
    assert_allclose(g.state_relative_to(moved, moved[:, -1:, :]), rel, rtol=0, atol=1e-9)


# --- quaternion algebra ---------------------------------------------------------------------------


@PROPS
@given(seeds)
def test_quat_mul_is_associative_and_inverse_gives_identity(seed):
    rng = np.random.default_rng(seed)
    a, b, c = (random_quats(rng, (6,)) for _ in range(3))
    assert_allclose(g.quat_mul(g.quat_mul(a, b), c), g.quat_mul(a, g.quat_mul(b, c)), atol=1e-12)
    ident = np.broadcast_to(IDENTITY, (6, 4))
    assert_allclose(g.quat_mul(a, g.quat_inv(a)), ident, atol=1e-12)
    assert_allclose(g.quat_mul(g.quat_inv(a), a), ident, atol=1e-12)
    # quat_inv also inverts non-unit quaternions; quat_conj does so only for unit ones.
    scaled = 3.0 * a
    assert_allclose(g.quat_mul(scaled, g.quat_inv(scaled)), ident, atol=1e-12)
    assert_allclose(g.quat_conj(a), g.quat_inv(a), atol=1e-12)
    assert_allclose(g.quat_mul(a, IDENTITY), a, atol=0)


def test_quat_mul_hand_derived():
    # i * j = k in Hamilton's convention; yaw rotations add.
    i, j, k = np.eye(4)[:3]
    assert_allclose(g.quat_mul(i, j), k, atol=0)
    assert_allclose(g.quat_mul(j, i), -k, atol=0)
    assert_allclose(g.quat_mul(g.quat_from_yaw(0.3), g.quat_from_yaw(0.5)), g.quat_from_yaw(0.8), atol=1e-15)


@PROPS
@given(seeds)
def test_rotate_agrees_with_matrix_and_matrix_is_a_rotation(seed):
    rng = np.random.default_rng(seed)
    a, b = random_quats(rng, (5,)), random_quats(rng, (5,))
    v = rng.normal(size=(5, 3))
    rot = g.quat_to_matrix(a)
    assert_allclose(g.quat_rotate(a, v), (rot @ v[..., None])[..., 0], atol=1e-12)
    assert_allclose(rot @ rot.mT, np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-12)
    assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    assert_allclose(g.quat_to_matrix(g.quat_mul(a, b)), rot @ g.quat_to_matrix(b), atol=1e-12)
    assert_allclose(g.quat_to_matrix(-a), rot, atol=0)


def test_rotate_hand_derived():
    # A quarter turn about +z maps +x to +y; half a turn about +x maps +y to -y.
    assert_allclose(g.quat_rotate(g.quat_from_yaw(math.pi / 2), np.array([1.0, 0.0, 0.0])), [0, 1, 0], atol=1e-15)
    half_x = g.quat_from_axis_angle(np.array([2.0, 0.0, 0.0]), math.pi)
    assert_allclose(g.quat_rotate(half_x, np.array([0.0, 1.0, 0.0])), [0, -1, 0], atol=1e-15)


@PROPS
@given(st.floats(-math.pi, math.pi, exclude_min=True))
def test_yaw_round_trip(yaw):
    q = g.quat_from_yaw(yaw)
    assert_allclose(g.yaw_from_quat(q), yaw, atol=1e-12)
    assert_allclose(g.yaw_from_quat(-q), yaw, atol=1e-12)
    assert_allclose(g.yaw_from_quat(q), S.yaw_of(S.from_planar(*(np.float64(x) for x in (0, 0, yaw, 0, 0, 0)))),
                    atol=1e-12)


def test_yaw_range_is_half_open_at_minus_pi():
    assert g.yaw_from_quat(g.quat_from_yaw(-math.pi)) == pytest.approx(math.pi, abs=1e-12)
    # Heading of the body x-axis: pitching up by 0.4 about body y after a yaw of 1 keeps yaw 1.
    q = g.quat_mul(g.quat_from_yaw(1.0), g.quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), -0.4))
    assert g.yaw_from_quat(q) == pytest.approx(1.0, abs=1e-12)


@PROPS
@given(seeds)
def test_rotvec_round_trip(seed):
    rng = np.random.default_rng(seed)
    angles = np.concatenate([rng.uniform(0.0, math.pi - 1e-6, 5), [0.0, 1e-9, 1e-5, 2e-4]])
    axes = random_unit_vectors(rng, (9,))
    rotvec = axes * angles[:, None]
    q = g.quat_from_rotvec(rotvec)
    assert_allclose(q, g.quat_from_axis_angle(axes, angles), atol=1e-12)
    assert_allclose(g.quat_to_rotvec(q), rotvec, atol=1e-9)
    assert_allclose(g.quat_to_rotvec(-q), rotvec, atol=1e-9)


# --- geodesic ------------------------------------------------------------------------------------


@PROPS
@given(seeds)
def test_geodesic_is_a_double_cover_invariant_symmetric_distance(seed):
    rng = np.random.default_rng(seed)
    a, b, r = random_quats(rng, (8,)), random_quats(rng, (8,)), random_quats(rng, (8,))
    assert_allclose(g.quat_geodesic(a, a), 0.0, atol=1e-7)  # sqrt of rounding noise
    assert_allclose(g.quat_geodesic(a, -a), 0.0, atol=1e-7)
    d = g.quat_geodesic(a, b)
    assert np.all((d >= 0) & (d <= math.pi))
    assert_allclose(g.quat_geodesic(b, a), d, atol=1e-12)
    assert_allclose(g.quat_geodesic(a, -b), d, atol=1e-12)
    assert_allclose(g.quat_geodesic(-a, b), d, atol=1e-12)
    assert_allclose(g.quat_geodesic(g.quat_mul(r, a), g.quat_mul(r, b)), d, atol=1e-9)  # left-invariant
    assert_allclose(g.quat_geodesic(2.5 * a, 0.1 * b), d, atol=1e-12)  # scale-invariant


@PROPS
@given(seeds, st.floats(0.0, math.pi))
def test_geodesic_equals_rotation_angle(seed, angle):
    # Rotating by `angle` about any axis, starting at identity or at any orientation, is `angle` away.
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    rot = g.quat_from_axis_angle(axis, angle)
    assert_allclose(g.quat_geodesic(IDENTITY, rot), angle, atol=1e-9)
    start = random_quats(rng, ())
    assert_allclose(g.quat_geodesic(start, g.quat_mul(start, rot)), angle, atol=1e-9)


def test_geodesic_hand_derived_wraps_through_pi():
    # Yaw 3 and yaw -3 are 2 pi - 6 = 0.2832 rad apart the short way, not 6 rad.
    d = g.quat_geodesic(g.quat_from_yaw(3.0), g.quat_from_yaw(-3.0))
    assert d == pytest.approx(2 * math.pi - 6, abs=1e-12)
    assert g.quat_geodesic(IDENTITY, np.array([1.0, 0.0, 0.0, 0.0])) == pytest.approx(math.pi, abs=1e-15)


# --- slerp ---------------------------------------------------------------------------------------


@PROPS
@given(seeds, st.floats(0.0, 1.0))
def test_slerp_endpoints_and_constant_speed(seed, t):
    rng = np.random.default_rng(seed)
    a, b = random_quats(rng, (6,)), random_quats(rng, (6,))
    assert_allclose(g.quat_slerp(a, b, 0.0), a, atol=1e-12)
    assert_quat_close(g.quat_slerp(a, b, 1.0), b, atol=1e-12)
    s = g.quat_slerp(a, b, t)
    assert_allclose(np.linalg.norm(s, axis=-1), 1.0, atol=1e-12)
    d = g.quat_geodesic(a, b)
    assert_allclose(g.quat_geodesic(a, s), t * d, atol=1e-7)
    assert_allclose(g.quat_geodesic(s, b), (1 - t) * d, atol=1e-7)


def test_slerp_hand_derived_yaws():
    # Halfway between yaw 0 and yaw 1 is yaw 0.5; a quarter of the way is yaw 0.25.
    q0, q1 = g.quat_from_yaw(0.0), g.quat_from_yaw(1.0)
    assert_allclose(g.quat_slerp(q0, q1, 0.5), g.quat_from_yaw(0.5), atol=1e-15)
    quarters = np.array([0.25, 0.75])
    assert_allclose(g.quat_slerp(q0, q1, quarters), g.quat_from_yaw(quarters), atol=1e-15)
    # The short way from yaw -3 to yaw 3 runs through yaw pi (0.283 rad), not through yaw 0 (6 rad).
    mid = g.quat_slerp(g.quat_from_yaw(-3.0), g.quat_from_yaw(3.0), 0.5)
    assert g.quat_geodesic(mid, g.quat_from_yaw(math.pi)) == pytest.approx(0.0, abs=1e-7)


@pytest.mark.parametrize("angle", [1.9e-4, 2.1e-4, 1e-3])
def test_slerp_is_accurate_on_both_sides_of_the_small_angle_switch(angle):
    # The 4-vector angle between yaw 0 and yaw `angle` is angle / 2, so these straddle the switch
    # to the series at 1e-4; slerp(yaw 0, yaw a, t) = yaw(t a) either way.
    t = np.array([0.1, 0.25, 0.5, 0.9])
    out = g.quat_slerp(g.quat_from_yaw(0.0), g.quat_from_yaw(angle), t)
    expected = g.quat_from_yaw(t * angle)
    assert_allclose(out[:, 2], expected[:, 2], rtol=1e-12, atol=0)  # the small z part, relatively
    assert_allclose(out, expected, rtol=0, atol=4e-16)


def test_slerp_broadcasts_t():
    rng = np.random.default_rng(3)
    a, b = random_quats(rng, (2, 1)), random_quats(rng, (2, 1))
    t = np.linspace(0.0, 1.0, 5)
    out = g.quat_slerp(a, b, t)
    assert out.shape == (2, 5, 4)
    for i, ti in enumerate(t):
        assert_allclose(out[:, i], g.quat_slerp(a[:, 0], b[:, 0], ti), atol=1e-15)


def test_slerp_of_equal_and_nearly_equal_quats_is_finite():
    rng = np.random.default_rng(4)
    a = random_quats(rng, (3,))
    with np.errstate(all="raise"):
        assert_allclose(g.quat_slerp(a, a, 0.3), a, atol=1e-15)
        assert_allclose(g.quat_slerp(a, -a, 0.3), a, atol=1e-15)
        tiny = g.quat_mul(a, g.quat_from_axis_angle(np.array([1.0, 2.0, 3.0]), 1e-9))
        s = g.quat_slerp(a, tiny, 0.5)
    assert_allclose(s, g.quat_normalize(a + tiny), atol=1e-15)


# --- numpy / torch ------------------------------------------------------------------------------


def _cases(rng):
    a, b = random_quats(rng, (4, 3)), random_quats(rng, (4, 3))
    v = rng.normal(size=(4, 3, 3))
    yaw = rng.uniform(-3.0, 3.0, size=(4, 3))
    t = rng.uniform(size=(4, 3))
    p, q = random_trajectory(rng, (2,), 7)
    states = rng.normal(size=(2, 7, S.STATE_DIM))
    states[..., S.QUAT] = q
    dp, dq = g.increments(p, q)
    return {
        "quat_mul": (g.quat_mul, (a, b)),
        "quat_conj": (g.quat_conj, (a,)),
        "quat_inv": (g.quat_inv, (2.0 * a,)),
        "quat_normalize": (g.quat_normalize, (3.0 * a,)),
        "quat_rotate": (g.quat_rotate, (a, v)),
        "quat_to_matrix": (g.quat_to_matrix, (a,)),
        "quat_from_yaw": (g.quat_from_yaw, (yaw,)),
        "yaw_from_quat": (g.yaw_from_quat, (a,)),
        "quat_from_axis_angle": (g.quat_from_axis_angle, (v, yaw)),
        "quat_from_rotvec": (g.quat_from_rotvec, (v,)),
        "quat_to_rotvec": (g.quat_to_rotvec, (a,)),
        "quat_geodesic": (g.quat_geodesic, (a, b)),
        "quat_slerp": (g.quat_slerp, (a, b, t)),
        "quat_cumprod": (g.quat_cumprod, (a,)),
        "increments": (g.increments, (p, q)),
        "integrate": (g.integrate, (dp, dq, p[:, 0], q[:, 0])),
        "state_increments": (g.state_increments, (states,)),
        "relative_to": (g.relative_to, (p, q, p[:, :1], q[:, :1])),
        "compose": (g.compose, (p, q, p[:, :1], q[:, :1])),
        "state_relative_to": (g.state_relative_to, (states, states[:, -1:])),
    }


def _flat(out):
    return list(out) if isinstance(out, tuple) else [out]


@pytest.mark.parametrize("name", list(_cases(np.random.default_rng(0))))
def test_numpy_and_torch_agree(name):
    fn, args = _cases(np.random.default_rng(5))[name]
    ref = _flat(fn(*args))
    out64 = _flat(fn(*(torch.from_numpy(a) for a in args)))
    out32 = _flat(fn(*(torch.from_numpy(a).float() for a in args)))
    for r, o64, o32 in zip(ref, out64, out32, strict=True):
        assert isinstance(r, np.ndarray) and r.dtype == np.float64
        assert isinstance(o64, torch.Tensor) and o64.dtype == torch.float64
        assert o32.dtype == torch.float32 and o32.shape == r.shape
        assert_allclose(o64.numpy(), r, rtol=0, atol=1e-12)
        assert_allclose(o32.numpy(), r, rtol=0, atol=2e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torch_gradients_are_finite_at_zero_rotation(dtype):
    q = torch.tensor([[0.0, 0.0, 0.0, 1.0], [0.1, -0.2, 0.3, 0.9]], dtype=dtype)
    q = (q / q.norm(dim=-1, keepdim=True)).requires_grad_(True)
    other = q.detach().clone().requires_grad_(True)

    loss = g.quat_geodesic(q, other).sum() + g.quat_geodesic(q, -other).sum()
    loss = loss + g.quat_slerp(q, other, 0.3).sum() + g.quat_to_rotvec(q).sum()
    loss.backward()
    assert torch.isfinite(q.grad).all() and torch.isfinite(other.grad).all()

    rotvec = torch.zeros(2, 3, dtype=dtype, requires_grad=True)
    g.quat_from_rotvec(rotvec).sum().backward()
    # d/dr of sum(q(r)) at r = 0: the vector part is r / 2, so each component has gradient 1/2.
    assert_allclose(rotvec.grad.numpy(), 0.5, atol=1e-6)


def test_geodesic_gradient_away_from_zero_is_the_angle_derivative():
    # For yaw quaternions d_geo(yaw 0, yaw a) = |a|; d/da = sign(a) = 1 at a = 0.7.
    a = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)
    d = g.quat_geodesic(g.quat_from_yaw(torch.tensor(0.0, dtype=torch.float64)), g.quat_from_yaw(a))
    d.backward()
    assert d.item() == pytest.approx(0.7, abs=1e-12)
    assert a.grad.item() == pytest.approx(1.0, abs=1e-9)
