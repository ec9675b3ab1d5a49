import math

import numpy as np
import pytest
import yaml
from numpy.testing import assert_allclose

from optcar_core.config import record_from_mapping
from optcar_core.control.pwm import ActuationConfig, EscMap, PulseRange, Pulses, ServoMap
from optcar_core.stack.calibration import (
    CALIBRATION_PNG,
    CALIBRATION_YAML,
    SAMPLES_CSV,
    CalibrationConfig,
    CalibrationRecorder,
    CalibrationRun,
    CalibrationSample,
    actuation_yaml,
    calibration_plan,
    fit_calibration,
    hold_index,
    plan_duration,
    pulses_at,
    steady_window,
    straight_distance,
    suggested_actuation,
)
from optcar_core.stack.mock_vehicle import MockVehicle, MockVehicleConfig

# What the calibrating side assumes: the vehicle.yaml maps (servo range 1100..1900 us).
NOMINAL = ActuationConfig(servo=ServoMap(pulses=PulseRange(1500.0, 1100.0, 1900.0)))
# The "true" car the mock vehicle inverts the pulses with: v_full +15 %, v_reverse +15 %, steer_max -15 %
# and the servo's straight-ahead pulse 30 us off (a trim of u0 = 30 / 400 = +0.075).
TRUE = ActuationConfig(esc=EscMap(v_full=9.2, v_reverse=2.3),
                       servo=ServoMap(pulses=PulseRange(1530.0, 1100.0, 1900.0), steer_max=0.35))
SMALL = CalibrationConfig(esc_levels=(0.2, 0.4), reverse=True, reverse_levels=(-0.3,), servo_levels=(-1.0, 0.0, 1.0),
                          hold_s=2.0, settle_s=1.0)


def run_on_mock(config, *, plant="plant", nominal=NOMINAL, true=TRUE):
    """Play the plan on the core MockVehicle (the lockstep of the ROS graph, in-process): every odometry
    sample goes to the run, and the pulses it answers are applied for the next control step."""
    run = CalibrationRun(config, nominal)
    car = MockVehicle(MockVehicleConfig(plant=plant, actuation=true))
    out = car.initial_odometry()
    while run.state != "done":
        for o in out:
            step = run.update(o.stamp, o.state[7], o.state[12])
            if step.pulses is not None:
                car.apply_pulses(*step.pulses)
        out = car.advance()
    return run, run.finish()


# --------------------------------------------------------------------------- plan


def test_plan_lays_neutral_settles_around_each_level_with_the_assumed_pulses():
    plan = calibration_plan(SMALL, NOMINAL)
    # settle 1 s, then hold 2 s per level: 6 levels -> 6 * 3 + 1 = 19 s
    assert [(h.start, h.end) for h in plan] == [(3.0 * k + a, 3.0 * k + b) for k in range(6)
                                               for a, b in ((0.0, 1.0), (1.0, 3.0))] + [(18.0, 19.0)]
    assert [(h.kind, h.level) for h in plan[1::2]] == [("esc", 0.2), ("esc", 0.4), ("esc", -0.3), ("servo", -1.0),
                                                      ("servo", 0.0), ("servo", 1.0)]
    assert all(h.kind == "neutral" and h.pulses == (1500.0, 1500.0) for h in plan[0::2])
    # ESC: 1500 + e * 500 us either side; the servo holds drive at servo_effort 0.15 -> 1575 us, servo
    # unit levels over 1100..1900 us
    assert [h.pulses for h in plan[1::2]] == [(1600.0, 1500.0), (1700.0, 1500.0), (1350.0, 1500.0),
                                             (1575.0, 1100.0), (1575.0, 1500.0), (1575.0, 1900.0)]
    assert plan_duration(plan) == 19.0
    # 0.2 * 8 * 2 + 0.4 * 8 * 2 + 0.3 * 2 * 2 = 10.8 m at the assumed speeds
    assert_allclose(straight_distance(plan, NOMINAL), 10.8)
    assert len(calibration_plan(CalibrationConfig(reverse=False, servo_levels=(0.0,)), NOMINAL)) == 2 * 6 + 1


