r"""The DBM rollout of ``DBMDynamics`` as one fused Triton kernel (CUDA), for DBM-MPPI's latency goal.

Why a kernel of its own. A DBM rollout is ``N`` sequential RK4 steps of a 7-D state per sample: a few
hundred flops per step, no data to speak of. As torch operations, even compiled to one fused kernel per
RK4 step and replayed from a CUDA graph, it costs ``N`` launches and ``N`` round trips of the state
through memory; at ``N = 50`` that alone is most of a 2 ms MPPI step. Here every sample's state stays
in registers for the whole horizon: one launch, ``K / BLOCK`` programs, and the only memory traffic is
reading the actions and writing the 13-D states.

The kernel reads the 13-D state and the wheel-speed estimate (``dbm.from_state13``), computes exactly
``dbm.step`` (appendix C; RK4 with the input held over the step), applies the ``D`` pending actions first
like ``DBMDynamics`` (its docstring), and writes ``dbm.to_state13`` of each state. It takes float32 and
float parameters only: per-vehicle parameter arrays, other dtypes and CPU tensors stay on the torch path
(``supports``).

The chain has no libdevice transcendentals. The yaw is carried as its half-angle pair
``(cos, sin)(yaw / 2)`` (what the 13-D states store anyway), RK4's stages turn it by their small yaw
offsets through the angle-addition formulas, and the sines and cosines of those offsets and of the
steering angle (at most 1 rad) come from their Taylor series to the 11th and 12th power, whose
truncation lies below float32 rounding up to 1 rad (2e-10; 1e-6 at 2 rad). The yaw offsets are at
most ``dt * |r|``: 1 rad at ``dt = 0.02`` s takes a yaw rate of 50 rad/s, far beyond any car's. A
step then costs a few hundred FMAs, not a dozen range-reduced ``sin``/``cos`` calls.

``atan2`` is built from basic operations (an odd degree-17 polynomial for ``atan`` on ``[0, 1]``, fitted
to 9e-8 rad, with octant reduction) rather than taken from libdevice, so that the kernel also runs
under Triton's CPU interpreter (``TRITON_INTERPRET=1``), which is how the test suite checks it
against ``dbm.step`` on a machine without a GPU.
"""

from __future__ import annotations

import dataclasses
import math
import os

import torch
from torch import Tensor

from ..dynamics.dbm import DBMParams

__all__ = ["available", "supports", "rollout", "wheel_speed"]

try:  # Triton comes with CUDA builds of torch; the CPU build and a bare Jetson image may lack it
    import triton
    import triton.language as tl
except ImportError:  # pragma: no cover - depends on the installation
    triton = None

INTERPRETED = os.environ.get("TRITON_INTERPRET", "0") == "1"  # Triton's CPU interpreter (tests)
WHEEL_BLOCK = 256  # history steps per chunk of the wheel-speed sum (M = 250: one)
BLOCK = 64  # samples per program: K = 600 gives 10 programs, each keeping its states in registers


def available() -> bool:
    """True when Triton is importable (the kernel may then run on CUDA tensors)."""
    return triton is not None


def supports(params: DBMParams, device: torch.device, dtype: torch.dtype) -> bool:
    """Whether ``rollout`` can run for these parameters and tensors: Triton present, float parameters,
    float32 on a CUDA device (on the CPU under ``TRITON_INTERPRET=1``), and a steering limit of at most 1 rad."""
    scalar = all(isinstance(value, (int, float)) for value in dataclasses.astuple(params))
    on_device = device.type == "cuda" or (INTERPRETED and device.type == "cpu")
    steer = scalar and abs(float(params.steer_max)) <= 1.0  # the kernel's sin and cos series hold to 1 rad
    return available() and scalar and steer and dtype == torch.float32 and on_device


