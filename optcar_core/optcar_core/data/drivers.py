r"""Command generators for the simulated corpora: batched, seeded, numpy or torch.

Every generator returns commands ``[v_cmd, steer]`` for ``n`` vehicles over ``T`` control steps
(``dt`` apart), shaped ``(n, T)`` per channel or ``(n, T, 2)`` together. The array kind follows the
generator: a ``numpy.random.Generator`` gives numpy float64 arrays, a ``torch.Generator`` gives
float32 tensors on the generator's device (``dtype=`` overrides either). The same generator state
gives the same arrays.

Names used below:

- knots ``(k_j, v_j)``: integer control steps ``0 = k_0 < k_1 < ...``, ``h_j = k_{j+1} - k_j`` steps
  apart (``knot_interval`` seconds, drawn per gap), with speeds ``v_j`` in ``[v_min, v_max]``
  (a knot is in ``[v_min, 0)`` with probability ``reverse_prob``, else in ``[0, v_max]``);
- the speed profile is the piecewise cubic Bézier curve ``B_j(u)`` with ``u = (k - k_j) / h_j`` and
  control points ``P0 = v_j, P1 = v_j + m_j h_j / 3, P2 = v_{j+1} - m_{j+1} h_j / 3, P3 = v_{j+1}``:
  it passes through every knot and is C1, with Catmull-Rom slopes ``m_j`` (speed per step,
  ``m_0 = 0``) limited to ``|m_j| <= 3 min(v_max - v_j, v_j - v_min) / max(h_{j-1}, h_j)``. That
  keeps every control point in ``[v_min, v_max]``, so the curve stays there too (a Bézier curve
  lies in the convex hull of its control points);
- the steering random walk ``delta_{k+1} = delta_k + sigma z_k`` (``z_k`` standard normal, ``sigma``
  per vehicle in ``step_std``) reflected at ``±steer_max``; reflecting a walk is folding its free
  path with the triangle wave of period ``4 steer_max``. ``smoothing = a`` then low-passes it:
  ``y_k = a y_{k-1} + (1 - a) delta_k``, a convex combination, so it stays within the limits;
- velocity noise: white ``N(0, noise_std^2)`` on each step's speed command, clipped to the limits
  (the paper's section 5 uses ``noise_std = 0.2`` m/s).

Pure pursuit on random closed paths is closed-loop: ``PathFollower`` computes the steering from the
current states inside a simulation loop, vectorised over the vehicles that share a path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple, Sequence

import numpy as np
import torch

from ..backend import Array, like, namespace
from ..control.pure_pursuit import PurePursuitConfig, pure_pursuit
from ..reference import Path

__all__ = [
    "SpeedProfileConfig",
    "SteeringWalkConfig",
    "SpeedProfile",
    "Commands",
    "bezier_profile",
    "random_speed_profile",
    "random_walk_steering",
    "velocity_noise",
    "random_commands",
    "random_closed_path",
    "PathFollower",
]


@dataclass(frozen=True)
class SpeedProfileConfig:
    """Randomised Bézier speed profiles (m/s, s)."""

    v_min: float = -2.0
    v_max: float = 8.0
    reverse_prob: float = 0.15
    knot_interval: tuple[float, float] = (1.0, 3.0)
    noise_std: float = 0.2

    def __post_init__(self) -> None:
        if not self.v_min < self.v_max:
            raise ValueError(f"SpeedProfileConfig.v_min must be below v_max, got {self.v_min} >= {self.v_max}")
        if not 0.0 <= self.reverse_prob <= 1.0:
            raise ValueError(f"SpeedProfileConfig.reverse_prob must be in [0, 1], got {self.reverse_prob}")
        if self.reverse_prob > 0.0 and not self.v_min < 0.0:
            raise ValueError("SpeedProfileConfig.reverse_prob > 0 needs v_min < 0")
        lo, hi = self.knot_interval
        if not 0.0 < lo <= hi:
            raise ValueError(f"SpeedProfileConfig.knot_interval must be (lo, hi) with 0 < lo <= hi, "
                             f"got {self.knot_interval}")
        if not self.noise_std >= 0.0:
            raise ValueError(f"SpeedProfileConfig.noise_std must be >= 0, got {self.noise_std}")


@dataclass(frozen=True)
class SteeringWalkConfig:
    """Random-walk steering (rad, rad per step)."""

    steer_max: float = 0.41
    step_std: tuple[float, float] = (0.005, 0.04)
    smoothing: float = 0.0

    def __post_init__(self) -> None:
        if not self.steer_max > 0.0:
            raise ValueError(f"SteeringWalkConfig.steer_max must be positive, got {self.steer_max}")
        lo, hi = self.step_std
        if not 0.0 <= lo <= hi:
            raise ValueError(f"SteeringWalkConfig.step_std must be (lo, hi) with 0 <= lo <= hi, got {self.step_std}")
        if not 0.0 <= self.smoothing < 1.0:
            raise ValueError(f"SteeringWalkConfig.smoothing must be in [0, 1), got {self.smoothing}")


class SpeedProfile(NamedTuple):
    speed: Array        # (n, T) the Bézier profile (before velocity noise)
    knot_steps: Array   # (n, K) integer steps k_j, from 0; the last ones may lie beyond T - 1
    knot_speeds: Array  # (n, K) v_j


class Commands(NamedTuple):
    actions: Array      # (n, T, 2) [v_cmd, steer], noise included, within the limits
    profile: SpeedProfile


# --- random draws in the generator's backend ----------------------------------------------------------


def _float_dtype(generator: Any, dtype: Any) -> Any:
    if dtype is not None:
        return dtype
    return torch.float32 if isinstance(generator, torch.Generator) else np.float64


def _check_generator(generator: Any) -> None:
    if not isinstance(generator, (np.random.Generator, torch.Generator)):
        raise ValueError(f"generator must be a numpy Generator or a torch Generator, got {generator!r}")


def _uniform(generator: Any, shape: tuple[int, ...], lo: float, hi: float, dtype: Any) -> Array:
    if isinstance(generator, torch.Generator):
        u = torch.rand(shape, generator=generator, device=generator.device, dtype=dtype)
        return lo + (hi - lo) * u
    return generator.uniform(lo, hi, shape).astype(dtype, copy=False)


def _normal(generator: Any, shape: tuple[int, ...], dtype: Any) -> Array:
    if isinstance(generator, torch.Generator):
        return torch.randn(shape, generator=generator, device=generator.device, dtype=dtype)
    return generator.standard_normal(shape).astype(dtype, copy=False)


def _integers(generator: Any, shape: tuple[int, ...], lo: int, hi: int) -> Array:
    """Integers in ``[lo, hi]`` (inclusive), int64."""
    if isinstance(generator, torch.Generator):
        return torch.randint(lo, hi + 1, shape, generator=generator, device=generator.device)
    return generator.integers(lo, hi + 1, shape, dtype=np.int64)


def _take(values: Array, index: Array) -> Array:
    """``values[i, index[i, j]]`` for 2-D ``values`` and ``index``."""
    if isinstance(values, torch.Tensor):
        return torch.gather(values, 1, index)
    return np.take_along_axis(values, index, 1)


def _searchsorted_rows(seq: Array, values: Array) -> Array:
    """Per row ``i``: the index of the last entry of the sorted integer row ``seq[i]`` that is <= ``values[i, j]``."""
    if isinstance(seq, torch.Tensor):
        return torch.searchsorted(seq.contiguous(), values.contiguous(), right=True) - 1
    # numpy has no batched searchsorted: shift row i by i * span so that one sorted search does it.
    n, k = seq.shape
    span = int(max(seq.max(initial=0), values.max(initial=0))) + 1
    offsets = np.arange(n, dtype=np.int64)[:, None] * span
    flat = np.searchsorted((seq + offsets).ravel(), (values + offsets).ravel(), side="right")
    return flat.reshape(values.shape) - 1 - np.arange(n)[:, None] * k


# --- speed -------------------------------------------------------------------------------------------


def bezier_profile(knot_steps: Array, knot_speeds: Array, steps: int, *, v_min: float, v_max: float) -> Array:
    """The C1 piecewise cubic Bézier speed profile ``(n, steps)`` through the knots ``(n, K)``.

    ``knot_steps`` are strictly increasing integers per row, starting at 0 and reaching at least
    ``steps - 1``; ``knot_speeds`` lie in ``[v_min, v_max]`` and so does the profile.
    """
    xp = namespace(knot_speeds)
    if knot_steps.shape != knot_speeds.shape or knot_steps.ndim != 2 or knot_steps.shape[1] < 2:
        raise ValueError(f"bezier_profile needs knot_steps and knot_speeds of one shape (n, K >= 2), got "
                         f"{tuple(knot_steps.shape)} and {tuple(knot_speeds.shape)}")
    v = knot_speeds
    k = knot_steps
    gap = k[:, 1:] - k[:, :-1]                                     # h_j, (n, K-1), integers
    h = like(gap, v)
    # Catmull-Rom slopes at the inner knots, zero at the ends; limited so the control points stay in range.
    inner = (v[:, 2:] - v[:, :-2]) / (h[:, 1:] + h[:, :-1])
    zero = xp.zeros_like(v[:, :1])
    m = xp.concatenate([zero, inner, zero], 1)
    h_max = xp.concatenate([h[:, :1], xp.maximum(h[:, 1:], h[:, :-1]), h[:, -1:]], 1)
    room = xp.clip(xp.minimum(v_max - v, v - v_min), 0.0, None) * 3.0 / h_max
    m = xp.minimum(xp.maximum(m, -room), room)

    if isinstance(k, torch.Tensor):
        t = torch.arange(steps, device=k.device, dtype=k.dtype).expand(k.shape[0], steps)
    else:
        t = np.broadcast_to(np.arange(steps, dtype=k.dtype), (k.shape[0], steps))
    seg = xp.clip(_searchsorted_rows(k, t), 0, k.shape[1] - 2)
    h_seg = _take(h, seg)
    u = like(t - _take(k, seg), v) / h_seg
    p0 = _take(v, seg)
    p3 = _take(v, seg + 1)
    p1 = xp.clip(p0 + _take(m, seg) * h_seg / 3.0, v_min, v_max)
    p2 = xp.clip(p3 - _take(m, seg + 1) * h_seg / 3.0, v_min, v_max)
    w = 1.0 - u
    return w * w * w * p0 + 3.0 * w * w * u * p1 + 3.0 * w * u * u * p2 + u * u * u * p3


def random_speed_profile(n: int, steps: int, *, dt: float, generator: Any,
                         config: SpeedProfileConfig = SpeedProfileConfig(), initial: Array | None = None,
                         dtype: Any = None) -> SpeedProfile:
    """Random Bézier speed profiles (no noise). ``initial (n,)``, if given, is the first knot's speed
    (clipped to the limits), so that a moving vehicle keeps its speed at first. With
    ``reverse_prob = 0`` the whole profile stays in ``[max(v_min, 0), v_max]``."""
    _check_generator(generator)
    if steps < 1 or n < 0:
        raise ValueError(f"random_speed_profile needs n >= 0 and steps >= 1, got n={n}, steps={steps}")
    dtype = _float_dtype(generator, dtype)
    lo = max(1, int(round(config.knot_interval[0] / dt)))
    hi = max(lo, int(round(config.knot_interval[1] / dt)))
    n_knots = max(2, int(math.ceil((steps - 1) / lo)) + 1)
    gaps = _integers(generator, (n, n_knots - 1), lo, hi)
    xp = namespace(gaps)
    knot_steps = xp.concatenate([xp.zeros_like(gaps[:, :1]), xp.cumsum(gaps, 1)], 1)

    forward = _uniform(generator, (n, n_knots), 0.0, 1.0, dtype) * max(config.v_max, 0.0)
    if config.reverse_prob > 0.0:
        reverse = _uniform(generator, (n, n_knots), config.v_min, 0.0, dtype)
        pick = _uniform(generator, (n, n_knots), 0.0, 1.0, dtype) < config.reverse_prob
        speeds = xp.where(pick, reverse, forward)
    else:
        speeds = forward
    # Without reversing knots the profile is kept forward too, not only its knots.
    v_lo = config.v_min if config.reverse_prob > 0.0 else max(config.v_min, 0.0)
    speeds = xp.clip(speeds, v_lo, config.v_max)
    if initial is not None:
        first = xp.clip(like(initial, speeds).reshape(n, 1), v_lo, config.v_max)
        speeds = xp.concatenate([first, speeds[:, 1:]], 1)
    speed = bezier_profile(knot_steps, speeds, steps, v_min=v_lo, v_max=config.v_max)
    return SpeedProfile(speed, knot_steps, speeds)


def velocity_noise(speed: Array, *, generator: Any, std: float, v_min: float, v_max: float) -> Array:
    """``speed`` plus white Gaussian noise of standard deviation ``std``, clipped to ``[v_min, v_max]``."""
    _check_generator(generator)
    xp = namespace(speed)
    noisy = speed + std * _normal(generator, tuple(speed.shape), speed.dtype) if std > 0.0 else speed
    return xp.clip(noisy, v_min, v_max)


# --- steering ----------------------------------------------------------------------------------------


def _fold(x: Array, a: float) -> Array:
    """Reflect ``x`` into ``[-a, a]`` (triangle wave of period ``4a``, identity on ``[-a, a]``)."""
    xp = namespace(x)
    return a - xp.abs((x + a) % (4.0 * a) - 2.0 * a)


def random_walk_steering(n: int, steps: int, *, generator: Any, config: SteeringWalkConfig = SteeringWalkConfig(),
                         initial: Array | None = None, dtype: Any = None) -> Array:
    """Reflected random-walk steering ``(n, steps)`` within ``±config.steer_max``, from ``initial`` (default 0)."""
    _check_generator(generator)
    dtype = _float_dtype(generator, dtype)
    a = config.steer_max
    sigma = _uniform(generator, (n, 1), config.step_std[0], config.step_std[1], dtype)
    z = _normal(generator, (n, steps), dtype)
    xp = namespace(z)
    start = xp.zeros_like(z[:, :1]) if initial is None else like(initial, z).reshape(n, 1)
    increments = xp.concatenate([start, sigma * z[:, 1:]], 1)
    walk = _fold(xp.cumsum(increments, 1), a)
    if config.smoothing > 0.0:
        alpha = config.smoothing
        out = [walk[:, 0]]
        for i in range(1, steps):
            out.append(alpha * out[-1] + (1.0 - alpha) * walk[:, i])
        walk = xp.stack(out, 1)
    return xp.clip(walk, -a, a)


def random_commands(n: int, steps: int, *, dt: float, generator: Any,
                    speed: SpeedProfileConfig = SpeedProfileConfig(),
                    steering: SteeringWalkConfig = SteeringWalkConfig(),
                    initial_speed: Array | None = None, dtype: Any = None) -> Commands:
    """Open-loop commands ``(n, steps, 2)``: Bézier speed plus velocity noise, random-walk steering."""
    profile = random_speed_profile(n, steps, dt=dt, generator=generator, config=speed, initial=initial_speed,
                                   dtype=dtype)
    v_cmd = velocity_noise(profile.speed, generator=generator, std=speed.noise_std, v_min=speed.v_min,
                           v_max=speed.v_max)
    steer = random_walk_steering(n, steps, generator=generator, config=steering, dtype=v_cmd.dtype)
    xp = namespace(v_cmd)
    return Commands(xp.stack([v_cmd, steer], -1), profile)


# --- closed loop: pure pursuit on random paths -------------------------------------------------------------


def random_closed_path(rng: np.random.Generator, *, radius: tuple[float, float] = (5.0, 25.0), modes: int = 3,
                       amplitude: float = 0.2, spacing: float = 0.15,
                       center: tuple[float, float] = (0.0, 0.0)) -> Path:
    """A random smooth closed curve ``r(theta) = R0 (1 + sum_k a_k cos(k theta + phi_k))``, ``k = 2..modes+1``.

    ``R0`` is uniform in ``radius``, ``a_k`` uniform in ``[0, amplitude / k]`` (so ``r > 0`` and the
    curve is simple: it is star-shaped about ``center``), the phases uniform; the curve is turned
    by a random angle and runs counter-clockwise or clockwise with equal odds. Vertices are about
    ``spacing`` metres apart.
    """
    if not 0.0 < radius[0] <= radius[1]:
        raise ValueError(f"random_closed_path radius must be (lo, hi) with 0 < lo <= hi, got {radius}")
    if modes < 0 or not 0.0 <= amplitude < 1.0:
        raise ValueError(f"random_closed_path needs modes >= 0 and amplitude in [0, 1), got {modes}, {amplitude}")
    r0 = rng.uniform(*radius)
    k = np.arange(2, modes + 2)
    a = rng.uniform(0.0, amplitude / k) if modes else np.zeros(0)
    phase = rng.uniform(-math.pi, math.pi, modes)
    turn = rng.uniform(-math.pi, math.pi)
    direction = 1.0 if rng.uniform() < 0.5 else -1.0
    samples = int(np.clip(math.ceil(2.0 * math.pi * r0 * (1.0 + amplitude) / spacing), 64, 20_000))
    theta = 2.0 * math.pi * np.arange(samples) / samples
    r = r0 * (1.0 + np.sum(a[:, None] * np.cos(k[:, None] * theta[None, :] + phase[:, None]), 0))
    angle = direction * theta + turn
    xy = np.stack([center[0] + r * np.cos(angle), center[1] + r * np.sin(angle)], -1)
    return Path.from_points(xy, closed=True)


class PathFollower:
    """Pure pursuit for ``n`` vehicles, vehicle ``i`` following ``paths[path_index[i]]``.

    Call it once per control step with the vehicles' poses; it keeps each vehicle's arc-length
    hint between calls (the first call projects onto the whole path). One ``pure_pursuit`` call
    per path, vectorised over the vehicles on it.
    """

    def __init__(self, paths: Sequence[Path], path_index: Sequence[int] | np.ndarray, *,
                 config: PurePursuitConfig = PurePursuitConfig()) -> None:
        index = np.asarray(path_index, dtype=np.int64).reshape(-1)
        if len(paths) == 0 and index.size:
            raise ValueError("PathFollower needs at least one path")
        if index.size and (index.min() < 0 or index.max() >= len(paths)):
            raise ValueError(f"PathFollower.path_index must lie in [0, {len(paths)}), got {index.min()}..{index.max()}")
        self.paths = list(paths)
        self.path_index = index
        self.config = config
        self._rows = [(p, np.flatnonzero(index == p)) for p in range(len(paths)) if np.any(index == p)]
        self._device_rows: list[tuple[int, Array]] | None = None
        self._s: Array | None = None
        self.cross_track: Array | None = None

    def __len__(self) -> int:
        return self.path_index.size

    def __call__(self, xy: Array, yaw: Array, speed: Array) -> Array:
        """Steering ``(n,)`` for vehicles at ``xy (n, 2)`` with ``yaw`` and ``speed (n,)``."""
        xp = namespace(xy)
        if xy.shape != (len(self), 2):
            raise ValueError(f"PathFollower expects xy of shape ({len(self)}, 2), got {tuple(xy.shape)}")
        if self._device_rows is None:
            if isinstance(xy, torch.Tensor):
                self._device_rows = [(p, torch.as_tensor(r, device=xy.device)) for p, r in self._rows]
            else:
                self._device_rows = list(self._rows)
        steer = xp.zeros_like(yaw)
        cross = xp.zeros_like(yaw)
        first = self._s is None
        s = xp.zeros_like(yaw) if first else self._s
        for p, rows in self._device_rows:
            path = self.paths[p]
            pos = xy[rows]
            hint = path.closest(pos).s if first else s[rows]
            cmd = pure_pursuit(pos, yaw[rows], speed[rows], path, s_hint=hint, config=self.config)
            steer[rows] = cmd.steer
            s[rows] = cmd.s
            cross[rows] = cmd.cross_track
        self._s = s
        self.cross_track = cross
        return steer
