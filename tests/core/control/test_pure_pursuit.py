import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from optcar_core.control.pure_pursuit import PurePursuitConfig, pure_pursuit
from optcar_core.dynamics import dbm
from optcar_core.reference import ReferencePath

LINE = ReferencePath.straight(40.0, start=(-20.0, 0.0), heading=0.0)


def test_steering_by_hand():
    # At rest at (0, -0.5) heading +x beside the x-axis: the projection is (0, 0), the look-ahead is
    # L_min = 1.5 m of arc, so the target is (1.5, 0): l = sqrt(1.5^2 + 0.5^2) = 1.581139,
    # alpha = atan2(0.5, 1.5), sin(alpha) = 0.5 / l, so delta = atan(1.08 * 0.5 / l^2) = atan(0.216) = 0.212735.
    cmd = pure_pursuit(np.array([0.0, -0.5]), np.array(0.0), np.array(0.0), LINE, s_hint=np.array(20.0))
    assert_allclose(cmd.steer, np.arctan(0.216), atol=1e-5)
    assert_allclose(cmd.s, 20.0, atol=1e-9)
    assert_allclose(cmd.cross_track, 0.5, atol=1e-9)


def test_on_the_line_steers_straight_and_steering_is_clamped():
    on = pure_pursuit(np.array([0.0, 0.0]), np.array(0.0), np.array(3.0), LINE, s_hint=np.array(20.0))
    assert_allclose(on.steer, 0.0, atol=1e-12)
    # Facing +y at (0, 0.5): the target (1.5, 0) bears -1.89 rad; atan(1.08 * 0.9487 / 1.5811) = 0.575 > 0.41.
    across = pure_pursuit(np.array([0.0, 0.5]), np.array(np.pi / 2), np.array(1.0), LINE, s_hint=np.array(20.0))
    assert_allclose(across.steer, -0.41)


def test_batched_torch_matches_numpy():
    rng = np.random.default_rng(3)
    xy, yaw, v = rng.normal(0, 1, (50, 2)), rng.normal(0, 0.3, 50), rng.uniform(0, 6, 50)
    hint = 20.0 + xy[:, 0]
    a = pure_pursuit(xy, yaw, v, LINE, s_hint=hint)
    b = pure_pursuit(torch.from_numpy(xy), torch.from_numpy(yaw), torch.from_numpy(v), LINE,
                     s_hint=torch.from_numpy(hint))
    assert_allclose(b.steer.numpy(), a.steer, atol=1e-12)


def test_tracks_the_figure8_on_the_dbm():
    path = ReferencePath.figure8(8.3)
    start = path.start_pose()
    x, s, params = np.array([start.x, start.y, start.yaw, 0, 0, 0, 0.0]), np.array(0.0), dbm.load_params()
    worst = 0.0
    for _ in range(750):  # 15 s at 3 m/s: more than half the 8.3 m figure-8
        cmd = pure_pursuit(x[:2], x[2], x[3], path, s_hint=s)
        s, worst = cmd.s, max(worst, float(cmd.cross_track))
        x = dbm.step(x, np.array([3.0, float(cmd.steer)]), params, 0.02)
    assert worst < 0.15
    assert s > 0.5 * path.length


def test_config_validation():
    with pytest.raises(ValueError, match="wheelbase"):
        PurePursuitConfig(wheelbase=0.0)
