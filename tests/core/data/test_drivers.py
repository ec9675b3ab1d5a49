import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from numpy.testing import assert_allclose

from optcar_core.control.pure_pursuit import PurePursuitConfig, pure_pursuit
from optcar_core.data.drivers import (
    PathFollower,
    SpeedProfileConfig,
    SteeringWalkConfig,
    bezier_profile,
    closest_on_paths,
    path_batch,
    pursuit_on_paths,
    random_closed_path,
    random_closed_path_bounds,
    random_commands,
    random_speed_profile,
    random_walk_steering,
    velocity_noise,
)
from optcar_core.dynamics import dbm
from optcar_core.reference import ReferencePath

DT = 0.02


# --- Bézier speed profiles --------------------------------------------------------------------------------


def test_two_knots_give_the_smoothstep():
    # Knots (0, 0) and (10, 4) with zero end slopes: P0 = P1 = 0, P2 = P3 = 4, so
    # B(u) = 3 (1 - u) u^2 4 + u^3 4 = 4 (3u^2 - 2u^3); at k = 2 (u = 0.2): 4 (0.12 - 0.016) = 0.416,
    # at k = 5: 2.0, at k = 10: 4.0.
    v = bezier_profile(np.array([[0, 10]]), np.array([[0.0, 4.0]]), 11, v_min=-2.0, v_max=8.0)
    assert_allclose(v[0, [0, 2, 5, 10]], [0.0, 0.416, 2.0, 4.0], atol=1e-12)
    assert np.all(np.diff(v[0]) > 0.0)


def test_inner_knot_has_the_catmull_rom_slope():
    # Knots (0, 0), (10, 2), (20, 4): m_1 = (4 - 0) / 20 = 0.2 per step (room: min(6, 4) * 3 / 10 = 1.2,
    # not limiting). Segment 0: P1 = 0, P2 = 2 - 0.2 * 10 / 3 = 4/3, so at k = 5 (u = 0.5):
    # 0.375 * 4/3 + 0.125 * 2 = 0.75. The profile is C1 at the knot: slope 0.2 on both sides.
    v = bezier_profile(np.array([[0, 10, 20]]), np.array([[0.0, 2.0, 4.0]]), 21, v_min=-2.0, v_max=8.0)[0]
    assert_allclose(v[5], 0.75, atol=1e-12)
    assert_allclose(v[10], 2.0, atol=1e-12)
    # One-sided differences of a cubic about the knot: (v[10] - v[9]) and (v[11] - v[10]) both near 0.2.
    assert_allclose([v[10] - v[9], v[11] - v[10]], [0.2, 0.2], atol=0.02)


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_random_profiles_pass_through_their_knots(kind):
    gen = np.random.default_rng(0) if kind == "numpy" else torch.Generator().manual_seed(0)
    initial = np.array([0.0, 1.0, 7.9, -1.0, 3.0, 2.5])
    profile = random_speed_profile(6, 400, dt=DT, generator=gen, initial=initial)
    speed, steps, knots = (np.asarray(a) for a in profile)
    assert speed.shape == (6, 400)
    assert_allclose(knots[:, 0], initial, rtol=1e-6)
    assert_allclose(speed[:, 0], initial, rtol=1e-6)
    for i in range(6):
        inside = steps[i] < 400
        assert inside.sum() >= 3  # knots every 1-3 s over 8 s
        np.testing.assert_array_equal(speed[i, steps[i][inside]], knots[i][inside])
        gaps = np.diff(steps[i])
        assert gaps.min() >= 50 and gaps.max() <= 150  # 1-3 s at dt = 0.02 s


@settings(max_examples=30, deadline=None)
@given(st.lists(st.sampled_from([-2.0, -1.0, 0.0, 4.0, 8.0]), min_size=3, max_size=8),
       st.integers(1, 40))
def test_profile_stays_within_the_limits(speeds, gap):
    # Extreme knot sequences (jumps between the limits) still give a profile inside [-2, 8].
    k = np.arange(len(speeds))[None, :] * gap
    v = bezier_profile(k, np.array([speeds]), int(k[0, -1]) + 1, v_min=-2.0, v_max=8.0)
    assert v.min() >= -2.0 - 1e-12 and v.max() <= 8.0 + 1e-12


