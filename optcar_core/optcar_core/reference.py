"""Reference paths: the paper's figure-8 and other polylines, closest points, tangent-frame errors.

Names used below:

- ``A``, ``w``: figure-8 amplitude and width factor (appendix B of the paper). The curve is
  ``x(θ) = A cosθ / (1 + sin²θ)``, ``y(θ) = w A sinθ cosθ / (1 + sin²θ)``, a closed curve of
  period 2π in ``θ``, centred at the odom-frame origin and unrotated. Its horizontal span is
  ``2A`` (``x`` runs over ``[-A, A]``) and it crosses itself at the origin (``θ = ±π/2``).
- ``θ = 0`` is the point ``(A, 0)``, where the vehicle starts at rest; the curve is traversed
  in the direction of increasing ``θ``, so the start heading is ``+π/2`` (there
  ``dx/dθ = 0`` and ``dy/dθ = wA``).
- ``s``: arc length along a path's polyline, from its first vertex; ``L`` the total length.
  A closed path wraps ``s`` into ``[0, L)``; an open one clamps it to ``[0, L]``.
- ``ψ``: heading, the tangent direction ``atan2(dy, dx)``; ``κ = dψ/ds``: signed curvature,
  positive when the path turns left (counter-clockwise).
- ``e_long``, ``e_lat``, ``e_ψ``: a pose error in the reference's tangent frame (see
  ``tangent_errors``): the vehicle's offset along the reference tangent, to the left of it,
  and its yaw minus the reference heading, wrapped to ``(-π, π]``.

A ``ReferencePath`` holds numpy arrays. Its queries (``closest``, ``at_arclength``, ``at_time``) also
accept torch tensors on any device; the path's arrays are then converted once per
(dtype, device) and cached, so a controller's hot loop makes no host copies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np
import torch

from .backend import Array, as_floating, is_torch, like, namespace
from .defaults import (  # re-exported: they live in defaults
    LOW_TRACTION_AMPLITUDE,
    ROAD_AMPLITUDE,
    figure8_amplitude,
    main as _defaults_main,
)

__all__ = [
    "ROAD_AMPLITUDE",
    "LOW_TRACTION_AMPLITUDE",
    "FIGURE8_WIDTH",
    "DEFAULT_SAMPLES",
    "Pose2D",
    "Figure8Point",
    "PathPoint",
    "Closest",
    "TangentErrors",
    "ReferencePath",
    "figure8_amplitude",
    "figure8_point",
    "start_pose",
    "tangent_errors",
    "wrap_angle",
]

FIGURE8_WIDTH = 1.5
DEFAULT_SAMPLES = 2000  # figure-8 road: ~2.6 cm segments, chord-to-curve gap below 0.1 mm


def _chunk_elements(ref: Array) -> int:
    """Query-by-segment elements per chunk of a closest-point search.

    Small chunks stay in CPU cache (numpy); torch pays a per-op overhead, and a GPU wants
    large launches. 2**22 float64 elements is 32 MiB per intermediate array.
    """
    if not is_torch(ref):
        return 1 << 16
    return 1 << 22 if ref.device.type != "cpu" else 1 << 18


class Pose2D(NamedTuple):
    x: float
    y: float
    yaw: float


class Figure8Point(NamedTuple):
    """The analytic figure-8 at parameter ``θ``."""

    x: Array
    y: Array
    heading: Array
    curvature: Array


class PathPoint(NamedTuple):
    """A point on a path at arc length ``s`` (wrapped or clamped)."""

    s: Array
    point: Array  # (..., 2)
    heading: Array


class Closest(NamedTuple):
    """The projection of query points onto a path's polyline."""

    s: Array  # arc length of the projection
    point: Array  # (..., 2) the projected point, anywhere on its segment
    distance: Array  # Euclidean distance from the query to ``point``
    heading: Array  # path heading at the projection (vertex headings interpolated)
    index: Array  # segment index: the projection lies between vertices index and index + 1


class TangentErrors(NamedTuple):
    e_long: Array
    e_lat: Array
    e_heading: Array


def wrap_angle(angle: Array) -> Array:
    """``angle`` wrapped to ``(-π, π]`` (same kind as the input)."""
    return math.pi - (math.pi - angle) % (2.0 * math.pi)


