import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from numpy.testing import assert_allclose

from optcar_core.control.pwm import (
    ActuationConfig,
    EscMap,
    PDVelocityGains,
    PulseRange,
    PwmController,
    ServoMap,
    esc_effort,
    plant_command,
    servo_angle,
)

# An asymmetric ESC calibration: neutral 1520 us, full forward 1900 us, full reverse 1200 us.
ESC = EscMap(pulses=PulseRange(1520.0, 1200.0, 1900.0), v_full=8.0, v_reverse=2.0, slew_us_per_s=1e6)
SERVO = ServoMap(pulses=PulseRange(1500.0, 1100.0, 1900.0), steer_max=0.4, slew_us_per_s=1e6)


def test_maps_by_hand():
    # effort 0.5 forward: 1520 + 0.5 * (1900 - 1520) = 1710; effort -0.5: 1520 - 0.5 * (1520 - 1200) = 1360
    assert_allclose([ESC.to_us(0.0), ESC.to_us(0.5), ESC.to_us(-0.5), ESC.to_us(3.0)], [1520, 1710, 1360, 1900])
    # steering 0.2 rad of 0.4: 1500 + 0.5 * 400 = 1700
    assert_allclose([SERVO.to_us(0.2), SERVO.to_us(-0.4), SERVO.to_us(-9.0)], [1700, 1100, 1100])
    assert ESC.to_us(math.nan) == 1520.0 and SERVO.to_us(math.inf) == 1500.0


@given(st.floats(-1.0, 1.0))
def test_inverse_maps_round_trip(x):
    assert_allclose(esc_effort(ESC.to_us(x), ESC), x, atol=1e-9)
    assert_allclose(servo_angle(SERVO.to_us(0.4 * x), SERVO), 0.4 * x, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(st.floats(allow_nan=True, allow_infinity=True), st.floats(allow_nan=True, allow_infinity=True),
       st.floats(-20, 20))
def test_pulses_stay_in_the_calibrated_range_whatever_the_input(v_cmd, steer, v):
    pwm = PwmController(ActuationConfig(esc=ESC, servo=SERVO, gains=PDVelocityGains(kp=5.0, kd=1.0)))
    for _ in range(3):
        out = pwm.update(v_cmd, steer, v, 0.02)
        assert 1200.0 <= out.esc_us <= 1900.0 and 1100.0 <= out.servo_us <= 1900.0


def test_pd_loop_feedforward_and_correction_by_hand():
    pwm = PwmController(ActuationConfig(esc=ESC, servo=SERVO, gains=PDVelocityGains(kp=0.1, kd=0.0)))
    # at the commanded speed only the feedforward acts: effort 4 / 8 = 0.5 -> 1710 us
    assert_allclose(pwm.update(4.0, 0.0, 4.0, 0.02).esc_us, 1710.0)
    # 1 m/s short: effort 0.5 + 0.1 * 1 = 0.6 -> 1520 + 0.6 * 380 = 1748 us
    assert_allclose(pwm.update(4.0, 0.0, 3.0, 0.02).esc_us, 1748.0)
    # the mock vehicle drives the plant with d_w = effort * v_full = 4.8 m/s
    d_w, steer = plant_command(pwm.update(4.0, 0.2, 3.0, 0.02), pwm.config)
    assert_allclose([d_w, steer], [4.8, 0.2])


def test_slew_limit_and_neutral_on_bad_input():
    slow = EscMap(pulses=ESC.pulses, slew_us_per_s=1000.0)  # 20 us per 20 ms step
    pwm = PwmController(ActuationConfig(esc=slow, servo=SERVO))
    widths = [pwm.update(8.0, 0.0, 0.0, 0.02).esc_us for _ in range(5)]
    assert_allclose(np.diff([1520.0] + widths), 20.0)
    # a non-finite speed command ramps back towards neutral
    back = [pwm.update(math.nan, 0.0, 0.0, 0.02).esc_us for _ in range(10)]
    assert back[-1] == 1520.0 and back[0] == widths[-1] - 20.0


def test_calibration_validation():
    with pytest.raises(ValueError, match="min_us < neutral_us < max_us"):
        PulseRange(1500.0, 1600.0, 2000.0)
    with pytest.raises(ValueError, match=r"EscMap.v_full must be a number in \[0.1, 100\], got 0.0"):
        EscMap(v_full=0.0)
    with pytest.raises(ValueError, match=r"PulseRange.max_us must be a number in \[500, 2500\], got 3000.0"):
        PulseRange(1500.0, 1000.0, 3000.0)
    with pytest.raises(ValueError, match=r"PDVelocityGains.kd must be a number in \[0, 100\], got nan"):
        PDVelocityGains(kd=float("nan"))


def test_the_actuation_bounds_are_declared_once_on_the_records():
    # The ROS parameter ranges of pwm_output and the mock vehicle come from these (optcar_ros.params).
    from optcar_core.config import Bounds, field_bounds

    b = field_bounds(ActuationConfig, "actuation.")
    assert b["actuation.esc.pulses.max_us"] == Bounds(500.0, 2500.0)
    assert b["actuation.servo.steer_max"] == Bounds(0.01, 1.5)
    assert b["actuation.gains.kp"] == Bounds(0.0, 100.0) and b["actuation.esc.slew_us_per_s"] == Bounds(1.0, 1e6)
    assert len(b) == 3 * 2 + 3 + 2 + 2  # pulses of both maps; the ESC's v_full, v_reverse, slew; servo; gains


def test_reversed_maps_mirror_about_neutral_and_invert_back():
    from optcar_core.control.pwm import (
        ActuationConfig,
        EscMap,
        PulseRange,
        Pulses,
        ServoMap,
        esc_effort,
        plant_command,
        servo_angle,
    )

    esc = EscMap(pulses=PulseRange(1500.0, 1000.0, 2000.0), reversed=True)
    servo = ServoMap(pulses=PulseRange(1500.0, 1100.0, 1900.0), steer_max=0.4, reversed=True)
    # effort +0.5 reversed: the pulse of -0.5 = 1500 - 0.5 * 500 = 1250 us; angle +0.2 rad = +0.5 unit,
    # reversed: 1500 - 0.5 * 400 = 1300 us
    assert esc.to_us(0.5) == 1250.0 and servo.to_us(0.2) == 1300.0
    assert esc_effort(1250.0, esc) == 0.5 and abs(servo_angle(1300.0, servo) - 0.2) < 1e-12
    d_w, steer = plant_command(Pulses(1250.0, 1300.0), ActuationConfig(esc=esc, servo=servo))
    assert abs(d_w - 0.5 * 8.0) < 1e-12 and abs(steer - 0.2) < 1e-12
    with pytest.raises(ValueError, match="ServoMap.reversed must be true or false, got 'yes'"):
        ServoMap(reversed="yes")