def test_mostly_forward_and_reverse_configurable():
    rng = np.random.default_rng(1)
    p = random_speed_profile(400, 500, dt=DT, generator=rng)
    reverse = np.mean(p.knot_speeds < 0.0)
    assert 0.1 < reverse < 0.2  # reverse_prob = 0.15
    assert p.speed.min() >= -2.0 and p.speed.max() <= 8.0 and p.speed.max() > 7.0
    fwd = random_speed_profile(100, 500, dt=DT, generator=rng, config=SpeedProfileConfig(reverse_prob=0.0))
    assert fwd.speed.min() >= 0.0


def test_velocity_noise_has_the_paper_sigma_and_respects_the_limits():
    rng = np.random.default_rng(2)
    noisy = velocity_noise(np.full((200, 500), 3.0), generator=rng, std=0.2, v_min=-2.0, v_max=8.0)
    assert_allclose(np.std(noisy - 3.0), 0.2, rtol=0.02)
    clipped = velocity_noise(np.full((10, 100), 8.0), generator=rng, std=0.2, v_min=-2.0, v_max=8.0)
    assert clipped.max() == 8.0 and clipped.min() < 8.0


# --- steering -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("smoothing, reach", [(0.0, 0.4), (0.9, 0.3)])
def test_steering_walk_stays_within_the_limits(smoothing, reach):
    rng = np.random.default_rng(3)
    config = SteeringWalkConfig(step_std=(0.05, 0.2), smoothing=smoothing)
    s = random_walk_steering(64, 1000, generator=rng, config=config)
    assert s.shape == (64, 1000)
    assert np.abs(s).max() <= 0.41
    assert np.abs(s).max() > reach  # it does get near the limits (and is reflected there)


def test_steering_walk_is_a_walk_inside_the_limits():
    # Small steps from 0: the walk never reaches +-0.41, so folding is the identity and the increments
    # are the drawn ones, sigma in [0.001, 0.002] rad per step.
    rng = np.random.default_rng(4)
    s = random_walk_steering(5, 50, generator=rng, config=SteeringWalkConfig(step_std=(0.001, 0.002)))
    assert s[:, 0].tolist() == [0.0] * 5
    d = np.diff(s, axis=1)
    assert 0.0005 < np.std(d) < 0.003


def test_reflection_folds_at_the_limit():
    # One vehicle with sigma exactly 0.1 rad per step: compare with the walk folded by hand.
    rng = np.random.default_rng(5)
    s = random_walk_steering(1, 30, generator=rng, config=SteeringWalkConfig(step_std=(0.1, 0.1)))
    rng = np.random.default_rng(5)
    rng.uniform(0.1, 0.1, (1, 1))          # the same draws: sigma, then the normals
    z = rng.standard_normal((1, 30))
    free = np.concatenate([[0.0], np.cumsum(0.1 * z[0, 1:])])
    folded = []
    for x in free:  # reflect by hand, one bounce at a time
        while abs(x) > 0.41:
            x = np.sign(x) * 0.82 - x
        folded.append(x)
    assert_allclose(s[0], folded, atol=1e-12)


def test_commands_shape_kind_and_determinism():
    a = random_commands(7, 120, dt=DT, generator=torch.Generator().manual_seed(9))
    b = random_commands(7, 120, dt=DT, generator=torch.Generator().manual_seed(9))
    c = random_commands(7, 120, dt=DT, generator=torch.Generator().manual_seed(10))
    assert a.actions.shape == (7, 120, 2) and a.actions.dtype == torch.float32
    assert torch.equal(a.actions, b.actions) and not torch.equal(a.actions, c.actions)
    assert a.actions[..., 0].min() >= -2.0 and a.actions[..., 0].max() <= 8.0
    assert a.actions[..., 1].abs().max() <= 0.41
    n = random_commands(3, 10, dt=DT, generator=np.random.default_rng(0))
    assert isinstance(n.actions, np.ndarray) and n.actions.dtype == np.float64
    with pytest.raises(ValueError, match="generator"):
        random_commands(3, 10, dt=DT, generator=0)