def figure8_point(
    theta: Array, *, amplitude: float = ROAD_AMPLITUDE, width: float = FIGURE8_WIDTH
) -> Figure8Point:
    """Position, heading and curvature of the analytic figure-8 at ``θ`` (numpy or torch).

    With ``S = sinθ``, ``C = cosθ`` and ``D = 1 + S²``, the derivatives are
    ``x' = -A S (3 - S²) / D²``, ``y' = w A (1 - 3S²) / D²``,
    ``x'' = A C (-3 + 12S² - S⁴) / D³``, ``y'' = w A S C (6S² - 10) / D³``, and
    ``κ = (x' y'' - y' x'') / (x'² + y'²)^(3/2)``; at ``θ = 0``, ``κ = 3 / (w² A)``.
    """
    xp = namespace(theta)
    if not is_torch(theta):
        theta = np.asarray(theta, dtype=np.float64)
    a, w = amplitude, width
    sn, cs = xp.sin(theta), xp.cos(theta)
    s2 = sn * sn
    d = 1.0 + s2
    x = a * cs / d
    y = w * a * sn * cs / d
    dx = -a * sn * (3.0 - s2) / d**2
    dy = w * a * (1.0 - 3.0 * s2) / d**2
    ddx = a * cs * (-3.0 + 12.0 * s2 - s2 * s2) / d**3
    ddy = w * a * sn * cs * (6.0 * s2 - 10.0) / d**3
    curvature = (dx * ddy - dy * ddx) / (dx * dx + dy * dy) ** 1.5
    return Figure8Point(x, y, xp.atan2(dy, dx), curvature)


def start_pose(*, amplitude: float = ROAD_AMPLITUDE, width: float = FIGURE8_WIDTH) -> Pose2D:
    """The figure-8 start: at rest on the curve at ``θ = 0``, i.e. ``(A, 0)`` heading ``+π/2``."""
    p = figure8_point(0.0, amplitude=amplitude, width=width)
    return Pose2D(float(p.x), float(p.y), float(p.heading))


def tangent_errors(xy: Array, yaw: Array, ref_xy: Array, ref_yaw: Array) -> TangentErrors:
    """The vehicle pose ``(xy, yaw)`` relative to the reference pose ``(ref_xy, ref_yaw)``.

    The offset ``xy - ref_xy`` is expressed in the reference's tangent frame: ``e_long`` along
    the reference heading (positive ahead of the reference point), ``e_lat`` along its left
    normal (positive when the vehicle is to the left of the path). ``e_heading = yaw - ref_yaw``
    wrapped to ``(-π, π]`` (positive when the vehicle points counter-clockwise of the path).
    ``xy`` and ``ref_xy`` are ``(..., 2)``; all inputs broadcast.
    """
    xp = namespace(xy, yaw, ref_xy, ref_yaw)
    xy, yaw, ref_xy, ref_yaw = (as_floating(v) for v in (xy, yaw, ref_xy, ref_yaw))
    if xp is not np:
        ref = next(v for v in (xy, yaw, ref_xy, ref_yaw) if is_torch(v))
        xy, yaw, ref_xy, ref_yaw = (like(v, ref) for v in (xy, yaw, ref_xy, ref_yaw))
    ddx = xy[..., 0] - ref_xy[..., 0]
    ddy = xy[..., 1] - ref_xy[..., 1]
    c, s = xp.cos(ref_yaw), xp.sin(ref_yaw)
    return TangentErrors(c * ddx + s * ddy, -s * ddx + c * ddy, wrap_angle(yaw - ref_yaw))


class _Arrays(NamedTuple):
    """A path's arrays in one array kind / dtype / device, laid out for the queries."""

    ax: Array  # segment start x, (n_seg,)
    ay: Array
    dx: Array  # segment vector, (n_seg,)
    dy: Array
    inv_len2: Array  # 1 / |segment|², (n_seg,)
    seg_len: Array
    s: Array  # vertex arc lengths, (n,)
    heading: Array  # vertex headings, (n,)
    dheading: Array  # wrapped heading change over each segment, (n_seg,)
    speed: Array  # vertex speeds, (n,) (zeros for a path without speeds)



def _searchsorted_right(seq: Array, values: Array) -> Array:
    if is_torch(seq):
        return torch.searchsorted(seq, values.contiguous(), right=True)
    return np.searchsorted(seq, values, side="right")


def _arange(n: int, ref: Array) -> Array:
    if is_torch(ref):
        return torch.arange(n, device=ref.device)
    return np.arange(n)