def test_pulses_at_follows_the_holds_and_is_neutral_outside_the_plan():
    plan = calibration_plan(SMALL, NOMINAL)
    neutral = Pulses(1500.0, 1500.0)
    expected = {-5.0: neutral, 0.0: neutral, 0.999: neutral, 1.0: (1600.0, 1500.0), 2.999: (1600.0, 1500.0),
                3.0: neutral, 10.5: (1575.0, 1100.0), 17.0: (1575.0, 1900.0), 18.5: neutral, 19.0: neutral,
                1e6: neutral}
    assert {t: pulses_at(plan, t) for t in expected} == expected
    assert [hold_index(plan, t) for t in (-0.1, 0.0, 1.0, 18.99, 19.0)] == [-1, 0, 1, 12, -1]
    assert steady_window(plan[1], 0.5) == (2.0, 3.0)
    with pytest.raises(ValueError, match="empty"):
        pulses_at([], 0.0)


def test_recorder_labels_samples_with_the_active_hold():
    recorder = CalibrationRecorder(calibration_plan(SMALL, NOMINAL))
    for t in (-0.5, 0.5, 1.0, 2.5, 18.99, 19.0):
        recorder.add(t, 1.0, 0.1)
    assert [s.hold for s in recorder.samples] == [-1, 0, 1, 1, 12, -1]
    assert recorder.add(3.0, math.nan, 0.0) is None and recorder.refused == 1 and len(recorder) == 6


@pytest.mark.parametrize("changes, field", [
    ({"esc_levels": (0.2, 0.7)}, "esc_levels"),        # beyond max_effort 0.6
    ({"esc_levels": (-0.2,)}, "esc_levels"),
    ({"esc_levels": ()}, "esc_levels"),
    ({"reverse_levels": (0.2,)}, "reverse_levels"),
    ({"servo_levels": (-1.5, 0.0)}, "servo_levels"),
    ({"servo_levels": (0.0, 0.0)}, "servo_levels"),
    ({"servo_effort": 0.8}, "servo_effort"),
    ({"max_effort": 1.5}, "max_effort"),
    ({"hold_s": 0.0}, "hold_s"),
    ({"settle_s": -1.0}, "settle_s"),
    ({"min_samples": 1}, "min_samples"),
    ({"steady_fraction": 1.5}, "steady_fraction"),
])
def test_config_refuses_unsafe_or_meaningless_values_naming_the_field(changes, field):
    with pytest.raises(ValueError, match=f"CalibrationConfig.{field} "):
        CalibrationConfig(**changes)


@pytest.mark.parametrize("changes, message", [
    ({"hold_s": 0.0}, "CalibrationConfig.hold_s must be a number in [0.05, 600], got 0.0"),
    ({"wheelbase": 6.0}, "CalibrationConfig.wheelbase must be a number in [0.05, 5], got 6.0"),
    ({"min_samples": 2.5}, "CalibrationConfig.min_samples must be an integer in [2, 1e+06], got 2.5"),
    ({"max_effort": 1.5}, "CalibrationConfig.max_effort must be a number in [0.01, 1], got 1.5"),
])
def test_a_number_out_of_its_bounds_names_the_field_the_range_and_the_value(changes, message):
    with pytest.raises(ValueError) as info:
        CalibrationConfig(**changes)
    assert str(info.value) == message


def test_the_bounds_are_the_ranges_pwm_output_declared_before():
    from optcar_core.config import Bounds, field_bounds

    # pwm_output's former CALIBRATION_RANGES
    was = {
        "calibration.servo_effort": (0.01, 1.0), "calibration.hold_s": (0.05, 600.0),
        "calibration.settle_s": (0.01, 600.0), "calibration.steady_fraction": (0.05, 1.0),
        "calibration.max_effort": (0.01, 1.0), "calibration.wheelbase": (0.05, 5.0),
        "calibration.min_samples": (2, 1_000_000), "calibration.min_speed": (0.001, 10.0),
        "calibration.steady_tolerance": (0.001, 1.0), "calibration.asymmetry_tolerance": (0.001, 1.0),
    }
    assert field_bounds(CalibrationConfig, "calibration.") == {n: Bounds(lo, hi) for n, (lo, hi) in was.items()}


def test_config_loads_from_a_yaml_mapping():
    config = record_from_mapping(CalibrationConfig, yaml.safe_load("esc_levels: [0.1, 0.3]\nhold_s: 3\n"))
    assert config.esc_levels == (0.1, 0.3) and config.hold_s == 3.0


# --------------------------------------------------------------------------- fits on exact data


