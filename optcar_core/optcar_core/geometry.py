"""Quaternions and SE(3) body-frame increments, for numpy arrays and torch tensors.

Names used throughout:

- ``q = (x, y, z, w)``: a quaternion in ROS order, vector part ``Im(q) = (x, y, z)`` and scalar
  part ``Re(q) = w``. Orientations are unit quaternions that rotate body vectors into the world
  frame; ``q`` and ``-q`` are the same rotation (the double cover).
- ``q1 ⊗ q2``: the Hamilton product (apply ``q2`` first, then ``q1``); ``q^-1 = conj(q) / |q|^2``.
- ``R(q)``: the 3x3 rotation matrix of a unit ``q``, so ``R(q1 ⊗ q2) = R(q1) R(q2)``.
- A trajectory is ``T`` poses ``p[..., T, 3]`` (world positions) and ``q[..., T, 4]``.
- Body-frame increments (paper, appendix A, Eq. euler), for ``k = 1 .. T-1``::

      dq_k = q_{k-1}^-1 ⊗ q_k          dp_k = R(q_{k-1})^T (p_k - p_{k-1})
      q_k  = q_{k-1} ⊗ dq_k            p_k  = p_{k-1} + R(q_{k-1}) dp_k

  They do not change when every pose is moved by the same world-frame rigid motion.
- ``d_geo(q1, q2) = 2 atan2(|Im(q1^-1 ⊗ q2)|, |Re(q1^-1 ⊗ q2)|)`` (paper, Eq. geodesic): the
  angle of the rotation between ``q1`` and ``q2``, in ``[0, pi]``.

Every function takes arrays batched over leading dimensions (they broadcast against each other)
and returns the kind (numpy or torch), dtype and device of its inputs. Unless a docstring says
otherwise, quaternion inputs must be unit quaternions; ``quat_normalize`` makes them so.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .backend import Array, is_torch, like, namespace
from .state import POS, QUAT

__all__ = [
    "quat_mul",
    "quat_conj",
    "quat_inv",
    "quat_normalize",
    "quat_rotate",
    "quat_to_matrix",
    "quat_from_yaw",
    "yaw_from_quat",
    "quat_from_axis_angle",
    "quat_from_rotvec",
    "quat_to_rotvec",
    "quat_geodesic",
    "quat_slerp",
    "quat_cumprod",
    "increments",
    "integrate",
    "state_increments",
    "relative_to",
    "compose",
    "state_relative_to",
]

# Below this angle (rad) slerp and the rotation-vector maps switch to their Taylor series, which
# keeps both the values and the torch gradients finite at zero rotation.
_SMALL_ANGLE = 1e-4


def _check_last(x: Array, size: int, name: str) -> None:
    if x.ndim < 1 or x.shape[-1] != size:
        raise ValueError(f"{name} must have a last dimension of size {size}, got shape {tuple(x.shape)}")


def _check_steps(x: Array, size: int, name: str) -> None:
    if x.ndim < 2 or x.shape[-1] != size:
        raise ValueError(f"{name} must have shape (..., T, {size}), got shape {tuple(x.shape)}")


# Constants are built from the inputs (never copied from the host), so that CUDA callers see no
# hidden host-device transfer or synchronisation.
def _zeros(shape: tuple[int, ...], ref: Array) -> Array:
    if is_torch(ref):
        return ref.new_zeros(tuple(shape))
    return np.zeros(tuple(shape), dtype=ref.dtype)


def _as_float_array(x: object) -> Array:
    if is_torch(x):
        return x if x.is_floating_point() else x.to(dtype=torch.get_default_dtype())
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


def _safe_sqrt(sq: Array) -> Array:
    """``sqrt(sq)`` for ``sq >= 0`` whose torch gradient is 0 rather than NaN at ``sq == 0``."""
    xp = namespace(sq)
    positive = sq > 0
    return xp.where(positive, xp.sqrt(xp.where(positive, sq, 1.0)), 0.0)


def _cross(a: Array, b: Array) -> Array:
    xp = namespace(a, b)
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return xp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], -1)


# --- quaternion algebra ---------------------------------------------------------------------------


def quat_mul(q1: Array, q2: Array) -> Array:
    """Hamilton product ``q1 ⊗ q2`` (any quaternions, not only unit ones)."""
    _check_last(q1, 4, "q1")
    _check_last(q2, 4, "q2")
    xp = namespace(q1, q2)
    x1, y1, z1, w1 = q1[..., 0], q1[..., 1], q1[..., 2], q1[..., 3]
    x2, y2, z2, w2 = q2[..., 0], q2[..., 1], q2[..., 2], q2[..., 3]
    return xp.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        -1,
    )


def quat_conj(q: Array) -> Array:
    """Conjugate ``(-x, -y, -z, w)``; the inverse of a unit quaternion."""
    _check_last(q, 4, "q")
    return namespace(q).concatenate([-q[..., :3], q[..., 3:]], -1)


def quat_inv(q: Array) -> Array:
    """Inverse ``conj(q) / |q|^2`` of any non-zero quaternion."""
    _check_last(q, 4, "q")
    return quat_conj(q) / (q * q).sum(-1)[..., None]


def quat_normalize(q: Array, *, eps: float = 1e-12) -> Array:
    """``q / |q|``; the norm is floored at ``eps`` so a zero quaternion gives zeros, not NaN."""
    _check_last(q, 4, "q")
    xp = namespace(q)
    norm = xp.sqrt((q * q).sum(-1))
    return q / xp.clip(norm, eps, None)[..., None]


def quat_rotate(q: Array, v: Array) -> Array:
    """``R(q) v`` for unit ``q[..., 4]`` and 3-vectors ``v[..., 3]``."""
    _check_last(q, 4, "q")
    _check_last(v, 3, "v")
    u, w = q[..., :3], q[..., 3:]
    uv = _cross(u, v)
    return v + 2.0 * (w * uv + _cross(u, uv))


def quat_to_matrix(q: Array) -> Array:
    """Rotation matrices ``R(q)[..., 3, 3]`` of unit quaternions."""
    _check_last(q, 4, "q")
    xp = namespace(q)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ]
    return xp.stack([xp.stack(row, -1) for row in rows], -2)


def quat_from_yaw(yaw: Array) -> Array:
    """Unit quaternions ``(0, 0, sin(yaw/2), cos(yaw/2))`` of rotations by ``yaw`` about +z."""
    yaw = _as_float_array(yaw)
    xp = namespace(yaw)
    half = 0.5 * yaw
    zero = xp.zeros_like(half)
    return xp.stack([zero, zero, xp.sin(half), xp.cos(half)], -1)


def yaw_from_quat(q: Array) -> Array:
    """Yaw in ``(-pi, pi]``: the heading of the body x-axis in the world xy-plane (ZYX Euler yaw).

    Equal to the rotation angle about world +z for yaw-only orientations; unchanged by ``q -> -q``.
    """
    _check_last(q, 4, "q")
    xp = namespace(q)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    yaw = xp.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    # atan2 returns -pi for a -0.0 numerator; fold it onto +pi.
    return xp.where(yaw <= -math.pi, yaw + 2.0 * math.pi, yaw)


def quat_from_axis_angle(axis: Array, angle: Array) -> Array:
    """Unit quaternions of rotations by ``angle[...]`` (rad) about ``axis[..., 3]`` (any non-zero length)."""
    _check_last(axis, 3, "axis")
    xp = namespace(axis, angle)
    angle = like(angle, axis)
    n = axis / xp.sqrt((axis * axis).sum(-1))[..., None]
    half = 0.5 * angle
    s, c = xp.sin(half), xp.cos(half)
    return xp.concatenate([s[..., None] * n, xp.broadcast_to(c[..., None], s.shape + (1,))], -1)


def quat_from_rotvec(rotvec: Array) -> Array:
    """Unit quaternions of rotation vectors ``rotvec[..., 3]`` (axis times angle); exact at zero."""
    _check_last(rotvec, 3, "rotvec")
    xp = namespace(rotvec)
    sq = (rotvec * rotvec).sum(-1)
    small = sq < _SMALL_ANGLE**2
    angle = xp.sqrt(xp.where(small, 1.0, sq))
    # sin(a/2)/a and cos(a/2) by Taylor series for small a.
    k = xp.where(small, 0.5 - sq / 48.0, xp.sin(0.5 * angle) / angle)
    c = xp.where(small, 1.0 - sq / 8.0, xp.cos(0.5 * angle))
    return xp.concatenate([k[..., None] * rotvec, c[..., None]], -1)


def quat_to_rotvec(q: Array) -> Array:
    """Rotation vectors (axis times angle, angle in ``[0, pi]``) of unit quaternions; ``q`` and ``-q`` agree."""
    _check_last(q, 4, "q")
    xp = namespace(q)
    q = xp.where(q[..., 3:] < 0, -q, q)
    v, w = q[..., :3], q[..., 3]
    sq = (v * v).sum(-1)
    n = _safe_sqrt(sq)
    angle = 2.0 * xp.atan2(n, w)
    small = angle < _SMALL_ANGLE
    # angle / |v| -> 2 / w (1 - |v|^2 / (3 w^2)) as |v| -> 0.
    k = xp.where(small, 2.0 / w * (1.0 - sq / (3.0 * w * w)), angle / xp.where(small, 1.0, n))
    return k[..., None] * v


def quat_geodesic(q1: Array, q2: Array) -> Array:
    """``d_geo(q1, q2)`` in ``[0, pi]`` (paper, Eq. geodesic); the same for ``q`` and ``-q``.

    It is also unchanged by positive rescaling of either argument, so it is well defined for
    non-unit inputs (``conj`` stands in for ``^-1``: they differ by a positive factor). Its torch
    gradient is finite (zero) at ``q1 == q2``.
    """
    xp = namespace(q1, q2)
    d = quat_mul(quat_conj(q1), q2)
    v, w = d[..., :3], d[..., 3]
    return 2.0 * xp.atan2(_safe_sqrt((v * v).sum(-1)), xp.abs(w))


def quat_slerp(q1: Array, q2: Array, t: Array) -> Array:
    """Spherical interpolation from ``q1`` (``t = 0``) to ``q2`` (``t = 1``) the short way round.

    ``t`` broadcasts against the batch dims (without the last axis of 4). When ``q1 . q2 < 0``
    the result runs to ``-q2``, the same rotation. Nearly equal (or equal) inputs give finite
    values and torch gradients.
    """
    _check_last(q1, 4, "q1")
    _check_last(q2, 4, "q2")
    xp = namespace(q1, q2, t)
    t = float(t) if isinstance(t, (int, float)) else like(t, q1)[..., None]
    q2 = xp.where((q1 * q2).sum(-1, keepdims=True) < 0, -q2, q2)
    diff, summ = q1 - q2, q1 + q2
    # The angle between q1 and q2 as 4-vectors; accurate near 0, unlike acos(q1 . q2).
    omega = (2.0 * xp.atan2(_safe_sqrt((diff * diff).sum(-1)), _safe_sqrt((summ * summ).sum(-1))))[..., None]
    small = omega < _SMALL_ANGLE
    safe = xp.where(small, 1.0, omega)

    def ratio(a: Array) -> Array:  # sin(a omega) / sin(omega)
        series = a * (1.0 + (1.0 - a * a) * omega * omega / 6.0)
        return xp.where(small, series, xp.sin(a * safe) / xp.sin(safe))

    return quat_normalize(ratio(1.0 - t) * q1 + ratio(t) * q2)


def quat_cumprod(q: Array) -> Array:
    """Running products ``out_k = q_0 ⊗ q_1 ⊗ ... ⊗ q_k`` along the step axis of ``q[..., T, 4]``.

    A log2(T)-step parallel prefix scan, so a rollout costs a handful of batched products rather
    than one per step.
    """
    _check_steps(q, 4, "q")
    xp = namespace(q)
    out, shift, steps = q, 1, q.shape[-2]
    while shift < steps:
        # out_k holds the product over (k - shift, k]; extend it to (k - 2 shift, k].
        out = xp.concatenate([out[..., :shift, :], quat_mul(out[..., :-shift, :], out[..., shift:, :])], -2)
        shift *= 2
    return out


# --- body-frame increments ------------------------------------------------------------------------


def increments(p: Array, q: Array) -> tuple[Array, Array]:
    """Body-frame increments ``(dp[..., T-1, 3], dq[..., T-1, 4])`` of poses ``p[..., T, 3]``, ``q[..., T, 4]``."""
    _check_steps(p, 3, "p")
    _check_steps(q, 4, "q")
    if p.shape[-2] != q.shape[-2] or p.shape[-2] < 1:
        raise ValueError(
            f"p and q must hold the same number T >= 1 of poses, got shapes {tuple(p.shape)} and {tuple(q.shape)}"
        )
    prev = q[..., :-1, :]
    dq = quat_mul(quat_inv(prev), q[..., 1:, :])
    dp = quat_rotate(quat_conj(prev), p[..., 1:, :] - p[..., :-1, :])
    return dp, dq


def integrate(dp: Array, dq: Array, p0: Array | None = None, q0: Array | None = None) -> tuple[Array, Array]:
    """The trajectory ``(p[..., T, 3], q[..., T, 4])`` that starts at ``(p0, q0)`` and has the given increments.

    ``dp[..., T-1, 3]`` and ``dq[..., T-1, 4]`` as from ``increments``; the start pose
    ``p0[..., 3]``, ``q0[..., 4]`` (default: origin and identity) is the first output pose. All
    batch dims broadcast. The quaternions are not renormalised: pass unit ``dq``.
    """
    _check_steps(dp, 3, "dp")
    _check_steps(dq, 4, "dq")
    if dp.shape[-2] != dq.shape[-2]:
        raise ValueError(
            f"dp and dq must hold the same number of steps, got shapes {tuple(dp.shape)} and {tuple(dq.shape)}"
        )
    xp = namespace(dp, dq, p0, q0)
    p0 = _zeros((3,), dp) if p0 is None else like(p0, dp)
    q0 = xp.concatenate([_zeros((3,), dq), _zeros((1,), dq) + 1.0]) if q0 is None else like(q0, dq)
    _check_last(p0, 3, "p0")
    _check_last(q0, 4, "q0")
    q_rest = quat_mul(q0[..., None, :], quat_cumprod(dq))
    q_all = xp.concatenate([xp.broadcast_to(q0[..., None, :], tuple(q_rest.shape[:-2]) + (1, 4)), q_rest], -2)
    steps = quat_rotate(q_all[..., :-1, :], dp)
    start = _zeros(tuple(steps.shape[:-2]) + (1, 3), steps)
    p_all = p0[..., None, :] + xp.concatenate([start, xp.cumsum(steps, -2)], -2)
    # p_all already carries every batch dim; adding zeros gives q_all the same ones as a fresh
    # (writable) array, which broadcast_to would not.
    return p_all, q_all + xp.zeros_like(p_all[..., :1])


def state_increments(states: Array) -> tuple[Array, Array]:
    """``increments`` of the poses in 13-D state trajectories ``states[..., T, 13]``."""
    return increments(states[..., POS], states[..., QUAT])


# --- frames -------------------------------------------------------------------------------------


def relative_to(p: Array, q: Array, p_ref: Array, q_ref: Array) -> tuple[Array, Array]:
    """Poses ``(p, q)`` expressed in the frame of the reference pose ``(p_ref, q_ref)``.

    ``(R(q_ref)^T (p - p_ref), q_ref^-1 ⊗ q)``; shapes broadcast as usual, so to express a
    trajectory ``p[..., T, 3]`` in the frame of one pose per batch pass ``p_ref[..., None, :]``.
    """
    _check_last(p, 3, "p")
    _check_last(p_ref, 3, "p_ref")
    q_ref_inv = quat_conj(q_ref)
    return quat_rotate(q_ref_inv, p - p_ref), quat_mul(q_ref_inv, q)


def compose(p_rel: Array, q_rel: Array, p_ref: Array, q_ref: Array) -> tuple[Array, Array]:
    """Inverse of ``relative_to``: ``(p_ref + R(q_ref) p_rel, q_ref ⊗ q_rel)`` in the world frame."""
    _check_last(p_rel, 3, "p_rel")
    _check_last(p_ref, 3, "p_ref")
    return p_ref + quat_rotate(q_ref, p_rel), quat_mul(q_ref, q_rel)


def state_relative_to(states: Array, ref: Array) -> Array:
    """13-D ``states`` with their poses expressed in the frame of the pose of ``ref[..., 13]``.

    The body-frame velocities are unchanged. Broadcasting as in ``relative_to``: for a history
    ``states[..., T, 13]`` relative to the current state, pass ``ref[..., None, :]``.
    """
    _check_last(states, 13, "states")
    _check_last(ref, 13, "ref")
    xp = namespace(states, ref)
    p, q = relative_to(states[..., POS], states[..., QUAT], ref[..., POS], ref[..., QUAT])
    vel = xp.broadcast_to(states[..., QUAT.stop:], tuple(p.shape[:-1]) + (states.shape[-1] - QUAT.stop,))
    return xp.concatenate([p, q, vel], -1)
