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

Pure pursuit on random closed paths is closed-loop: ``PathFollower`` (or the functional
``pursuit_on_paths``) computes the steering from the current states inside a simulation loop. The
paths are padded to one segment count and flattened (``PathBatch``), so that every vehicle, on
whichever path, is served by the same fixed set of batched operations: a gather of ``width``
candidate segments around its previous projection, an argmin, and one sorted search over all
paths for the look-ahead point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence, cast

import numpy as np
import torch

from ..backend import Array, DType, Generator, clip, like, namespace
from ..control.pure_pursuit import PurePursuitCommand, PurePursuitConfig
from ..reference import ReferencePath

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
    "random_closed_path_bounds",
    "PathBatch",
    "PathProjection",
    "path_batch",
    "closest_on_paths",
    "point_on_paths",
    "pursuit_on_paths",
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
# ``dtype`` is of the generator's kind (``_float_dtype``), hence the casts in each branch.


def _float_dtype(generator: Generator, dtype: DType | None) -> DType:
    if dtype is not None:
        return dtype
    return torch.float32 if isinstance(generator, torch.Generator) else np.float64


def _check_generator(generator: object) -> None:
    if not isinstance(generator, (np.random.Generator, torch.Generator)):
        raise ValueError(f"generator must be a numpy Generator or a torch Generator, got {generator!r}")


def _uniform(generator: Generator, shape: tuple[int, ...], lo: float, hi: float, dtype: DType) -> Array:
    if isinstance(generator, torch.Generator):
        u = torch.rand(shape, generator=generator, device=generator.device, dtype=cast(torch.dtype, dtype))
        return lo + (hi - lo) * u
    return generator.uniform(lo, hi, shape).astype(cast("np.dtype | type[np.generic]", dtype), copy=False)


def _normal(generator: Generator, shape: tuple[int, ...], dtype: DType) -> Array:
    if isinstance(generator, torch.Generator):
        return torch.randn(shape, generator=generator, device=generator.device, dtype=cast(torch.dtype, dtype))
    return generator.standard_normal(shape).astype(cast("np.dtype | type[np.generic]", dtype), copy=False)


def _integers(generator: Generator, shape: tuple[int, ...], lo: int, hi: int) -> Array:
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

    t: Array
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


def random_speed_profile(n: int, steps: int, *, dt: float, generator: Generator,
                         config: SpeedProfileConfig = SpeedProfileConfig(), initial: Array | None = None,
                         dtype: DType | None = None) -> SpeedProfile:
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


def velocity_noise(speed: Array, *, generator: Generator, std: float, v_min: float, v_max: float) -> Array:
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


def random_walk_steering(n: int, steps: int, *, generator: Generator, config: SteeringWalkConfig = SteeringWalkConfig(),
                         initial: Array | None = None, dtype: DType | None = None) -> Array:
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


def random_commands(n: int, steps: int, *, dt: float, generator: Generator,
                    speed: SpeedProfileConfig = SpeedProfileConfig(),
                    steering: SteeringWalkConfig = SteeringWalkConfig(),
                    initial_speed: Array | None = None, dtype: DType | None = None) -> Commands:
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
                       center: tuple[float, float] = (0.0, 0.0)) -> ReferencePath:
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
    return ReferencePath.from_points(xy, closed=True)