def rollout(state: Tensor, v_w: Tensor | None, actions: Tensor, pending: Tensor | None, params: DBMParams,
            dt: float) -> Tensor:
    """``dbm.to_state13`` of the states after each action, from the 13-D ``state (13,)`` and the wheel speed
    ``v_w ()`` (None: ``v_long``, as ``dbm.from_state13``), ``actions (K, N, 2)``, and ``pending (D, 2)``
    the issued actions applied before them (None for D = 0) -> ``(K, N, 13)``. The conversion of the
    state into the DBM's happens in the kernel too, so a rollout is one launch and no other operation."""
    if triton is None:
        raise RuntimeError("dbm_kernel.rollout needs Triton (pip install triton, or a CUDA build of torch)")
    samples, horizon, _ = actions.shape
    actions = actions.contiguous()
    state = state.reshape(13).to(actions.dtype).contiguous()
    wheel = state if v_w is None else v_w.reshape(1).to(actions.dtype).contiguous()  # read only with HAS_VW
    delay = 0 if pending is None else int(pending.shape[0])
    pending = actions if pending is None else pending.to(actions.dtype).contiguous()  # D = 0: never read
    out = torch.empty(samples, horizon, 13, device=actions.device, dtype=actions.dtype)
    p = params
    _rollout_kernel[(triton.cdiv(samples, BLOCK),)](  # reciprocals: multiplications in the chain, not divisions
        state, wheel, pending, actions, out, samples,
        1.0 / float(p.mass), 1.0 / float(p.yaw_inertia), float(p.l_f), float(p.l_r), float(p.steer_max),
        float(p.wheel_speed_min), float(p.wheel_speed_max), 1.0 / float(p.wheel_time_constant), float(p.drive_constant),
        float(p.cornering_stiffness_front), float(p.cornering_stiffness_rear), float(p.rolling_resistance),
        float(p.drag_coefficient), float(dt),
        HORIZON=horizon, DELAY=delay, HAS_VW=v_w is not None, BLOCK=BLOCK,
    )
    return out


def wheel_speed(start: Tensor, commands: Tensor, params: DBMParams, dt: float) -> Tensor:
    """``DBMDynamics.wheel_speed`` in one launch: ``v_w = a^M v_0 + h sum_k a^(M-1-k) clip(d_w,k)`` with
    ``h = dt / T_w``, ``a = 1 - h``, from the first history state's ``v_long`` ``start (1,)`` (a view) and
    the ``M`` commanded wheel speeds ``commands (M,)`` (any stride) -> ``()``. ``M`` is a runtime
    argument: a growing history recompiles only when it needs another chunk of ``WHEEL_BLOCK``."""
    if triton is None:
        raise RuntimeError("dbm_kernel.wheel_speed needs Triton (pip install triton, or a CUDA build of torch)")
    h = float(dt) / float(params.wheel_time_constant)
    if not 0.0 < h < 1.0:  # a = 1 - h must be positive for the exp2/log2 powers (dt < T_w)
        raise ValueError(f"dbm_kernel.wheel_speed needs dt < wheel_time_constant, got {dt} and "
                         f"{params.wheel_time_constant}")
    out = torch.empty((), device=commands.device, dtype=commands.dtype)
    steps = commands.shape[0]
    _wheel_kernel[(1,)](start, commands, out, steps, commands.stride(0), h, math.log2(1.0 - h),
                        float(params.wheel_speed_min), float(params.wheel_speed_max),
                        CHUNKS=triton.cdiv(steps, WHEEL_BLOCK), BLOCK=WHEEL_BLOCK)
    return out


