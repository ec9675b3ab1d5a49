"""Tests for optcar_core.reference: figure-8 geometry, arc length, closest points, tangent errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from numpy.testing import assert_allclose
from scipy.integrate import quad

from optcar_core.reference import (
    FIGURE8_WIDTH,
    LOW_TRACTION_AMPLITUDE,
    ROAD_AMPLITUDE,
    ReferencePath,
    figure8_point,
    start_pose,
    tangent_errors,
    wrap_angle,
)

A = ROAD_AMPLITUDE
W = FIGURE8_WIDTH
# Lemniscate constant: the w = 1 figure-8 is Bernoulli's lemniscate, whose length is 2·ϖ·A.
LEMNISCATE_CONSTANT = 2.6220575542921198


@pytest.fixture(scope="module")
def fig8() -> ReferencePath:
    return ReferencePath.figure8(samples=2000)


def _brute_closest(path: ReferencePath, q: np.ndarray) -> float:
    """Independent per-point reference: distance to every segment, explicit loop."""
    best = math.inf
    for a, b in zip(path.xy[:-1], path.xy[1:]):
        d = b - a
        t = min(max(float(np.dot(q - a, d) / np.dot(d, d)), 0.0), 1.0)
        best = min(best, float(np.linalg.norm(q - (a + t * d))))
    return best


# ----------------------------------------------------------------------------- wrap_angle


def test_wrap_angle_range_and_values():
    # 3π/2 -> -π/2; -π -> π (the interval is (-π, π]); 7 -> 7 - 2π = 0.716815; -7 -> -0.716815
    x = np.array([0.0, 1.5 * math.pi, -math.pi, math.pi, 7.0, -7.0, 4 * math.pi + 0.25])
    expected = np.array([0.0, -0.5 * math.pi, math.pi, math.pi, 7.0 - 2 * math.pi, 2 * math.pi - 7.0, 0.25])
    assert_allclose(wrap_angle(x), expected, atol=1e-12)
    assert_allclose(wrap_angle(torch.as_tensor(x)).numpy(), expected, atol=1e-12)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)


# ------------------------------------------------------------------------- analytic figure-8


def test_figure8_key_points():
    # θ = 0: x = A·1/(1+0) = A, y = 0. θ = ±π/2: cos = 0 so x = y = 0 (the crossing).
    # θ = π: x = -A, y = 0.
    p = figure8_point(np.array([0.0, 0.5 * math.pi, -0.5 * math.pi, math.pi]))
    assert_allclose(p.x, [A, 0.0, 0.0, -A], atol=1e-12)
    assert_allclose(p.y, [0.0, 0.0, 0.0, 0.0], atol=1e-12)
    # θ = 0: dx/dθ = -A·sin·(3 - sin²)/D² = 0, dy/dθ = wA·(1 - 3 sin²)/D² = wA > 0, so ψ = +π/2.
    # θ = π: same derivatives (sin = 0), ψ = +π/2 again: the left lobe is run clockwise.
    # θ = π/2: dx = -A·2/4 = -A/2, dy = wA·(-2)/4 = -wA/2, so ψ = atan2(-w, -1) = -π + atan(1.5).
    # θ = -π/2: dx = +A/2, dy = -wA/2, so ψ = atan2(-w, 1) = -atan(1.5).
    assert_allclose(
        p.heading,
        [0.5 * math.pi, -math.pi + math.atan(W), -math.atan(W), 0.5 * math.pi],
        atol=1e-12,
    )
    # θ = 0: x'' = A·(-3), y'' = 0, κ = (x'y'' - y'x'')/|r'|³ = 3wA²/(wA)³ = 3/(w²A) = 0.160643;
    # θ = π: x'' = +3A, so κ = -3/(w²A) (right turn on the left lobe).
    k0 = 3.0 / (W * W * A)
    assert_allclose(p.curvature[[0, 3]], [k0, -k0], rtol=1e-12)
    assert k0 == pytest.approx(0.160643, abs=1e-6)


def test_figure8_derivatives_match_finite_differences():
    # The closed-form heading and curvature against central differences of x(θ), y(θ).
    theta = np.linspace(-math.pi, math.pi, 37)[:-1] + 0.01
    h = 1e-5
    f = lambda th: figure8_point(th, amplitude=A, width=W)  # noqa: E731
    pm, p0, pp = f(theta - h), f(theta), f(theta + h)
    dx, dy = (pp.x - pm.x) / (2 * h), (pp.y - pm.y) / (2 * h)
    assert_allclose(wrap_angle(p0.heading - np.arctan2(dy, dx)), 0.0, atol=1e-8)
    speed = np.hypot(dx, dy)
    kappa_fd = wrap_angle(pp.heading - pm.heading) / (2 * h) / speed
    assert_allclose(p0.curvature, kappa_fd, rtol=1e-5, atol=1e-7)


def test_figure8_torch_matches_numpy():
    theta = np.linspace(-3, 3, 11)
    a = figure8_point(theta)
    b = figure8_point(torch.as_tensor(theta))
    for u, v in zip(a, b):
        assert isinstance(v, torch.Tensor)
        assert_allclose(v.numpy(), u, rtol=1e-12, atol=1e-12)


def test_start_pose():
    # At rest on the curve at θ = 0: (A, 0) heading +π/2.
    assert start_pose() == pytest.approx((8.3, 0.0, 0.5 * math.pi))
    assert start_pose(amplitude=LOW_TRACTION_AMPLITUDE) == pytest.approx((15.0, 0.0, 0.5 * math.pi))
    assert ReferencePath.figure8(samples=400).start_pose() == pytest.approx(start_pose())


# -------------------------------------------------------------------------- figure-8 polyline


def test_figure8_spans(fig8):
    # x runs over [-A, A]: span 2A = 16.6 m for the road preset ("approximately 17 m"), and
    # 30 m for A = 15. With an even sample count the vertices at θ = 0 and θ = π exist.
    assert np.ptp(fig8.xy[:, 0]) == pytest.approx(16.6, abs=1e-12)
    assert np.ptp(ReferencePath.figure8(LOW_TRACTION_AMPLITUDE, samples=400).xy[:, 0]) == pytest.approx(30.0, abs=1e-12)
    # y is extreme where dy/dθ = 0: sin²θ = 1/3, cos²θ = 2/3, so
    # y = wA·(√2/3)/(4/3) = wA/(2√2); span wA/√2 = 1.5·8.3/1.41421 = 8.80348 m.
    # Vertices sit within half a θ-step (π/2000) of the extreme: error ~ |y''|·(π/2000)²/2 < 1e-4.
    assert np.ptp(fig8.xy[:, 1]) == pytest.approx(W * A / math.sqrt(2.0), abs=1e-4)


def test_figure8_record_layout(fig8):
    assert fig8.closed
    assert fig8.xy.shape == (2001, 2) and fig8.n_segments == 2000
    assert_allclose(fig8.xy[-1], fig8.xy[0], atol=0)
    assert fig8.s[0] == 0.0 and fig8.s[-1] == fig8.length
    assert np.all(np.diff(fig8.s) > 0)
    # s = 0 is θ = 0; by symmetry the crossing θ = π/2 is a quarter of the way round (vertex 500).
    assert_allclose(fig8.xy[500], [0.0, 0.0], atol=1e-12)
    assert fig8.s[500] == pytest.approx(fig8.length / 4, rel=1e-9)
    with pytest.raises(ValueError, match="amplitude"):
        ReferencePath.figure8(amplitude=0.0)
    with pytest.raises(ValueError, match="samples"):
        ReferencePath.figure8(samples=4)


def test_figure8_length_converges():
    # w = 1 is Bernoulli's lemniscate with half-width A: length 2ϖA = 5.244115·8.3 = 43.5262 m.
    lemniscate = ReferencePath.figure8(width=1.0, samples=8000).length
    assert lemniscate == pytest.approx(2 * LEMNISCATE_CONSTANT * A, rel=1e-6)

    # w = 1.5: ∫ |r'(θ)| dθ against the polyline. Chords undershoot by O(h²), so quadrupling the
    # sample count should divide the gap by about 16.
    def speed(th: float) -> float:
        s = math.sin(th)
        d = 1 + s * s
        return math.hypot(-A * s * (3 - s * s) / d**2, W * A * (1 - 3 * s * s) / d**2)

    exact = quad(speed, -math.pi, math.pi, epsabs=1e-12, epsrel=1e-12, limit=200)[0]
    gaps = np.array([exact - ReferencePath.figure8(samples=n).length for n in (250, 1000, 4000)])
    assert np.all(gaps > 0)
    assert_allclose(gaps[:-1] / gaps[1:], 16.0, rtol=0.1)
    assert gaps[-1] < 1e-4


# ------------------------------------------------------------------------------ constructors


def test_circle_and_straight_records():
    c = ReferencePath.circle(2.0, samples=8)
    # Vertex k at angle 2πk/8, heading angle + π/2, curvature 1/R = 0.5; length 8 chords of
    # 2R·sin(π/8) = 1.530734 -> 12.245870.
    assert_allclose(c.xy[2], [0.0, 2.0], atol=1e-12)
    assert_allclose(c.heading[2], math.pi, atol=1e-12)
    assert_allclose(c.curvature, 0.5)
    assert c.length == pytest.approx(8 * 2 * 2.0 * math.sin(math.pi / 8), rel=1e-12)
    cw = ReferencePath.circle(2.0, samples=8, ccw=False)
    assert_allclose(cw.xy[2], [0.0, -2.0], atol=1e-12)
    assert_allclose(cw.heading[0], -0.5 * math.pi, atol=1e-12)
    assert_allclose(cw.curvature, -0.5)

    s = ReferencePath.straight(10.0, start=(1.0, 2.0), heading=0.5 * math.pi, samples=3)
    assert not s.closed
    assert_allclose(s.xy, [[1, 2], [1, 7], [1, 12]], atol=1e-12)
    assert_allclose(s.s, [0, 5, 10])


def test_from_points_finite_differences():
    r, n = 3.0, 400
    phi = 2 * math.pi * np.arange(n) / n
    pts = np.stack([r * np.cos(phi), r * np.sin(phi)], -1)
    p = ReferencePath.from_points(pts, closed=True)
    assert p.closed and p.xy.shape == (n + 1, 2)
    # Central differences of a circle give the tangent exactly (symmetric neighbours);
    # dψ/ds = (2π/n)/(2R sin(π/n)) = 1/R to O((π/n)²) ≈ 1e-5 relative.
    assert_allclose(wrap_angle(p.heading[:-1] - (phi + 0.5 * math.pi)), 0.0, atol=1e-10)
    assert_allclose(p.curvature, 1.0 / r, rtol=1e-4)
    # A trailing repeat of the first point and stationary duplicates change nothing.
    dup = np.concatenate([pts[:1], pts[:50], pts[49:], pts[:1]])
    q = ReferencePath.from_points(dup, closed=True)
    assert_allclose(q.xy, p.xy)
    assert_allclose(q.heading, p.heading)

    line = ReferencePath.from_points([[0, 0], [1, 1], [2, 2], [4, 4]])
    assert not line.closed
    assert_allclose(line.heading, math.pi / 4, atol=1e-12)
    assert_allclose(line.curvature, 0.0, atol=1e-12)
    assert_allclose(line.s, [0, math.sqrt(2), 2 * math.sqrt(2), 4 * math.sqrt(2)])

    given = ReferencePath.from_points([[0, 0], [1, 0]], headings=[3.0, -3.0])
    assert_allclose(given.heading, [3.0, -3.0])

    with pytest.raises(ValueError, match="shape"):
        ReferencePath.from_points(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="distinct"):
        ReferencePath.from_points([[1, 1], [1, 1], [1, 1]])
    with pytest.raises(ValueError, match="headings"):
        ReferencePath.from_points([[0, 0], [1, 0]], headings=[0.0])


def test_path_validation():
    with pytest.raises(ValueError, match="ReferencePath.s"):
        ReferencePath(np.zeros((3, 2)), np.array([0.0, 0.0, 1.0]), np.zeros(3), np.zeros(3), False)
    with pytest.raises(ValueError, match="closed"):
        ReferencePath(np.array([[0, 0], [1, 0], [1, 1.0]]), np.array([0, 1, 2.0]), np.zeros(3), np.zeros(3), True)
    with pytest.raises(ValueError, match="ReferencePath.heading"):
        ReferencePath(np.array([[0, 0], [1, 0.0]]), np.array([0, 1.0]), np.zeros(3), np.zeros(2), False)


# ------------------------------------------------------------------------------ arc length


def test_at_arclength_straight_and_clamping():
    p = ReferencePath.straight(10.0, samples=3)
    r = p.at_arclength(np.array([2.5, 7.5, -1.0, 20.0]))
    # Open paths clamp s to [0, L]: -1 -> 0 at the start, 20 -> 10 at the end.
    assert_allclose(r.s, [2.5, 7.5, 0.0, 10.0])
    assert_allclose(r.point, [[2.5, 0], [7.5, 0], [0, 0], [10, 0]], atol=1e-12)
    assert_allclose(r.heading, 0.0)
    scalar = p.at_arclength(4.0)
    assert scalar.point.shape == (2,) and scalar.s.shape == ()


def test_at_arclength_heading_takes_shorter_way():
    # Headings 3.0 and -3.0 are 2π - 6 = 0.283185 apart through ±π; halfway is 3 + 0.141593 = π,
    # not the naive mean 0.
    p = ReferencePath.from_points([[0, 0], [2, 0]], headings=[3.0, -3.0])
    h = p.at_arclength(1.0).heading
    assert abs(wrap_angle(h - math.pi)) < 1e-12


def test_at_arclength_closed_wraps(fig8):
    L = fig8.length
    r = fig8.at_arclength(np.array([0.0, L, 2 * L + 0.25 * L, -0.75 * L]))
    # L and 2L wrap to the start; 2.25L and -0.75L both land on L/4, the crossing at the origin.
    assert_allclose(r.s, [0.0, 0.0, 0.25 * L, 0.25 * L], atol=1e-9)
    assert_allclose(r.point[:2], [[A, 0.0], [A, 0.0]], atol=1e-9)
    assert_allclose(r.point[2:], 0.0, atol=1e-9)
    assert_allclose(r.heading[0], 0.5 * math.pi, atol=1e-12)
    # Between vertices the point lies on the chord: arc length is linear along each segment.
    mid = 0.5 * (fig8.s[10] + fig8.s[11])
    assert_allclose(fig8.at_arclength(mid).point, 0.5 * (fig8.xy[10] + fig8.xy[11]), atol=1e-12)


def test_at_time_advances_arc_length():
    c = ReferencePath.circle(2.0, samples=2000)
    L = c.length  # 2000 chords of 4 sin(π/2000): 4π·(1 - (π/2000)²/6) = 12.566365
    # t = 5 s at 3 m/s: s = 15 m, one lap plus 15 - L = 2.433635 m; on the circle that is the
    # angle 2.433635/2 = 1.216818 rad (the polyline is within 2·(1 - cos(π/2000)) = 2.5e-6 m).
    r = c.at_time(5.0, 3.0)
    assert float(r.s) == pytest.approx(15.0 - L, abs=1e-12)
    ang = (15.0 - L) / 2.0
    assert_allclose(r.point, [2 * math.cos(ang), 2 * math.sin(ang)], atol=1e-4)
    # With s0 and an array of times: s = (s0 + v t) mod L.
    t = np.array([0.0, 0.5, 1.0, 4.0])
    r = c.at_time(t, 3.0, s0=1.0)
    assert_allclose(r.s, (1.0 + 3.0 * t) % L, atol=1e-12)
    # Per-step speeds broadcast too.
    assert_allclose(c.at_time(t, np.array([1.0, 2.0, 3.0, 0.5])).s, [0.0, 1.0, 3.0, 2.0], atol=1e-12)


def test_at_time_figure8_start(fig8):
    r = fig8.at_time(0.0, 4.0)
    assert_allclose(r.point, [A, 0.0], atol=1e-12)
    assert_allclose(r.heading, 0.5 * math.pi, atol=1e-12)
    # 15 s at 2 m/s = 30 m < L = 52.10 m: no wrap, s = 30.
    assert float(fig8.at_time(15.0, 2.0).s) == pytest.approx(30.0)


def test_at_arclength_torch(fig8):
    s = np.linspace(-10, 80, 13)
    a = fig8.at_arclength(s)
    b = fig8.at_arclength(torch.as_tensor(s))
    for u, v in zip(a, b):
        assert isinstance(v, torch.Tensor)
        assert_allclose(v.numpy(), u, atol=1e-12)
    bt = fig8.at_time(torch.arange(4), 2.0)
    assert_allclose(bt.s.numpy(), [0, 2, 4, 6], atol=1e-12)


# --------------------------------------------------------------------------- closest point


def test_closest_straight_projects_between_vertices():
    p = ReferencePath.from_points([[0, 0], [5, 0], [10, 0]])
    q = np.array([[3.3, 2.0], [7.5, -1.0], [12.0, 1.0], [-3.0, 4.0]])
    c = p.closest(q)
    # (3.3, 2) -> foot (3.3, 0) on segment 0, distance 2; (7.5, -1) -> (7.5, 0) on segment 1
    # (a vertex snap would give 5 or 10); past the end (12, 1) -> (10, 0) at √(4 + 1) = 2.236068;
    # before the start (-3, 4) -> (0, 0) at 5.
    assert_allclose(c.point, [[3.3, 0], [7.5, 0], [10, 0], [0, 0]], atol=1e-12)
    assert_allclose(c.distance, [2.0, 1.0, math.sqrt(5.0), 5.0], atol=1e-12)
    assert_allclose(c.s, [3.3, 7.5, 10.0, 0.0], atol=1e-12)
    assert_allclose(c.heading, 0.0)
    assert list(c.index) == [0, 1, 1, 0]


def test_closest_circle_distance_is_radius_gap():
    R, n = 5.0, 1000
    p = ReferencePath.circle(R, samples=n)
    rng = np.random.default_rng(0)
    r = np.array([1.0, 3.0, 4.9, 5.1, 7.0, 12.0])
    phi = rng.uniform(0, 2 * math.pi, (4, r.size))
    q = np.stack([r * np.cos(phi), r * np.sin(phi)], -1)  # (4, 6, 2)
    c = p.closest(q)
    assert c.distance.shape == (4, 6) and c.point.shape == (4, 6, 2)
    # The chords sit between radii R cos(π/n) and R, so |distance - |r - R|| is at most the
    # sagitta R(1 - cos(π/n)) = 5·4.93e-6 = 2.47e-5 m.
    sagitta = R * (1 - math.cos(math.pi / n))
    assert_allclose(c.distance, np.abs(r - R) + 0 * phi, atol=sagitta * 1.0001)
    # Arc length of the foot ≈ Rφ: the chords are shorter than the arc by (π/n)²/6 = 1.6e-6
    # relative (< 5e-5 m over the lap), and off the circle the perpendicular foot on a chord
    # sits up to |r - R|·π/n along it from the ray at angle φ (e.g. 4·π/1000 = 0.0126 m for r = 1).
    ds = (c.s - R * phi + 0.5 * p.length) % p.length - 0.5 * p.length
    assert np.all(np.abs(ds) <= np.abs(r - R) * math.pi / n + 5e-5)
    # Heading = the foot's polar angle + π/2: vertex headings are the exact tangents, and linear
    # interpolation along a chord differs from the foot's polar angle by O((π/n)²) = 1e-5.
    foot_angle = np.arctan2(c.point[..., 1], c.point[..., 0])
    assert_allclose(wrap_angle(c.heading - foot_angle - 0.5 * math.pi), 0.0, atol=1e-5)
    # A query on the circle at a chord's mid-angle projects onto the chord's midpoint (not a
    # vertex): distance is the full sagitta.
    mid = 2 * math.pi * 10.5 / n
    c = p.closest(np.array([R * math.cos(mid), R * math.sin(mid)]))
    assert float(c.distance) == pytest.approx(sagitta, rel=1e-6)
    assert_allclose(c.point, 0.5 * (p.xy[10] + p.xy[11]), atol=1e-12)
    assert int(c.index) == 10


def test_closest_vectorised_matches_loop():
    p = ReferencePath.figure8(samples=500)
    rng = np.random.default_rng(1)
    q = rng.uniform(-10, 10, (600, 50, 2))
    c = p.closest(q)
    assert c.s.shape == c.distance.shape == c.heading.shape == c.index.shape == (600, 50)
    assert c.point.shape == (600, 50, 2)
    assert np.all((c.s >= 0) & (c.s < p.length))
    # Consistency of the record: distance is |q - point|, point is at_arclength(s).
    assert_allclose(c.distance, np.linalg.norm(q - c.point, axis=-1), atol=1e-12)
    assert_allclose(p.at_arclength(c.s).point, c.point, atol=1e-9)
    flat_q, flat_d = q.reshape(-1, 2), c.distance.reshape(-1)
    for k in rng.choice(flat_q.shape[0], 15, replace=False):
        assert flat_d[k] == pytest.approx(_brute_closest(p, flat_q[k]), abs=1e-12)


def test_closest_on_curve_is_not_snapped():
    # Points of the analytic curve half-way (in θ) between vertices of a coarse polyline
    # (segments h = 0.18 to 0.31 m, |κ| <= 0.40 /m): the chord-to-arc gap is at most
    # κ h²/8 <= 0.40·0.31²/8 = 4.9e-3 m, while the nearest vertex is about h/2 >= 0.088 m away.
    n = 250
    p = ReferencePath.figure8(samples=n)
    h = np.diff(p.s)
    bound = np.abs(p.curvature).max() * h.max() ** 2 / 8
    assert bound < 5e-3
    theta = 2 * math.pi * (np.arange(n) + 0.5) / n
    f = figure8_point(theta)
    q = np.stack([f.x, f.y], -1)
    d = p.closest(q).distance
    assert d.max() <= bound
    vertex = np.min(np.linalg.norm(q[:, None] - p.xy[None, :-1], axis=-1), axis=1)
    assert vertex.min() > 0.08


def test_closest_hint_window_picks_branch(fig8):
    L = fig8.length
    # At the origin both branches pass: θ = π/2 (s = L/4, ψ = -π + atan 1.5 = -2.158799) and
    # θ = 3π/2 (s = 3L/4, ψ = -atan 1.5 = -0.982794). The hint decides which one is meant.
    q = np.array([[0.0, 0.0], [0.0, 0.0]])
    c = fig8.closest(q, hint_s=np.array([0.25 * L - 1.0, 0.75 * L + 1.0]), window=3.0)
    assert_allclose(c.s, [0.25 * L, 0.75 * L], atol=1e-9)
    assert_allclose(c.heading, [-math.pi + math.atan(W), -math.atan(W)], atol=1e-9)
    assert_allclose(c.distance, 0.0, atol=1e-12)
    # Near the path with a good hint, the local search agrees with the global one; the window
    # also wraps across s = 0.
    rng = np.random.default_rng(2)
    s_true = rng.uniform(0, L, 200)
    pts = fig8.at_arclength(s_true)
    normal = np.stack([-np.sin(pts.heading), np.cos(pts.heading)], -1)
    q = pts.point + rng.uniform(-0.3, 0.3, (200, 1)) * normal
    ref = fig8.closest(q)
    # Away from the crossing the global answer is the nearby branch.
    far = np.min(np.abs(s_true[:, None] - np.array([0.25 * L, 0.75 * L])[None]), axis=1) > 1.0
    loc = fig8.closest(q, hint_s=s_true + rng.uniform(-0.5, 0.5, 200), window=2.0)
    assert_allclose(loc.distance[far], ref.distance[far], atol=1e-12)
    assert_allclose(loc.s[far], ref.s[far], atol=1e-9)
    # Scalar hints broadcast; a hint without a window is an error.
    one = fig8.closest(np.array([[A + 0.2, 0.1]]), hint_s=L - 0.1, window=1.0)
    assert float(one.distance[0]) == pytest.approx(float(fig8.closest(np.array([A + 0.2, 0.1])).distance))
    with pytest.raises(ValueError, match="hint_s and window"):
        fig8.closest(q, hint_s=0.0)
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        fig8.closest(np.zeros((3, 3)))


def test_closest_torch_matches_numpy(fig8):
    rng = np.random.default_rng(3)
    q = rng.uniform(-12, 12, (40, 7, 2))
    a = fig8.closest(q)
    b = fig8.closest(torch.as_tensor(q))
    for u, v in zip(a, b):
        assert isinstance(v, torch.Tensor)
        assert_allclose(v.numpy(), u, atol=1e-12)
    b32 = fig8.closest(torch.as_tensor(q, dtype=torch.float32))
    assert b32.distance.dtype == torch.float32
    assert_allclose(b32.distance.numpy(), a.distance, atol=1e-4)
    bh = fig8.closest(torch.as_tensor(q), hint_s=torch.as_tensor(a.s), window=2.0)
    assert_allclose(bh.distance.numpy(), a.distance, atol=1e-12)
    # The converted arrays are cached per dtype/device.
    assert fig8._arrays(torch.zeros(1, dtype=torch.float64)) is fig8._arrays(torch.zeros(2, dtype=torch.float64))


# -------------------------------------------------------------------------- tangent errors


def test_tangent_errors_examples():
    # Reference at the origin heading +x, vehicle at (0, 1): 1 m to the left -> e_lat = +1.
    e = tangent_errors(np.array([0.0, 1.0]), 0.0, np.array([0.0, 0.0]), 0.0)
    assert_allclose(e, [0.0, 1.0, 0.0], atol=1e-12)
    # Reference at (1, 1) heading +y: its left is -x. Vehicle at (0, 1): e_lat = +1;
    # at (1, 3): 2 m ahead, e_long = +2; at (2, 0): behind by 1 and right by 1.
    xy = np.array([[0.0, 1.0], [1.0, 3.0], [2.0, 0.0]])
    e = tangent_errors(xy, np.array([0.5 * math.pi, 0.0, 3.0]), np.array([1.0, 1.0]), 0.5 * math.pi)
    assert_allclose(e.e_long, [0.0, 2.0, -1.0], atol=1e-12)
    assert_allclose(e.e_lat, [1.0, 0.0, -1.0], atol=1e-12)
    # Heading error: 0 - π/2 = -π/2; 3 - π/2 = 1.429204.
    assert_allclose(e.e_heading, [0.0, -0.5 * math.pi, 3.0 - 0.5 * math.pi], atol=1e-12)
    # Wrapped: yaw 3.0 against ref -3.0 is 6 - 2π = -0.283185, not 6.
    assert float(tangent_errors([0, 0], 3.0, [0, 0], -3.0).e_heading) == pytest.approx(6 - 2 * math.pi)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-20, 20), st.floats(-20, 20), st.floats(-4, 4),  # vehicle pose
    st.floats(-20, 20), st.floats(-20, 20), st.floats(-4, 4),  # reference pose
    st.floats(-50, 50), st.floats(-50, 50), st.floats(-7, 7),  # rigid motion of the scene
)
def test_tangent_errors_frame_invariance(x, y, yaw, rx, ry, ryaw, tx, ty, rot):
    base = tangent_errors(np.array([x, y]), yaw, np.array([rx, ry]), ryaw)
    # The errors are a property of the relative pose: moving both poses rigidly keeps them.
    c, s = math.cos(rot), math.sin(rot)
    move = lambda px, py: np.array([c * px - s * py + tx, s * px + c * py + ty])  # noqa: E731
    moved = tangent_errors(move(x, y), yaw + rot, move(rx, ry), ryaw + rot)
    assert_allclose(moved.e_long, base.e_long, atol=1e-9)
    assert_allclose(moved.e_lat, base.e_lat, atol=1e-9)
    assert abs(wrap_angle(moved.e_heading - base.e_heading)) < 1e-9
    assert -math.pi < base.e_heading <= math.pi
    # The frame is orthonormal: the offset's length is preserved.
    assert_allclose(math.hypot(base.e_long, base.e_lat), math.hypot(x - rx, y - ry), atol=1e-9)


def test_tangent_errors_torch_and_closest(fig8):
    rng = np.random.default_rng(4)
    xy = rng.uniform(-9, 9, (5, 3, 2))
    yaw = rng.uniform(-3, 3, (5, 3))
    c = fig8.closest(xy)
    e = tangent_errors(xy, yaw, c.point, c.heading)
    # At the foot of the perpendicular the offset is normal to the chord, so it is all lateral
    # except for the angle between the chord and the interpolated analytic heading, at most
    # about |κ|·h = 0.40·0.026 = 0.011 rad: |e_long| <= 0.011·distance.
    chord = np.arctan2(*np.diff(fig8.xy, axis=0).T[::-1])
    gap = np.max(np.abs(wrap_angle(chord - fig8.heading[:-1])))
    assert gap < 0.011
    assert np.all(np.abs(e.e_long) <= gap * c.distance + 1e-12)
    assert_allclose(np.abs(e.e_lat), c.distance, rtol=gap**2)
    et = tangent_errors(torch.as_tensor(xy), torch.as_tensor(yaw), torch.as_tensor(c.point), torch.as_tensor(c.heading))
    for u, v in zip(e, et):
        assert isinstance(v, torch.Tensor)
        assert_allclose(v.numpy(), u, atol=1e-12)


# --------------------------------------------------------------------------- laying the figure-8, speeds


def test_the_amplitude_rule_is_one_function_and_the_launchers_ask_it():
    """8.3 m on the road, 15 m on every other terrain (the paper's protocol); the shell launchers and the
    ROS launch file call this rule instead of copying its numbers."""
    import re
    import subprocess
    import sys
    from pathlib import Path as FilePath

    from optcar_core.reference import LOW_TRACTION_AMPLITUDE, ROAD_AMPLITUDE, figure8_amplitude, main

    assert figure8_amplitude("road") == ROAD_AMPLITUDE == 8.3
    assert figure8_amplitude("wet_grass_slope") == figure8_amplitude("cart_pulling") == LOW_TRACTION_AMPLITUDE == 15.0
    with pytest.raises(ValueError, match="terrain must be a non-empty name"):
        figure8_amplitude("")
    assert main(["nonsense"]) == 2
    out = subprocess.run([sys.executable, "-m", "optcar_core.reference", "amplitude", "grass"],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "15.0"
    root = FilePath(__file__).resolve().parents[2]
    for launcher in ("launch_scripts/sim_closed_loop.sh", "optcar_ros/launch/sim_launch.py"):
        text = (root / launcher).read_text()
        assert not re.search(r"8\.3|(else|echo)\s+15\.0", text) and "figure8_amplitude" in text, launcher


def test_a_transformed_figure8_is_moved_and_turned_with_its_headings():
    # the start (A, 0) heading +pi/2, turned by +pi/2 about the centre: (0, A) heading pi; then moved
    # by (10, -5): (10, A - 5). Arc length and curvature do not change.
    a = 8.3
    base = ReferencePath.figure8(amplitude=a)
    moved = base.transformed((10.0, -5.0), math.pi / 2)
    start = moved.start_pose()
    assert start.x == pytest.approx(10.0) and start.y == pytest.approx(a - 5.0)
    assert abs(wrap_angle(start.yaw - math.pi)) < 1e-12
    assert_allclose(moved.s, base.s) and np.array_equal(moved.curvature, base.curvature)
    assert moved.closed and np.array_equal(moved.xy[0], moved.xy[-1])
    # the centre crossing (0, 0) lands on the origin given: the closest point to (10, -5) is 0 m away
    assert float(moved.closest(np.array([10.0, -5.0])).distance) < 1e-3
    with pytest.raises(ValueError, match="finite"):
        base.transformed((math.nan, 0.0), 0.0)


def test_path_speeds_interpolate_wrap_and_are_validated():
    # a square of side 2 (L = 8) with speeds 1, 2, 3, 4 at its corners, closed back to 1
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    ref = ReferencePath.from_points(square, closed=True, speed=np.array([1.0, 2.0, 3.0, 4.0]))
    assert_allclose(ref.speed, [1, 2, 3, 4, 1])
    # s = 1: halfway 1 -> 2; s = 7: halfway 4 -> 1; s = 9 wraps to 1
    assert_allclose(ref.speed_at(np.array([1.0, 7.0, 9.0])), [1.5, 2.5, 1.5])
    assert_allclose(ref.speed_at(torch.tensor([1.0, 7.0], dtype=torch.float64)).numpy(), [1.5, 2.5])
    with pytest.raises(ValueError, match="speed must have shape"):
        ReferencePath.from_points(square, speed=np.ones(3))
    with pytest.raises(ValueError, match="finite speeds >= 0"):
        ReferencePath.from_points(square, speed=np.array([1.0, -1.0, 1.0, 1.0]))