def _central_gradient(values: np.ndarray, s: np.ndarray, closed: bool, *, angle: bool = False) -> np.ndarray:
    """d(values)/ds at the vertices; periodic for a closed path (last vertex repeats the first).

    With ``angle`` the values are headings, unwrapped first (after padding, so the seam of a
    closed path is unwrapped too).
    """
    if not closed:
        return np.gradient(np.unwrap(values) if angle else values, s, axis=0)
    length = s[-1]
    core, sc = values[:-1], s[:-1]
    padded = np.concatenate([core[-1:], core, core[:1]])
    if angle:
        padded = np.unwrap(padded)
    sp = np.concatenate([[sc[-1] - length], sc, [length]])
    g = np.gradient(padded, sp, axis=0)[1:-1]
    return np.concatenate([g, g[:1]])


@dataclass(frozen=True, eq=False)
class ReferencePath:
    """A polyline reference with per-vertex arc length, heading and curvature.

    ``xy`` is ``(n, 2)``; for a closed path its last vertex repeats the first, so segment ``i``
    always runs from vertex ``i`` to ``i + 1`` and ``s[-1]`` is the total length ``L``.
    Headings come from the analytic tangent where the constructor knows it (figure-8, circle,
    straight), else from finite differences. ``speed`` is an optional reference speed per vertex
    (m/s, ``(n,)``; None: the cost's own ``v_ref`` everywhere), interpolated linearly in ``s``.
    """

    xy: np.ndarray
    s: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    closed: bool
    speed: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        xy = np.asarray(self.xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 2:
            raise ValueError(f"ReferencePath.xy must have shape (n >= 2, 2), got {xy.shape}")
        n = xy.shape[0]
        arrays = {"xy": xy}
        for name in ("s", "heading", "curvature"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (n,):
                raise ValueError(f"ReferencePath.{name} must have shape ({n},), got {v.shape}")
            arrays[name] = v
        if self.speed is not None:
            v = np.asarray(self.speed, dtype=np.float64)
            if v.shape != (n,):
                raise ValueError(f"ReferencePath.speed must have shape ({n},), got {v.shape}")
            if not np.all(np.isfinite(v)) or np.any(v < 0.0):
                raise ValueError("ReferencePath.speed must hold finite speeds >= 0")
            if self.closed and v[0] != v[-1]:
                raise ValueError("ReferencePath.speed of a closed path must end with a repeat of its first vertex's")
            arrays["speed"] = v
        if not np.all(np.diff(arrays["s"]) > 0.0):
            raise ValueError("ReferencePath.s must be strictly increasing (no zero-length segments)")
        if self.closed and not np.allclose(xy[0], xy[-1], rtol=0.0, atol=1e-9):
            raise ValueError("ReferencePath.xy of a closed path must end with a repeat of its first vertex")
        for name, v in arrays.items():
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        object.__setattr__(self, "closed", bool(self.closed))
        # host floats, so that a compiled (traced) query never reads the numpy arrays back as tensors
        object.__setattr__(self, "_length", float(arrays["s"][-1]))
        object.__setattr__(self, "_min_segment", float(np.min(np.diff(arrays["s"]))))

    # ---------------------------------------------------------------- constructors

    @classmethod
    def figure8(
        cls,
        amplitude: float = ROAD_AMPLITUDE,
        width: float = FIGURE8_WIDTH,
        samples: int = DEFAULT_SAMPLES,
        *,
        theta_start: float = 0.0,
    ) -> ReferencePath:
        """The paper's figure-8, ``samples`` vertices uniform in ``θ``; ``s = 0`` at ``θ_start``."""
        if not amplitude > 0.0:
            raise ValueError(f"figure8 amplitude must be > 0, got {amplitude}")
        if not width > 0.0:
            raise ValueError(f"figure8 width must be > 0, got {width}")
        if samples < 8:
            raise ValueError(f"figure8 samples must be >= 8, got {samples}")
        theta = theta_start + 2.0 * math.pi * np.arange(samples) / samples
        p = figure8_point(theta, amplitude=amplitude, width=width)
        xy = np.stack([p.x, p.y], -1)
        return cls._closed_from_vertices(xy, p.heading, p.curvature)

    @classmethod
    def circle(
        cls,
        radius: float,
        *,
        center: tuple[float, float] = (0.0, 0.0),
        samples: int = DEFAULT_SAMPLES,
        ccw: bool = True,
    ) -> ReferencePath:
        """A closed circle starting at ``center + (radius, 0)``, counter-clockwise by default."""
        if not radius > 0.0:
            raise ValueError(f"circle radius must be > 0, got {radius}")
        if samples < 3:
            raise ValueError(f"circle samples must be >= 3, got {samples}")
        sign = 1.0 if ccw else -1.0
        phi = sign * 2.0 * math.pi * np.arange(samples) / samples
        xy = np.stack([center[0] + radius * np.cos(phi), center[1] + radius * np.sin(phi)], -1)
        heading = wrap_angle(phi + sign * 0.5 * math.pi)
        curvature = np.full(samples, sign / radius)
        return cls._closed_from_vertices(xy, heading, curvature)

    @classmethod
    def straight(
        cls,
        length: float,
        *,
        start: tuple[float, float] = (0.0, 0.0),
        heading: float = 0.0,
        samples: int = 2,
    ) -> ReferencePath:
        """An open straight segment of ``length`` from ``start`` along ``heading``."""
        if not length > 0.0:
            raise ValueError(f"straight length must be > 0, got {length}")
        if samples < 2:
            raise ValueError(f"straight samples must be >= 2, got {samples}")
        s = np.linspace(0.0, length, samples)
        xy = np.stack([start[0] + s * math.cos(heading), start[1] + s * math.sin(heading)], -1)
        return cls(xy, s, np.full(samples, wrap_angle(float(heading))), np.zeros(samples), False)

    @classmethod
    def from_points(
        cls, xy: Array, *, closed: bool = False, headings: Array | None = None, speed: Array | None = None
    ) -> ReferencePath:
        """A path through the points ``xy`` ``(n, 2)``.

        Consecutive duplicate points are dropped (a recorded path repeats its pose while the
        vehicle stands still). For ``closed=True`` the closing segment back to the first point is
        added (a trailing repeat of the first point is accepted). Headings are the given
        ``headings`` or else central finite differences of the positions over arc length;
        curvature is the finite-difference ``dψ/ds``. ``speed`` ``(n,)`` is a reference speed per
        point (m/s), kept with the points.
        """
        pts = np.asarray(xy.detach().cpu().numpy() if is_torch(xy) else xy, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValueError(f"from_points xy must have shape (n, 2), got {pts.shape}")
        given = None
        if headings is not None:
            given = np.asarray(
                headings.detach().cpu().numpy() if is_torch(headings) else headings, dtype=np.float64
            )
            if given.shape != (pts.shape[0],):
                raise ValueError(f"from_points headings must have shape ({pts.shape[0]},), got {given.shape}")
        speeds = None
        if speed is not None:
            speeds = np.asarray(speed.detach().cpu().numpy() if is_torch(speed) else speed, dtype=np.float64)
            if speeds.shape != (pts.shape[0],):
                raise ValueError(f"from_points speed must have shape ({pts.shape[0]},), got {speeds.shape}")
        keep = np.ones(pts.shape[0], dtype=bool)
        keep[1:] = np.any(np.abs(np.diff(pts, axis=0)) > 1e-9, axis=1)
        pts = pts[keep]
        given = None if given is None else given[keep]
        speeds = None if speeds is None else speeds[keep]
        if closed and pts.shape[0] > 1 and np.all(np.abs(pts[-1] - pts[0]) <= 1e-9):
            pts = pts[:-1]
            given = None if given is None else given[:-1]
            speeds = None if speeds is None else speeds[:-1]
        if pts.shape[0] < (3 if closed else 2):
            raise ValueError(
                f"from_points xy needs at least {3 if closed else 2} distinct points, got {pts.shape[0]}"
            )
        if closed:
            pts = np.concatenate([pts, pts[:1]])
            given = None if given is None else np.concatenate([given, given[:1]])
            speeds = None if speeds is None else np.concatenate([speeds, speeds[:1]])
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        if given is None:
            tangent = _central_gradient(pts, s, closed)
            heading = np.arctan2(tangent[:, 1], tangent[:, 0])
        else:
            heading = wrap_angle(given)
        curvature = _central_gradient(heading, s, closed, angle=True)
        return cls(pts, s, heading, curvature, closed, speeds)

    @classmethod
    def _closed_from_vertices(cls, xy: np.ndarray, heading: np.ndarray, curvature: np.ndarray) -> ReferencePath:
        xy = np.concatenate([xy, xy[:1]])
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        return cls(xy, s, np.append(heading, heading[0]), np.append(curvature, curvature[0]), True)

    def transformed(self, origin: Sequence[float] = (0.0, 0.0), yaw: float = 0.0) -> ReferencePath:
        """This path rotated by ``yaw`` (rad, counter-clockwise) about the frame's origin, then moved by
        ``origin`` (m): ``p' = origin + R(yaw) p``, headings ``+ yaw``; arc length, curvature and speed
        unchanged. Lays a figure-8 centred where the field's centre is in the localiser's frame."""
        ox, oy = (float(v) for v in origin)
        if not all(math.isfinite(v) for v in (ox, oy, float(yaw))):
            raise ValueError(f"ReferencePath.transformed origin and yaw must be finite, got {origin!r}, {yaw!r}")
        c, s = math.cos(yaw), math.sin(yaw)
        xy = np.stack([ox + c * self.xy[:, 0] - s * self.xy[:, 1], oy + s * self.xy[:, 0] + c * self.xy[:, 1]], -1)
        if self.closed:
            xy[-1] = xy[0]  # bit-exact repeat of the first vertex
        return ReferencePath(xy, self.s.copy(), wrap_angle(self.heading + yaw), self.curvature.copy(), self.closed,
                    None if self.speed is None else self.speed.copy())

    # ------------------------------------------------------------------- properties

    @property
    def length(self) -> float:
        return self._length  # type: ignore[attr-defined]  # set in __post_init__ (frozen: object.__setattr__)

    @property
    def n_segments(self) -> int:
        return self.xy.shape[0] - 1

    def start_pose(self) -> Pose2D:
        """The pose at ``s = 0``."""
        return Pose2D(float(self.xy[0, 0]), float(self.xy[0, 1]), float(self.heading[0]))

    def _arrays(self, ref: Array) -> _Arrays:
        key = (str(ref.dtype), str(ref.device)) if is_torch(ref) else ("numpy", str(ref.dtype))
        cached = self._cache.get(key)
        if cached is None:
            d = np.diff(self.xy, axis=0)
            seg_len = np.diff(self.s)
            host = (
                self.xy[:-1, 0], self.xy[:-1, 1], d[:, 0], d[:, 1], 1.0 / np.sum(d * d, axis=1),
                seg_len, self.s, self.heading, wrap_angle(np.diff(self.heading)),
                np.zeros_like(self.s) if self.speed is None else self.speed,
            )
            cached = _Arrays(*(like(np.array(v), ref) for v in host))
            self._cache[key] = cached
        return cached

    # ---------------------------------------------------------------------- queries

    def _wrap_s(self, s: Array) -> Array:
        length = self.length
        if self.closed:
            return s % length
        xp = namespace(s)
        return xp.clip(s, 0.0, length)

    def at_arclength(self, s: Array) -> PathPoint:
        """The point and heading at arc length ``s`` (any shape), linear along segments.

        Headings are interpolated between vertex headings through the shorter angle. A closed
        path wraps ``s``; an open one clamps it to ``[0, L]``.
        """
        s = as_floating(s)
        xp = namespace(s)
        arr = self._arrays(s)
        s = self._wrap_s(s)
        flat = s.reshape(-1)
        i = xp.clip(_searchsorted_right(arr.s, flat) - 1, 0, self.n_segments - 1)
        t = xp.clip((flat - arr.s[i]) / arr.seg_len[i], 0.0, 1.0)
        point = xp.stack([arr.ax[i] + t * arr.dx[i], arr.ay[i] + t * arr.dy[i]], -1)
        heading = wrap_angle(arr.heading[i] + t * arr.dheading[i])
        return PathPoint(s, point.reshape(tuple(s.shape) + (2,)), heading.reshape(s.shape))

    def speed_at(self, s: Array) -> Array | None:
        """The reference speed at arc length ``s`` (any shape; wrapped or clamped as in
        ``at_arclength``), linear between vertices; None for a path without speeds."""
        if self.speed is None:
            return None
        s = as_floating(s)
        xp = namespace(s)
        arr = self._arrays(s)
        flat = self._wrap_s(s).reshape(-1)
        i = xp.clip(_searchsorted_right(arr.s, flat) - 1, 0, self.n_segments - 1)
        t = xp.clip((flat - arr.s[i]) / arr.seg_len[i], 0.0, 1.0)
        return (arr.speed[i] + t * (arr.speed[i + 1] - arr.speed[i])).reshape(s.shape)

    def at_time(self, t: Array, v_ref: Array, s0: Array = 0.0) -> PathPoint:
        """The point reached after time ``t`` at constant speed ``v_ref`` from arc length ``s0``."""
        xp = namespace(t, v_ref, s0)
        if xp is np:
            t = np.asarray(t, dtype=np.float64)
        else:
            ref = next(v for v in (t, v_ref, s0) if is_torch(v))
            ref = ref if ref.is_floating_point() else ref.double()
            t, v_ref, s0 = (like(v, ref) for v in (t, v_ref, s0))
        return self.at_arclength(s0 + v_ref * t)

    def closest(
        self,
        xy: Array,
        *,
        hint_s: Array | None = None,
        window: float | None = None,
    ) -> Closest:
        """Project query points ``xy`` ``(..., 2)`` onto the polyline (numpy or torch).

        Each query is projected onto every segment (clamped to the segment) and the nearest
        projection wins; queries are processed in chunks to bound memory, with no loop over
        points. With ``hint_s`` (broadcastable to ``xy.shape[:-1]``) and ``window`` (metres),
        only the segments within about ``window`` of arc length around ``hint_s`` are searched:
        cheaper, and it keeps a tracker on its own branch where the figure-8 crosses itself.
        """
        xy = as_floating(xy)
        if xy.shape[-1:] != (2,):
            raise ValueError(f"closest xy must have shape (..., 2), got {tuple(xy.shape)}")
        xp = namespace(xy)
        arr = self._arrays(xy)
        batch = tuple(xy.shape[:-1])
        px = xy[..., 0].reshape(-1)
        py = xy[..., 1].reshape(-1)
        n_query, n_seg = px.shape[0], self.n_segments

        candidates = None
        if (hint_s is None) != (window is None):
            raise ValueError("closest needs both hint_s and window for a local search, or neither")
        if hint_s is not None:
            assert window is not None  # checked just above: both or neither
            if not window > 0.0:
                raise ValueError(f"closest window must be > 0, got {window}")
            half = int(math.ceil(window / self._min_segment)) + 1  # type: ignore[attr-defined]  # see length
            if 2 * half + 1 < n_seg:
                hint = self._wrap_s(xp.broadcast_to(like(hint_s, px), batch).reshape(-1))
                centre = xp.clip(_searchsorted_right(arr.s, hint) - 1, 0, n_seg - 1)
                offsets = _arange(2 * half + 1, px) - half
                candidates = centre[:, None] + offsets[None, :]
                candidates = candidates % n_seg if self.closed else xp.clip(candidates, 0, n_seg - 1)

        width = n_seg if candidates is None else candidates.shape[1]
        rows = max(1, _chunk_elements(px) // width)
        best_idx, best_t = [], []
        for lo in range(0, max(n_query, 1), rows):
            cx, cy = px[lo:lo + rows, None], py[lo:lo + rows, None]
            if candidates is None:
                ax, ay, dx, dy, inv = arr.ax, arr.ay, arr.dx, arr.dy, arr.inv_len2
            else:
                c = candidates[lo:lo + rows]
                ax, ay, dx, dy, inv = arr.ax[c], arr.ay[c], arr.dx[c], arr.dy[c], arr.inv_len2[c]
            ux, uy = cx - ax, cy - ay
            t = xp.clip((ux * dx + uy * dy) * inv, 0.0, 1.0)
            ex, ey = ux - t * dx, uy - t * dy
            k = xp.argmin(ex * ex + ey * ey, 1)
            best_t.append(t[_arange(k.shape[0], k), k])
            best_idx.append(k if candidates is None else c[_arange(k.shape[0], k), k])
        i, t = xp.concat(best_idx), xp.concat(best_t)

        qx = arr.ax[i] + t * arr.dx[i]
        qy = arr.ay[i] + t * arr.dy[i]
        s = arr.s[i] + t * arr.seg_len[i]
        if self.closed:
            s = s % self.length
        return Closest(
            s=s.reshape(batch),
            point=xp.stack([qx, qy], -1).reshape(batch + (2,)),
            distance=xp.sqrt((px - qx) ** 2 + (py - qy) ** 2).reshape(batch),
            heading=wrap_angle(arr.heading[i] + t * arr.dheading[i]).reshape(batch),
            index=i.reshape(batch),
        )


def main(argv: list[str] | None = None) -> int:
    """``python -m optcar_core.reference amplitude TERRAIN``: kept for old callers; the entry is
    ``python -m optcar_core.defaults amplitude TERRAIN`` (``defaults.main``), where the rule lives."""
    return _defaults_main(argv, prog="optcar_core.reference")


if __name__ == "__main__":
    raise SystemExit(main())