def random_closed_path_bounds(radius: tuple[float, float], *, window: float, modes: int = 3,
                              amplitude: float = 0.2, spacing: float = 0.15) -> tuple[int, int]:
    """Upper bounds ``(segments, width)`` over every ``random_closed_path(radius=radius, ...)``.

    ``segments``: its segment count ``N(R0)``, which grows with ``R0``, so the bound is at
    ``radius[1]``. ``width``: the candidate segments of a closest-point search within ``window``
    metres of arc length (``2 half + 1``, ``half = ceil(window / shortest segment) + 1``). A segment
    is a chord between radii ``r >= R0 (1 - amplitude H)`` (``H = sum 1/k``, ``k = 2..modes+1``)
    ``2 pi / N`` apart, so at least ``c(R0, N) = 2 R0 (1 - amplitude H) sin(pi / N)``. While ``N``
    stays constant ``c`` grows with ``R0``; where ``N`` steps up, ``c`` drops, and the smallest of
    those drops is the first. So the shortest chord is the lesser of ``c`` at ``radius[0]`` and
    just past the first step above it. With these sizes fixed, batches of random paths keep one shape.
    """
    def samples(r0: float) -> int:
        return int(np.clip(math.ceil(2.0 * math.pi * r0 * (1.0 + amplitude) / spacing), 64, 20_000))

    def chord(r0: float, n: int) -> float:
        return 2.0 * r0 * (1.0 - amplitude * harmonic) * math.sin(math.pi / n)

    harmonic = sum(1.0 / k for k in range(2, modes + 2))
    n_lo = samples(radius[0])
    shortest = chord(radius[0], n_lo)
    if n_lo < samples(radius[1]):
        step_up = n_lo * spacing / (2.0 * math.pi * (1.0 + amplitude))   # where N becomes n_lo + 1
        shortest = min(shortest, chord(max(radius[0], step_up), n_lo + 1))
    half = int(math.ceil(window / (shortest * (1.0 - 1e-9)))) + 1
    return samples(radius[1]), 2 * half + 1


# --- pure pursuit batched over vehicles on many paths --------------------------------------------------


class PathBatch(NamedTuple):
    """``P`` paths, padded and flattened, plus the look-ups of ``m`` vehicles on them.

    Each path has a row of ``R = W + S + W`` segment entries (``S`` the most segments of any path,
    ``W`` the candidates of a windowed search): entry ``W + j`` of path ``p``'s row, at flat index
    ``p * R + W + j``, holds segment ``j`` for ``j`` in ``[-W, S + W)``, wrapped round a closed path
    and clamped to its ends on an open one. So the ``W`` consecutive candidates from any start in
    ``[-W, S)`` are a plain gather (no modulo). ``keys`` (float64) holds vertex ``j`` of path ``p`` at
    ``p * (S + 1) + j``: its arc length (rounded to the query dtype first) plus ``p * stride``,
    padded with the path's length; ``stride`` is a power of two above every length, so one sorted
    search over all paths finds each vehicle's segment, exactly as a search of its own path would.
    """

    ax: Array          # (P * R,) segment start x
    ay: Array
    dx: Array          # segment vector
    dy: Array
    inv_len2: Array    # 1 / |segment|^2
    seg_len: Array
    seg_s: Array       # arc length at the segment start
    keys: Array        # (P * (S + 1),) float64, sorted
    segments: int      # S
    width: int         # W
    seg_base: Array    # (m,) int64: p * R + W, the flat index of segment 0 of each vehicle's path p
    key_base: Array    # (m,) int64: p * (S + 1)
    key_offset: Array  # (m,) float64: p * stride
    length: Array      # (m,) path length L
    n_seg: Array       # (m,) int64
    half: Array        # (m,) int64: half window, in segments
    span: Array        # (m,) int64: 2 half + 1 (windowed), or n_seg where the window covers the path
    local: Array       # (m,) bool: windowed search (else the whole path)
    closed: Array      # (m,) bool
    all_closed: bool
    any_closed: bool


class PathProjection(NamedTuple):
    s: Array         # arc length of the projection (wrapped on a closed path)
    distance: Array  # from the query point to the path
    segment: Array   # int64 segment index, within the vehicle's own path


def _int_like(values: np.ndarray, ref: Array) -> Array:
    """Host integers as int64 of ``ref``'s kind and device."""
    if isinstance(ref, torch.Tensor):
        return torch.as_tensor(values, dtype=torch.int64, device=ref.device)
    return np.asarray(values, dtype=np.int64)


def _mask_like(values: np.ndarray, ref: Array) -> Array:
    if isinstance(ref, torch.Tensor):
        return torch.as_tensor(values, dtype=torch.bool, device=ref.device)
    return np.asarray(values, dtype=bool)


def _f64(x: Array) -> Array:
    return x.to(torch.float64) if isinstance(x, torch.Tensor) else x.astype(np.float64)


def _arange(n: int, ref: Array) -> Array:
    return torch.arange(n, device=ref.device) if isinstance(ref, torch.Tensor) else np.arange(n)