def synthetic_samples(plan, config, *, v_full=7.0, e0=0.05, servo_neutral=1520.0, left=0.38, right=0.38,
                      rate=50.0, servo_speed=1.0):
    """Ideal steady responses: v = v_full (e - e0) on the ESC holds (0 inside the deadband |e| < e0);
    on the servo holds a servo that is linear on each side of ``servo_neutral``, reaching -left at
    1100 us and +right at 1900 us, seen through a kinematic bicycle: yaw_rate = v tan(delta) / L."""
    samples = []
    for t in np.arange(0.0, plan_duration(plan), 1.0 / rate):
        h = plan[hold_index(plan, t)]
        v = r = 0.0
        if h.kind == "esc":
            v = math.copysign(v_full * max(abs(h.level) - e0, 0.0), h.level)
        elif h.kind == "servo":
            us = h.servo_us
            delta = right * (us - servo_neutral) / (1900.0 - servo_neutral) if us >= servo_neutral \
                else left * (us - servo_neutral) / (servo_neutral - 1100.0)
            v, r = servo_speed, servo_speed * math.tan(delta) / config.wheelbase
        samples.append(CalibrationSample(float(t), v, r, hold_index(plan, t)))
    return samples


CLEAN = CalibrationConfig(esc_levels=(0.1, 0.2, 0.3, 0.4), reverse=True, reverse_levels=(-0.2, -0.4),
                          servo_levels=(-1.0, -0.5, 0.0, 0.5, 1.0), hold_s=1.0, settle_s=0.2)


def test_fits_are_exact_on_ideal_responses():
    plan = calibration_plan(CLEAN, NOMINAL)
    result = fit_calibration(synthetic_samples(plan, CLEAN), plan, NOMINAL, CLEAN)
    assert result.warnings == ()
    assert_allclose([result.esc.scale, result.esc.e0, result.reverse.scale, result.reverse.e0], [7.0, 0.05, 7.0, -0.05],
                    atol=1e-9)
    assert_allclose(result.esc.neutral_offset_us, 25.0)  # e0 * (2000 - 1500)
    assert_allclose([result.esc.r2, result.esc.rms], [1.0, 0.0], atol=1e-9)
    s = result.servo
    # the grid search refines to 0.01 us
    assert abs(s.neutral_us - 1520.0) <= 0.01 and abs(s.trim_us - 20.0) <= 0.01 and abs(s.u0 - 0.05) <= 1e-4
    assert_allclose([s.steer_max, s.steer_max_left, s.steer_max_right], 0.38, rtol=1e-4)
    assert s.levels == 5 and s.r2 > 0.99999
    suggested = suggested_actuation(result, NOMINAL)
    assert (suggested.esc.v_full, suggested.esc.v_reverse, suggested.servo.steer_max) == (7.0, 7.0, 0.38)
    assert suggested.servo.pulses == PulseRange(1520.0, 1100.0, 1900.0)
    assert suggested.esc.pulses == NOMINAL.esc.pulses  # the ESC deadband is reported, not applied
    assert suggested.gains == NOMINAL.gains


def test_asymmetric_steering_and_a_non_monotonic_esc_are_warned_about():
    plan = calibration_plan(CLEAN, NOMINAL)
    samples = synthetic_samples(plan, CLEAN, left=0.36, right=0.40)  # 10.5 % apart
    # the 0.3 level slower than the 0.2 level
    slow = [i for i, h in enumerate(plan) if h.kind == "esc" and h.level == 0.3][0]
    samples = [s._replace(v_long=0.5) if s.hold == slow else s for s in samples]
    result = fit_calibration(samples, plan, NOMINAL, CLEAN)
    text = "\n".join(result.warnings)
    assert "esc forward: the steady speed does not grow with the effort" in text
    assert "servo: left and right differ by 10.5 %" in text
    assert_allclose([result.servo.steer_max_left, result.servo.steer_max_right], [0.36, 0.40], rtol=1e-3)


def test_levels_without_motion_are_left_out_and_too_few_give_no_fit():
    plan = calibration_plan(CLEAN, NOMINAL)
    # e0 = 0.25: the 0.1 and 0.2 levels stay inside the deadband; the servo holds crawl at 0.1 m/s
    result = fit_calibration(synthetic_samples(plan, CLEAN, e0=0.25, servo_speed=0.1), plan, NOMINAL, CLEAN)
    text = "\n".join(result.warnings)
    assert "esc +0.10: steady speed 0.000 m/s is below min_speed" in text and "esc +0.20: steady speed 0.000" in text
    assert_allclose([result.esc.scale, result.esc.e0, result.esc.levels], [7.0, 0.25, 2], atol=1e-9)
    assert result.reverse is None and "esc reverse: 1 level(s) with motion, 2 needed" in text
    assert "non-monotonic" not in text  # equal speeds inside the deadband are no fault
    assert result.servo is None and "servo +1.00: steady speed 0.100 m/s is below min_speed" in text
    assert suggested_actuation(result, NOMINAL).servo == NOMINAL.servo