# --- closed loop ------------------------------------------------------------------------------------------


def test_random_closed_path_is_a_smooth_loop_in_the_radius_range():
    rng = np.random.default_rng(6)
    for _ in range(5):
        path = random_closed_path(rng, radius=(5.0, 25.0), amplitude=0.2, modes=3)
        r = np.hypot(path.xy[:, 0], path.xy[:, 1])
        # r = R0 (1 + sum a_k cos(...)) with a_k <= 0.2 / k, sum over k = 2..4 of 1/k = 13/12.
        bound = 0.2 * 13 / 12
        assert path.closed and r.min() >= 5.0 * (1 - bound) and r.max() <= 25.0 * (1 + bound)
        assert np.all(np.diff(path.s) < 0.2)
        assert np.abs(path.curvature).max() < 1.0 / 1.24  # tighter than the target car can turn


def test_pure_pursuit_on_circles_keeps_the_cross_track_small_on_the_dbm():
    params = dbm.load_params("target")
    paths = [ReferencePath.circle(8.0), ReferencePath.circle(12.0, center=(30.0, 0.0), ccw=False)]
    follower = PathFollower(paths, [0, 1, 0, 1])
    # Starts near each circle along its direction of travel, two at rest and two rolling, 0-0.4 m off.
    x = np.array([[8.3, 0.0, np.pi / 2, 0.0, 0.0, 0.0, 0.0],
                  [42.0, 0.0, -np.pi / 2, 3.0, 0.0, 0.0, 3.0],
                  [0.0, 7.7, np.pi, 3.0, 0.0, 0.0, 3.0],
                  [30.0, -12.4, 0.0, 0.0, 0.0, 0.0, 0.0]])
    cross = []
    for _ in range(500):
        steer = follower(x[:, 0:2], x[:, 2], x[:, 3])
        cross.append(follower.cross_track.copy())
        x = dbm.step(x, np.stack([np.full(4, 3.0), steer], -1), params, DT)
    cross = np.array(cross)
    assert_allclose(cross[0], [0.3, 0.0, 0.3, 0.4], atol=1e-3)
    assert cross[200:].max() < 0.15  # after 4 s every vehicle is within 15 cm of its own circle
    # Each vehicle tracks its own circle: distance from the circle's centre stays near its radius.
    centre = np.array([[0.0, 0.0], [30.0, 0.0], [0.0, 0.0], [30.0, 0.0]])
    assert_allclose(np.hypot(*(x[:, 0:2] - centre).T), [8.0, 12.0, 8.0, 12.0], atol=0.15)


def test_path_follower_works_on_torch():
    follower = PathFollower([ReferencePath.circle(8.0)], [0, 0])
    xy = torch.tensor([[8.0, 0.0], [0.0, 8.0]])
    steer = follower(xy, torch.tensor([np.pi / 2, np.pi]), torch.tensor([2.0, 2.0]))
    # On a ccw circle of radius 8 heading along it, pure pursuit steers left (positive) for both.
    assert steer.dtype == torch.float32 and bool((steer > 0.0).all())
    assert_allclose(steer.numpy(), steer[0].item(), atol=1e-3)
    with pytest.raises(ValueError, match="path_index"):
        PathFollower([ReferencePath.circle(8.0)], [0, 1])