def _gather(table: Array, index: Array) -> Array:
    """``table[index]`` for a 1-D table (a flat ``index_select``: far cheaper than advanced indexing)."""
    if isinstance(table, torch.Tensor):
        return table.index_select(0, index.reshape(-1)).view(index.shape)
    return table[index]


def _search_elements(ref: Array) -> int:
    """Elements per piece of a whole-path search (as ``reference.ReferencePath.closest`` chunks its own)."""
    if not isinstance(ref, torch.Tensor):
        return 1 << 16
    return 1 << 22 if ref.device.type != "cpu" else 1 << 18


def path_batch(paths: Sequence[ReferencePath], path_index: Sequence[int] | np.ndarray, *, like_array: Array,
               window: float, segments: int = 0, width: int = 0) -> PathBatch:
    """The ``PathBatch`` of vehicles ``i`` following ``paths[path_index[i]]`` (arrays like ``like_array``).

    ``window`` is the search window (m of arc length) of ``closest_on_paths`` with a hint.
    ``segments`` and ``width`` are minimum sizes (``random_closed_path_bounds``): batches padded
    to the same sizes have the same shapes, which a compiled step needs.
    """
    index = np.asarray(path_index, dtype=np.int64).reshape(-1)
    if not len(paths):
        raise ValueError("path_batch needs at least one path")
    if index.size and (index.min() < 0 or index.max() >= len(paths)):
        raise ValueError(f"path_index must lie in [0, {len(paths)}), got {index.min()}..{index.max()}")
    if not window > 0.0:
        raise ValueError(f"path_batch window must be > 0, got {window}")
    n_seg = np.array([p.n_segments for p in paths], dtype=np.int64)
    s_max = max(int(segments), int(n_seg.max()))
    half = np.array([int(math.ceil(window / float(np.min(np.diff(p.s))))) + 1 for p in paths], dtype=np.int64)
    local = 2 * half + 1 < n_seg
    span = np.where(local, 2 * half + 1, n_seg)
    used = np.unique(index)
    w = max(int(width), int(span[used].max()) if used.size else 1)
    row = w + s_max + w

    table = np.zeros((7, len(paths), row))
    vertex_s = np.zeros((len(paths), s_max + 1))
    for p, path in enumerate(paths):
        d = np.diff(path.xy, axis=0)
        values = np.stack([path.xy[:-1, 0], path.xy[:-1, 1], d[:, 0], d[:, 1], 1.0 / np.sum(d * d, axis=1),
                           np.diff(path.s), path.s[:-1]])
        j = np.arange(-w, s_max + w)
        j = j % path.n_segments if path.closed else np.clip(j, 0, path.n_segments - 1)
        table[:, p] = values[:, j]
        vertex_s[p, : path.n_segments + 1] = path.s
        vertex_s[p, path.n_segments + 1:] = path.s[-1]
    lengths = np.array([p.length for p in paths])
    stride = 2.0 ** math.ceil(math.log2(float(lengths.max()) + 1.0))
    # Keys from the arc lengths as the query dtype holds them, so comparisons match a per-path search.
    rounded = _f64(like(vertex_s, like_array))
    keys = rounded + like(np.arange(len(paths))[:, None] * stride, rounded)
    closed = np.array([p.closed for p in paths])
    flat = [like(table[r].reshape(-1), like_array) for r in range(7)]
    return PathBatch(  # type: ignore[misc]  # flat: the seven fields before keys
        *flat, keys=keys.reshape(-1), segments=s_max, width=w,
        seg_base=_int_like(index * row + w, like_array), key_base=_int_like(index * (s_max + 1), like_array),
        key_offset=like(index * stride, rounded), length=like(lengths[index], like_array),
        n_seg=_int_like(n_seg[index], like_array), half=_int_like(half[index], like_array),
        span=_int_like(span[index], like_array),
        local=_mask_like(local[index], like_array), closed=_mask_like(closed[index], like_array),
        all_closed=bool(closed[used].all()) if used.size else True, any_closed=bool(closed[used].any()),
    )