def test_the_end_levels_alone_give_steer_max_but_cannot_see_the_trim():
    config = CalibrationConfig(esc_levels=(0.2, 0.4), servo_levels=(-1.0, 1.0), hold_s=1.0, settle_s=0.2)
    plan = calibration_plan(config, NOMINAL)
    result = fit_calibration(synthetic_samples(plan, config, servo_neutral=1520.0), plan, NOMINAL, config)
    # unit(1100 us) = -1 and unit(1900 us) = +1 for any neutral: the angles are -0.38 and +0.38 either way
    assert result.warnings == ("servo: only the end levels (min_us, max_us) were measured: the trim is not "
                               "observable, neutral_us keeps its assumed value (add a level near 0)",)
    assert result.servo.neutral_us == 1500.0 and result.servo.trim_us == 0.0
    assert_allclose(result.servo.steer_max, 0.38, rtol=1e-9)


def test_an_empty_recording_fits_nothing_and_says_why():
    plan = calibration_plan(SMALL, NOMINAL)
    result = fit_calibration([], plan, NOMINAL, SMALL)
    assert result.esc is None and result.reverse is None and result.servo is None
    assert sum("0 steady sample(s)" in w for w in result.warnings) == 6
    assert suggested_actuation(result, NOMINAL) == NOMINAL


# --------------------------------------------------------------------------- recovery on the mock vehicle


@pytest.fixture(scope="module")
def road_run():
    """The default sweep (4 s holds, 5 ESC and 9 servo levels) plus two reverse levels, on the terrain
    plant on the road."""
    return run_on_mock(CalibrationConfig(reverse=True, reverse_levels=(-0.3, -0.5)))


def test_the_fit_recovers_the_true_maps_on_the_road_plant(road_run):
    run, result = road_run
    assert result.warnings == ()
    assert len(result.holds) == 16 and all(h.samples == 100 for h in result.holds)  # last 2 s of 4 s at 50 Hz
    # v_full. In steady state the plant's ESC speed loop (C_a = 25 N s/m) balances rolling resistance
    # (c_rr m g = 6 N) and drag (0.15 v^2), and the tires slip a little to carry that force:
    #   v ~ V e - 6 / C_a - 0.15 v^2 / C_a,  so  dv/de ~ V (1 - 2 0.15 v / C_a) - ...
    # Over the sweep (mean speed ~2.4 m/s) the drag takes 2 * 0.15 * 2.4 / 25 = 2.9 % of the slope; the
    # longitudinal slip (force / (B C D) = 8 N / 1883 N per unit slip) ~0.4 %; the speed is still ~1 %
    # short of steady state at the start of the window (ESC lag 0.25 s + m / C_a ~ 0.5 s). So the fit
    # reads ~4.5 % low: 6 % is the tolerance, and it is one-sided.
    err = result.esc.scale / 9.2 - 1.0
    assert -0.06 < err < 0.0, result.esc
    # the deadband is the rolling resistance: e0 ~ 6 N / (C_a V) = 6 / (25 * 9.2) = 0.026
    assert_allclose(result.esc.e0, 0.026, atol=0.005)
    assert_allclose(result.esc.neutral_offset_us, 500.0 * result.esc.e0)
    assert result.esc.r2 > 0.999 and result.esc.levels == 5
    # v_reverse: below 1 m/s drag hardly bends the line (2 * 0.15 * 0.7 / 25 = 0.8 %); with the slip and
    # the settling it reads ~2.3 % low
    assert -0.04 < result.reverse.scale / 2.3 - 1.0 < 0.0, result.reverse
    # steer_max. The plant drives all four wheels through a spool: in a turn the front axle travels
    # 1 / cos(delta) times as far as the rear, so the spool makes the front brake and the rear push, which
    # opposes the turn. The kinematic angle atan(L r / v) therefore reads low by a fraction growing as
    # delta^2: ~1 % at 0.16 rad, ~6 % at 0.35 rad; the joint fit over the levels reads ~4.6 % low.
    # (On the DBM, which has no spool, the same fit is exact to 0.1 %: the next test.) So within 6 %,
    # one-sided; the servo trim is unaffected (the error is symmetric about straight ahead).
    s = result.servo
    assert -0.06 < s.steer_max / 0.35 - 1.0 < 0.0, s
    assert abs(s.neutral_us - 1530.0) < 0.5 and abs(s.trim_us - 30.0) < 0.5 and abs(s.u0 - 0.075) < 0.002
    assert abs(s.steer_max_left / s.steer_max_right - 1.0) < 0.01 and s.r2 > 0.99
    # the fit is far closer than the assumed maps (13 % and 17 % off)
    suggested = suggested_actuation(result, NOMINAL)
    assert abs(suggested.esc.v_full / 9.2 - 1.0) < abs(NOMINAL.esc.v_full / 9.2 - 1.0) / 2
    assert abs(suggested.servo.pulses.neutral_us - 1530.0) <= 0.5


