import math

import pytest
from numpy.testing import assert_allclose

from optcar_core.stack.teleop import TeleopConfig, TeleopMapper, deadzone

HELD = [0, 0, 0, 0, 0, 1]   # button 5 (the default deadman) held


def test_deadzone_rescales_the_rest():
    # d = 0.1: 0.05 -> 0; 0.55 -> (0.55 - 0.1) / 0.9 = 0.5; -1 -> -1; 2 -> clamped to 1
    assert [deadzone(a, 0.1) for a in (0.05, 0.55, -1.0, 2.0)] == pytest.approx([0.0, 0.5, -1.0, 1.0])
    assert deadzone(math.nan, 0.1) == 0.0


def test_slew_limits_speed_and_steer():
    m = TeleopMapper(TeleopConfig(speed_max=2.0, steer_max=0.4, speed_slew=1.0, steer_slew=2.0, deadzone=0.0))
    axes = [0.0, 1.0, 0.0, 1.0]        # full forward, full left: target (2.0 m/s, 0.4 rad)
    # dt = 0.1: speed steps by 1.0 * 0.1 = 0.1 m/s, steer by 2.0 * 0.1 = 0.2 rad
    c1 = m.update(axes, HELD, 0.1)
    c2 = m.update(axes, HELD, 0.1)
    c3 = m.update(axes, HELD, 0.1)
    assert_allclose([c1, c2, c3], [[0.1, 0.2], [0.2, 0.4], [0.3, 0.4]])


def test_reverse_uses_reverse_max_and_inversion():
    m = TeleopMapper(TeleopConfig(reverse_max=1.0, speed_slew=100.0, steer_slew=100.0, deadzone=0.0,
                                  invert_steer=True))
    c = m.update([0.0, -0.5, 0.0, 0.5], HELD, 0.02)
    # -0.5 * reverse_max = -0.5 m/s; steer inverted: -0.5 * 0.41 = -0.205 rad
    assert_allclose(c, [-0.5, -0.205])


def test_released_deadman_gives_nothing_and_restarts_from_zero():
    m = TeleopMapper(TeleopConfig(speed_slew=1.0, deadzone=0.0))
    for _ in range(5):
        m.update([0.0, 1.0], HELD, 0.1)
    assert m.v == pytest.approx(0.5)
    assert m.update([0.0, 1.0], [0] * 6, 0.1) is None
    assert m.update(None, None, 0.1) is None
    assert m.update([0.0, 1.0], HELD, 0.1).v_cmd == pytest.approx(0.1)  # from zero, not from 0.5
    assert m.update([0.0, 1.0], [1], 0.1) is None  # too few buttons: not held


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match=r"^TeleopConfig.speed_slew must be a number in \[0.01, 100\], got 0.0$"):
        TeleopConfig(speed_slew=0.0)
    with pytest.raises(ValueError, match=r"^TeleopConfig.deadman_button must be an integer in \[0, 255\], got -1$"):
        TeleopConfig(deadman_button=-1)
    with pytest.raises(ValueError, match=r"^TeleopConfig.speed_axis must be an integer in \[0, 255\], got 1.0$"):
        TeleopConfig(speed_axis=1.0)
    with pytest.raises(ValueError, match=r"^TeleopConfig.deadzone must be a number in \[0, 0.9\], got 0.95$"):
        TeleopConfig(deadzone=0.95)


def test_the_bounds_are_the_ranges_the_teleop_node_declared_before():
    from optcar_core.config import Bounds, field_bounds

    # teleop's former TELEOP_RANGES
    was = {"deadman_button": (0, 255), "speed_axis": (0, 255), "steer_axis": (0, 255),
           "speed_max": (0.01, 20.0), "reverse_max": (0.01, 10.0), "steer_max": (0.01, 1.5),
           "speed_slew": (0.01, 100.0), "steer_slew": (0.01, 100.0), "deadzone": (0.0, 0.9)}
    assert field_bounds(TeleopConfig) == {name: Bounds(lo, hi) for name, (lo, hi) in was.items()}