def _wrap_s(b: PathBatch, s: Array) -> Array:
    """Arc lengths wrapped into ``[0, L)`` on closed paths, clamped to ``[0, L]`` on open ones."""
    xp = namespace(s)
    if b.all_closed:
        return s % b.length
    clamped = clip(s, 0.0, b.length)
    return xp.where(b.closed, s % b.length, clamped) if b.any_closed else clamped


def _wrap_segment(b: PathBatch, j: Array) -> Array:
    """Segment numbers ``j`` (any integers) wrapped round closed paths, clamped on open ones."""
    xp = namespace(j)
    if b.all_closed:
        return j % b.n_seg
    clamped = clip(j, 0, b.n_seg - 1)
    return xp.where(b.closed, j % b.n_seg, clamped) if b.any_closed else clamped


def _segment_of(b: PathBatch, s: Array) -> Array:
    """Index of the segment holding (wrapped) arc length ``s`` on each vehicle's path."""
    found = _searchsorted_right(b.keys, _f64(s) + b.key_offset) - 1 - b.key_base
    return clip(found, 0, b.n_seg - 1)


def _searchsorted_right(seq: Array, values: Array) -> Array:
    if isinstance(seq, torch.Tensor):
        return torch.searchsorted(seq, values.contiguous(), right=True)
    return np.searchsorted(seq, values, side="right")


def _nearest(b: PathBatch, px: Array, py: Array, start: Array, span: Array, base: Array,
             width: int) -> tuple[Array, Array]:
    """Offset ``k`` and parameter ``t`` of the nearest of the ``width`` consecutive segments from
    ``start`` (of which the first ``span`` count) to each point; flat index ``base + start + k``."""
    xp = namespace(px)
    o = _arange(width, px)
    idx = (base + start)[:, None] + o[None, :]
    ax, ay, dx, dy, inv = (_gather(a, idx) for a in (b.ax, b.ay, b.dx, b.dy, b.inv_len2))
    ux, uy = px[:, None] - ax, py[:, None] - ay
    t = xp.clip((ux * dx + uy * dy) * inv, 0.0, 1.0)
    ex, ey = ux - t * dx, uy - t * dy
    d2 = xp.where(o[None, :] < span[:, None], ex * ex + ey * ey, xp.inf)
    k = xp.argmin(d2, 1)
    return k, _take(t, k[:, None])[:, 0]