def test_the_servo_fit_is_exact_on_the_dbm_plant():
    config = CalibrationConfig(esc_levels=(0.2, 0.4), servo_levels=(-1.0, -0.5, 0.0, 0.5, 1.0), settle_s=1.0)
    _, result = run_on_mock(config, plant="dbm")
    assert_allclose(result.servo.steer_max, 0.35, rtol=0.002)
    assert abs(result.servo.neutral_us - 1530.0) < 0.2


def test_the_yaml_block_loads_back_as_the_suggested_actuation(road_run, tmp_path):
    run, result = road_run
    files = run.save(tmp_path / "out")
    assert sorted(files) == sorted([CALIBRATION_YAML, CALIBRATION_PNG, SAMPLES_CSV])
    assert all(p.is_file() and p.stat().st_size > 0 for p in files.values())
    data = yaml.safe_load(files[CALIBRATION_YAML].read_text())
    block = data["/**"]["ros__parameters"]["actuation"]
    assert record_from_mapping(ActuationConfig, block) == suggested_actuation(result, NOMINAL)
    # every float field is written as a float (a ROS double parameter refuses an integer)
    assert isinstance(block["servo"]["pulses"]["min_us"], float)
    assert files[CALIBRATION_YAML].read_text().startswith("# OptCar ESC/servo calibration")
    rows = files[SAMPLES_CSV].read_text().splitlines()
    assert rows[0] == "t,v_long,yaw_rate,hold,kind,level,esc_us,servo_us,steady" and len(rows) == len(run.samples) + 1
    assert sum(r.endswith(",1") for r in rows[1:]) == sum(h.samples for h in result.holds)
    assert actuation_yaml(NOMINAL, comments=["a", ""]).startswith("# a\n#\n/**:\n")


def test_too_short_holds_are_warned_about():
    # 1 s holds: the last 0.5 s starts while the speed still climbs (~35 % short at 0.5 s on the plant)
    short = CalibrationConfig(esc_levels=(0.2, 0.4), servo_levels=(-1.0, 1.0), hold_s=1.0, settle_s=1.0)
    _, result = run_on_mock(short)
    text = "\n".join(result.warnings)
    assert "esc +0.20: v_long changed by +" in text and "speed not settled, lengthen hold_s" in text
    assert result.esc is not None  # still a fit, with the warning
    # 0.3 s holds: 0.15 s of steady window is 7-8 samples at 50 Hz, fewer than min_samples 10
    shorter = CalibrationConfig(esc_levels=(0.2, 0.4), servo_levels=(-1.0, 1.0), hold_s=0.3, settle_s=0.5)
    _, result = run_on_mock(shorter)
    assert sum("fewer than min_samples 10" in w for w in result.warnings) == 4
    assert result.esc is None and result.servo is None


# --------------------------------------------------------------------------- the session


def test_run_events_decimation_and_neutral_after_the_end():
    config = CalibrationConfig(esc_levels=(0.2,), servo_levels=(0.0,), hold_s=1.0, settle_s=0.5)
    run = CalibrationRun(config, NOMINAL, period=0.02)
    assert run.state == "waiting" and run.duration == 3.5
    first = run.update(100.0, 0.0, 0.0)  # the first stamp is t = 0
    assert first.event == "started" and first.pulses == (1500.0, 1500.0) and run.t0 == 100.0
    assert run.update(100.01, 0.0, 0.0).pulses is None  # 100 Hz odometry: one write per 20 ms period
    assert run.update(100.02, 0.0, 0.0).pulses == (1500.0, 1500.0)
    step = run.update(100.5, 0.0, 0.0)
    assert step.event == "hold" and step.hold == 1 and step.pulses == (1600.0, 1500.0)
    end = run.update(103.5, 0.0, 0.0)
    assert end.event == "finished" and end.pulses == (1500.0, 1500.0) and run.state == "done"
    assert run.update(104.0, 1.0, 0.0).pulses == (1500.0, 1500.0) and len(run.samples) == 5  # not recorded
    with pytest.raises(ValueError, match="nothing to save"):
        run.save("unused")