if triton is not None:
    @triton.jit
    def _atan2(y, x):
        ax = tl.abs(x)
        ay = tl.abs(y)
        big = tl.maximum(ax, ay)
        a = tl.minimum(ax, ay) / tl.where(big > 0.0, big, 1.0)
        z = a * a  # atan(a) = a * P(a^2), P's coefficients from highest to lowest below
        poly = 0.0024567218497395515
        poly = poly * z - 0.014401350170373917
        poly = poly * z + 0.03978121653199196
        poly = poly * z - 0.07234857231378555
        poly = poly * z + 0.10498946905136108
        poly = poly * z - 0.14161229133605957
        poly = poly * z + 0.19985906779766083
        poly = poly * z - 0.33332598209381104
        poly = poly * z + 0.9999998807907104
        r = a * poly
        r = tl.where(ay > ax, 1.5707963267948966 - r, r)
        r = tl.where(x < 0.0, 3.141592653589793 - r, r)
        return tl.where(y < 0.0, -r, r)

    @triton.jit
    def _sincos_small(x):
        # sin and cos of |x| <= 1 rad by their Taylor series to x^11 and x^12 (truncation below 2e-10,
        # under float32 rounding): no libdevice range reduction in the sequential chain
        z = x * x
        sin = x * (1.0 - z * 0.16666666666666666 * (1.0 - z * 0.05 * (1.0 - z * 0.023809523809523808 * (
            1.0 - z * 0.013888888888888888 * (1.0 - z * 0.00909090909090909)))))
        cos = 1.0 - z * 0.5 * (1.0 - z * 0.08333333333333333 * (1.0 - z * 0.03333333333333333 * (
            1.0 - z * 0.017857142857142856 * (1.0 - z * 0.011111111111111112 * (1.0 - z * 0.007575757575757576)))))
        return sin, cos

    @triton.jit
    def _turned(cos_y, sin_y, delta):
        # cos and sin of (yaw + delta) from those of yaw, for a stage's small yaw offset delta
        sin_d, cos_d = _sincos_small(delta)
        return cos_y * cos_d - sin_y * sin_d, sin_y * cos_d + cos_y * sin_d

    @triton.jit
    def _derivatives(cos_y, sin_y, v_long, v_lat, r, v_w, d_w, steer, cos_s, sin_s,
                     inv_mass, inv_inertia, l_f, l_r, inv_t_w, c_a, c_f, c_r, c_roll, c_drag):
        alpha_f = steer - _atan2(v_lat + r * l_f, v_long)
        alpha_r = -_atan2(v_lat - r * l_r, tl.abs(v_long))
        f_drive = 0.5 * c_a * (v_w - v_long)
        f_front = c_f * alpha_f
        f_rear = c_r * alpha_r
        sign = tl.where(v_long > 0.0, 1.0, tl.where(v_long < 0.0, -1.0, 0.0))
        f_long = f_drive * cos_s + f_drive - f_front * sin_s - c_roll * sign - c_drag * v_long * tl.abs(v_long)
        f_lat = f_drive * sin_s + f_front * cos_s + f_rear
        tau_z = (f_drive * sin_s + f_front * cos_s) * l_f - f_rear * l_r
        return (v_long * cos_y - v_lat * sin_y, v_long * sin_y + v_lat * cos_y, r,
                f_long * inv_mass + v_lat * r, f_lat * inv_mass - v_long * r, tau_z * inv_inertia,
                (d_w - v_w) * inv_t_w)

    @triton.jit
    def _action(actions_ptr, pending_ptr, k, live, t, HORIZON: tl.constexpr, DELAY: tl.constexpr):
        # The action applied at step t (the input delay: the D pending ones first, then action t - D of
        # each sample); zeros past the horizon.
        late = t >= DELAY
        src = actions_ptr + (k * HORIZON + (t - DELAY)) * 2
        inside = live & late & (t < HORIZON)
        d_w = tl.where(late, tl.load(src, mask=inside, other=0.0),
                       tl.load(pending_ptr + t * 2, mask=t < DELAY, other=0.0))
        steer = tl.where(late, tl.load(src + 1, mask=inside, other=0.0),
                         tl.load(pending_ptr + t * 2 + 1, mask=t < DELAY, other=0.0))
        return d_w, steer

    @triton.jit
    def _rollout_kernel(state_ptr, v_w_ptr, pending_ptr, actions_ptr, out_ptr, samples,
                        inv_mass, inv_inertia, l_f, l_r, steer_max, vw_min, vw_max, inv_t_w, c_a, c_f, c_r, c_roll,
                        c_drag, dt,
                        HORIZON: tl.constexpr, DELAY: tl.constexpr, HAS_VW: tl.constexpr, BLOCK: tl.constexpr):
        k = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
        live = k < samples
        zero = tl.zeros([BLOCK], dtype=tl.float32)
        # dbm.from_state13: position, yaw of the quaternion [qx, qy, qz, qw] (state.yaw_of), body velocities
        qx = tl.load(state_ptr + 3)
        qy = tl.load(state_ptr + 4)
        qz = tl.load(state_ptr + 5)
        qw = tl.load(state_ptr + 6)
        px = zero + tl.load(state_ptr + 0)
        py = zero + tl.load(state_ptr + 1)
        yaw = _atan2(zero + 2.0 * (qw * qz + qx * qy), zero + 1.0 - 2.0 * (qy * qy + qz * qz))
        # The yaw is carried as the half-angle pair (cos, sin)(yaw / 2), which is also what the 13-D
        # states store, and turned by each step's small increment: no sin or cos of the growing yaw.
        cos_h = tl.cos(0.5 * yaw)
        sin_h = tl.sin(0.5 * yaw)
        v_long = zero + tl.load(state_ptr + 7)
        v_lat = zero + tl.load(state_ptr + 8)
        r = zero + tl.load(state_ptr + 12)
        if HAS_VW:
            v_w = zero + tl.load(v_w_ptr)
        else:
            v_w = v_long
        h = 0.5 * dt
        sixth = dt / 6.0
        # Each step's action is loaded one step ahead, so that its memory latency hides behind the
        # previous step's arithmetic instead of stalling the sequential chain.
        next_d_w, next_steer = _action(actions_ptr, pending_ptr, k, live, 0, HORIZON, DELAY)
        for t in range(HORIZON):
            d_w, steer = next_d_w, next_steer
            next_d_w, next_steer = _action(actions_ptr, pending_ptr, k, live, t + 1, HORIZON, DELAY)
            d_w = tl.minimum(tl.maximum(d_w, vw_min), vw_max)
            steer = tl.minimum(tl.maximum(steer, -steer_max), steer_max)
            sin_s, cos_s = _sincos_small(steer)  # |steer| <= steer_max <= 1 rad (supports)
            cos_y = cos_h * cos_h - sin_h * sin_h
            sin_y = 2.0 * cos_h * sin_h
            k1 = _derivatives(cos_y, sin_y, v_long, v_lat, r, v_w, d_w, steer, cos_s, sin_s,
                              inv_mass, inv_inertia, l_f, l_r, inv_t_w, c_a, c_f, c_r, c_roll, c_drag)
            cos_2, sin_2 = _turned(cos_y, sin_y, h * k1[2])
            k2 = _derivatives(cos_2, sin_2, v_long + h * k1[3], v_lat + h * k1[4], r + h * k1[5], v_w + h * k1[6],
                              d_w, steer, cos_s, sin_s,
                              inv_mass, inv_inertia, l_f, l_r, inv_t_w, c_a, c_f, c_r, c_roll, c_drag)
            cos_3, sin_3 = _turned(cos_y, sin_y, h * k2[2])
            k3 = _derivatives(cos_3, sin_3, v_long + h * k2[3], v_lat + h * k2[4], r + h * k2[5], v_w + h * k2[6],
                              d_w, steer, cos_s, sin_s,
                              inv_mass, inv_inertia, l_f, l_r, inv_t_w, c_a, c_f, c_r, c_roll, c_drag)
            cos_4, sin_4 = _turned(cos_y, sin_y, dt * k3[2])
            k4 = _derivatives(cos_4, sin_4, v_long + dt * k3[3], v_lat + dt * k3[4], r + dt * k3[5],
                              v_w + dt * k3[6], d_w, steer, cos_s, sin_s,
                              inv_mass, inv_inertia, l_f, l_r, inv_t_w, c_a, c_f, c_r, c_roll, c_drag)
            px = px + sixth * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
            py = py + sixth * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
            sin_t, cos_t = _sincos_small(0.5 * sixth * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]))
            cos_h, sin_h = cos_h * cos_t - sin_h * sin_t, sin_h * cos_t + cos_h * sin_t
            norm = 1.5 - 0.5 * (cos_h * cos_h + sin_h * sin_h)  # one Newton step back to the unit circle
            cos_h = cos_h * norm
            sin_h = sin_h * norm
            v_long = v_long + sixth * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
            v_lat = v_lat + sixth * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4])
            r = r + sixth * (k1[5] + 2.0 * (k2[5] + k3[5]) + k4[5])
            v_w = v_w + sixth * (k1[6] + 2.0 * (k2[6] + k3[6]) + k4[6])
            # dbm.to_state13: [px, py, 0, 0, 0, sin(yaw/2), cos(yaw/2), v_long, v_lat, 0, 0, 0, r]
            dst = out_ptr + (k * HORIZON + t) * 13
            tl.store(dst + 0, px, mask=live)
            tl.store(dst + 1, py, mask=live)
            tl.store(dst + 2, zero, mask=live)
            tl.store(dst + 3, zero, mask=live)
            tl.store(dst + 4, zero, mask=live)
            tl.store(dst + 5, sin_h, mask=live)
            tl.store(dst + 6, cos_h, mask=live)
            tl.store(dst + 7, v_long, mask=live)
            tl.store(dst + 8, v_lat, mask=live)
            tl.store(dst + 9, zero, mask=live)
            tl.store(dst + 10, zero, mask=live)
            tl.store(dst + 11, zero, mask=live)
            tl.store(dst + 12, r, mask=live)

    @triton.jit
    def _wheel_kernel(start_ptr, commands_ptr, out_ptr, steps, stride, h, log2_a, vw_min, vw_max,
                      CHUNKS: tl.constexpr, BLOCK: tl.constexpr):
        acc = tl.zeros([BLOCK], dtype=tl.float32)
        for chunk in range(CHUNKS):
            k = chunk * BLOCK + tl.arange(0, BLOCK)
            live = k < steps
            command = tl.minimum(tl.maximum(tl.load(commands_ptr + k * stride, mask=live, other=0.0), vw_min), vw_max)
            weight = tl.exp2((steps - 1 - k).to(tl.float32) * log2_a)  # a^(M-1-k)
            acc += tl.where(live, weight * command, 0.0)
        decay = tl.exp2(steps * log2_a)  # a^M
        tl.store(out_ptr, decay * tl.load(start_ptr) + h * tl.sum(acc, axis=0))