def closest_on_paths(b: PathBatch, xy: Array, s_hint: Array | None = None) -> PathProjection:
    """Each vehicle's projection onto its own path, as ``ReferencePath.closest`` would give it.

    With ``s_hint (m,)`` the search covers the segments within the batch's window of arc length
    around it (a fixed number of batched operations); without, the whole path (in pieces that
    bound the memory: for a first call, not for a control loop).
    """
    xp = namespace(xy)
    px, py = xy[:, 0], xy[:, 1]
    if s_hint is None:
        rows = max(1, _search_elements(px) // b.segments)
        seg, t = [], []
        for lo in range(0, max(px.shape[0], 1), rows):
            sl = slice(lo, lo + rows)
            k, tk = _nearest(b, px[sl], py[sl], xp.zeros_like(b.n_seg[sl]), b.n_seg[sl], b.seg_base[sl], b.segments)
            seg.append(k)
            t.append(tk)
        seg, t = xp.concatenate(seg), xp.concatenate(t)
    else:
        centre = _segment_of(b, _wrap_s(b, like(s_hint, px)))
        start = xp.where(b.local, centre - b.half, xp.zeros_like(centre))
        if b.all_closed:
            start = start % b.n_seg   # in [0, S): the padded rows hold the W segments after it
        k, t = _nearest(b, px, py, start, b.span, b.seg_base, b.width)
        seg = _wrap_segment(b, start + k)
    flat = b.seg_base + seg
    qx = b.ax[flat] + t * b.dx[flat]
    qy = b.ay[flat] + t * b.dy[flat]
    s = b.seg_s[flat] + t * b.seg_len[flat]
    if b.all_closed:
        s = s % b.length
    elif b.any_closed:
        s = xp.where(b.closed, s % b.length, s)
    return PathProjection(s, xp.sqrt((px - qx) ** 2 + (py - qy) ** 2), seg)


def point_on_paths(b: PathBatch, s: Array) -> tuple[Array, Array]:
    """``(x, y)`` at arc length ``s (m,)`` on each vehicle's path (wrapped or clamped, as
    ``ReferencePath.at_arclength``)."""
    s = _wrap_s(b, s)
    flat = b.seg_base + _segment_of(b, s)
    t = clip((s - b.seg_s[flat]) / b.seg_len[flat], 0.0, 1.0)
    return b.ax[flat] + t * b.dx[flat], b.ay[flat] + t * b.dy[flat]


def pursuit_on_paths(b: PathBatch, xy: Array, yaw: Array, speed: Array, *, s_hint: Array,
                     config: PurePursuitConfig = PurePursuitConfig()) -> PurePursuitCommand:
    """``control.pure_pursuit`` for every vehicle of the batch on its own path, in one batched pass.

    ``s_hint (m,)``: the previous projection (``closest_on_paths(b, xy).s`` at the start). The
    search window is the batch's (``path_batch(window=config.search_window)``).
    """
    xp = namespace(xy)
    near = closest_on_paths(b, xy, s_hint)
    lookahead = xp.clip(config.lookahead_time * xp.abs(speed), config.lookahead_min, None) + xp.zeros_like(near.s)
    tx, ty = point_on_paths(b, near.s + lookahead)
    dx, dy = tx - xy[:, 0], ty - xy[:, 1]
    alpha = xp.atan2(dy, dx) - yaw
    steer = xp.atan2(2.0 * config.wheelbase * xp.sin(alpha), xp.sqrt(dx * dx + dy * dy))
    return PurePursuitCommand(xp.clip(steer, -config.steer_max, config.steer_max), near.s, near.distance)


class PathFollower:
    """Pure pursuit for ``n`` vehicles, vehicle ``i`` following ``paths[path_index[i]]``.

    Call it once per control step with the vehicles' poses; it keeps each vehicle's arc-length
    hint between calls (the first call projects onto the whole path). All paths are served by one
    batched ``pursuit_on_paths`` call (``path_batch`` built once per array kind, dtype and device).
    """

    def __init__(self, paths: Sequence[ReferencePath], path_index: Sequence[int] | np.ndarray, *,
                 config: PurePursuitConfig = PurePursuitConfig()) -> None:
        index = np.asarray(path_index, dtype=np.int64).reshape(-1)
        if len(paths) == 0 and index.size:
            raise ValueError("PathFollower needs at least one path")
        if index.size and (index.min() < 0 or index.max() >= len(paths)):
            raise ValueError(f"PathFollower.path_index must lie in [0, {len(paths)}), got {index.min()}..{index.max()}")
        self.paths = list(paths)
        self.path_index = index
        self.config = config
        self._batches: dict[tuple[str, str, str], PathBatch] = {}
        self._s: Array | None = None
        self.cross_track: Array | None = None

    def __len__(self) -> int:
        return self.path_index.size

    def batch(self, like_array: Array) -> PathBatch:
        """The ``PathBatch`` in ``like_array``'s kind, dtype and device (built once)."""
        kind = "torch" if isinstance(like_array, torch.Tensor) else "numpy"
        key = (kind, str(like_array.dtype), str(getattr(like_array, "device", "cpu")))
        if key not in self._batches:
            self._batches[key] = path_batch(self.paths, self.path_index, like_array=like_array,
                                            window=self.config.search_window)
        return self._batches[key]

    def __call__(self, xy: Array, yaw: Array, speed: Array) -> Array:
        """Steering ``(n,)`` for vehicles at ``xy (n, 2)`` with ``yaw`` and ``speed (n,)``."""
        xp = namespace(xy)
        if xy.shape != (len(self), 2):
            raise ValueError(f"PathFollower expects xy of shape ({len(self)}, 2), got {tuple(xy.shape)}")
        if not len(self):
            self._s = self.cross_track = xp.zeros_like(yaw)
            return xp.zeros_like(yaw)
        b = self.batch(xy)
        hint = closest_on_paths(b, xy).s if self._s is None else self._s
        cmd = pursuit_on_paths(b, xy, yaw, speed, s_hint=hint, config=self.config)
        self._s = cmd.s
        self.cross_track = cmd.cross_track
        return cmd.steer