def test_an_aborted_run_goes_neutral_and_writes_no_calibration_yaml(tmp_path):
    config = CalibrationConfig(esc_levels=(0.2,), servo_levels=(0.0,), hold_s=1.0, settle_s=0.5)
    run = CalibrationRun(config, NOMINAL)
    for k in range(40):
        run.update(0.02 * k, 0.5, 0.0)
    assert run.running and run.update(0.8, 0.5, 0.0).pulses == (1600.0, 1500.0)
    result = run.abort("no fresh state for 0.1 s")
    assert run.state == "aborted" and result.warnings[0] == "aborted: no fresh state for 0.1 s"
    assert run.update(0.82, 0.5, 0.0).pulses == (1500.0, 1500.0)  # stays neutral: no resume
    files = run.save(tmp_path)
    assert sorted(files) == sorted([SAMPLES_CSV, CALIBRATION_PNG]) and not (tmp_path / CALIBRATION_YAML).exists()
    assert len((tmp_path / SAMPLES_CSV).read_text().splitlines()) == 42


def test_calibration_pulses_keep_the_slew_limits_and_reach_each_level():
    """50 Hz odometry: the ESC moves at most slew_us_per_s * 0.02 s = 4000 * 0.02 = 80 us a write, so the
    0.4 level (1500 + 0.4 * 500 = 1700 us) is reached after ceil(200 / 80) = 3 writes, well inside the hold."""
    config = CalibrationConfig(esc_levels=(0.4,), servo_levels=(1.0,), hold_s=1.0, settle_s=0.5)
    run = CalibrationRun(config, NOMINAL, period=0.02)
    sent = [run.update(0.02 * k, 0.0, 0.0).pulses for k in range(int(run.duration / 0.02))]
    esc, servo = np.array([p.esc_us for p in sent]), np.array([p.servo_us for p in sent])
    assert np.abs(np.diff(esc)).max() <= 4000.0 * 0.02 + 1e-9
    assert np.abs(np.diff(servo)).max() <= 6000.0 * 0.02 + 1e-9
    ramp = esc[25:29]  # the ESC hold starts at t = 0.5 s
    assert_allclose(ramp, [1580.0, 1660.0, 1700.0, 1700.0])
    assert esc.max() == 1700.0 and servo.max() == 1900.0  # each level is reached and held


def test_a_reversed_servo_is_fitted_and_suggests_reversed_not_an_error():
    plan = calibration_plan(CLEAN, NOMINAL)
    ideal = synthetic_samples(plan, CLEAN)
    # the same servo mounted the other way round: every angle (yaw rate) mirrored
    samples = [s._replace(yaw_rate=-s.yaw_rate) if plan[s.hold].kind == "servo" else s for s in ideal]
    result = fit_calibration(samples, plan, NOMINAL, CLEAN)
    assert result.warnings == ()
    s = result.servo
    # mirrored about the same straight-ahead pulse (1520 us) with the same |steer_max| 0.38 rad
    assert s.reversed and abs(s.neutral_us - 1520.0) <= 0.01
    assert_allclose(s.steer_max, 0.38, rtol=1e-4)
    suggested = suggested_actuation(result, NOMINAL)
    assert suggested.servo.reversed and suggested.servo.steer_max == 0.38
    # the suggested map gives back the measured angle: angle -0.38 rad (full right mirrored) at 1900 us
    assert_allclose(suggested.servo.to_us(-0.38), 1900.0)


def test_a_reversed_esc_is_named_in_the_warning():
    plan = calibration_plan(CLEAN, NOMINAL)
    samples = [s._replace(v_long=-s.v_long) if plan[s.hold].kind == "esc" else s
               for s in synthetic_samples(plan, CLEAN)]
    text = "\n".join(fit_calibration(samples, plan, NOMINAL, CLEAN).warnings)
    assert "esc forward: the car moved the other way at every forward level: a reversed ESC? " \
           "(actuation.esc.reversed: true)" in text