def _mixed_paths_and_vehicles(rng, n=240):
    # Random closed loops, an open straight (clamped ends) and the figure-8 (crossing branches);
    # vehicles near a random point of their path, some beyond the straight's ends.
    paths = [random_closed_path(rng) for _ in range(3)] + [ReferencePath.straight(20.0, samples=60),
                                                           ReferencePath.figure8()]
    index = rng.integers(0, len(paths), n)
    xy = np.stack([paths[p].at_arclength(rng.uniform(-3.0, paths[p].length + 3.0)).point for p in index])
    xy = xy + rng.normal(0.0, 0.5, xy.shape)
    return paths, index, xy, rng.uniform(-np.pi, np.pi, n), rng.uniform(-2.0, 8.0, n)


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_batched_pursuit_matches_pure_pursuit_path_by_path(kind):
    # One pursuit_on_paths call for vehicles on five paths gives what pure_pursuit gives for each
    # path's vehicles alone: the same float32 arithmetic, so numpy agrees exactly and torch to the
    # last bit of its vectorised atan2.
    rng = np.random.default_rng(11)
    paths, index, xy, yaw, speed = _mixed_paths_and_vehicles(rng)
    cast = (lambda a: torch.tensor(a, dtype=torch.float32)) if kind == "torch" else (lambda a: a.astype(np.float32))
    xy, yaw, speed = cast(xy), cast(yaw), cast(speed)
    config = PurePursuitConfig()
    b = path_batch(paths, index, like_array=xy, window=config.search_window)
    start = closest_on_paths(b, xy)
    hint = start.s + cast(rng.normal(0.0, 0.4, len(index)))
    got = pursuit_on_paths(b, xy, yaw, speed, s_hint=hint, config=config)
    for p, path in enumerate(paths):
        rows = np.flatnonzero(index == p)
        at = torch.as_tensor(rows) if kind == "torch" else rows
        assert_allclose(np.asarray(start.s)[rows], np.asarray(path.closest(xy[at]).s), atol=0.0)
        want = pure_pursuit(xy[at], yaw[at], speed[at], path, s_hint=hint[at], config=config)
        assert_allclose(np.asarray(got.s)[rows], np.asarray(want.s), atol=0.0, err_msg=f"path {p}")
        assert_allclose(np.asarray(got.cross_track)[rows], np.asarray(want.cross_track), atol=0.0)
        assert_allclose(np.asarray(got.steer)[rows], np.asarray(want.steer), atol=0.0 if kind == "numpy" else 1e-6)


def test_padding_a_path_batch_changes_nothing():
    # Larger segment and candidate counts (the fixed sizes of a compiled step) give the same answers.
    rng = np.random.default_rng(12)
    paths, index, xy, yaw, speed = _mixed_paths_and_vehicles(rng, n=60)
    tight = path_batch(paths, index, like_array=xy, window=4.0)
    padded = path_batch(paths, index, like_array=xy, window=4.0, segments=tight.segments + 100,
                        width=tight.width + 40)
    assert padded.ax.shape[0] == 5 * (2 * (tight.width + 40) + tight.segments + 100)
    hint = closest_on_paths(tight, xy).s
    a = pursuit_on_paths(tight, xy, yaw, speed, s_hint=hint)
    b = pursuit_on_paths(padded, xy, yaw, speed, s_hint=hint)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)


def test_random_closed_path_bounds_hold():
    # radius (5, 25), window 4 m: N(25) = ceil(2 pi 25 1.2 / 0.15) = 1257 segments. Chords are at
    # least 2 R0 (1 - 0.2 (1/2 + 1/3 + 1/4)) sin(pi / N) = 1.5667 R0 sin(pi / N): at R0 = 5 (N = 252)
    # 0.097653 m, and just past the step to N = 253 (R0 = 252 * 0.15 / (2 pi 1.2) = 5.01338 m)
    # 0.097528 m, the shortest; half = ceil(4 / 0.097528) + 1 = 43, width 2 * 43 + 1 = 87.
    segments, width = random_closed_path_bounds((5.0, 25.0), window=4.0)
    assert (segments, width) == (1257, 87)
    rng = np.random.default_rng(13)
    for radius in [(5.0, 25.0), (0.5, 1.4), (1.25, 1.3)]:   # the last two cross the 64-vertex floor
        segments, width = random_closed_path_bounds(radius, window=4.0)
        for _ in range(30):
            path = random_closed_path(rng, radius=radius)
            b = path_batch([path], [0], like_array=np.zeros(1), window=4.0)
            assert path.n_segments <= segments and b.width <= width, radius
