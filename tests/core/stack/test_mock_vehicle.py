import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from optcar_core.config import Bounds, ConfigError, field_bounds
from optcar_core.control.pwm import ActuationConfig, EscMap, PDVelocityGains, PulseRange, PwmController, ServoMap
from optcar_core.reference import ReferencePath
from optcar_core.stack.mock_vehicle import MockVehicle, MockVehicleConfig, load_mock_vehicle_config
from optcar_core.state import PX, PY, VX, yaw_of

START = ReferencePath.figure8(amplitude=8.3).start_pose()  # (8.3, 0), heading +pi/2


def drive(vehicle, esc_us, servo_us, steps):
    vehicle.apply_pulses(esc_us, servo_us)
    return [vehicle.advance() for _ in range(steps)]


@pytest.mark.parametrize("plant", ["plant", "dbm"])
def test_neutral_pulses_keep_the_car_at_rest_at_the_start_pose(plant):
    car = MockVehicle(MockVehicleConfig(plant=plant))
    drive(car, 1500.0, 1500.0, 50)
    s = car.true_state
    assert_allclose(car.time, 1.0)
    assert_allclose([s[PX], s[PY], float(yaw_of(s))], [8.3, 0.0, math.pi / 2], atol=1e-9)
    assert_allclose(s[7:], 0.0, atol=1e-9)
    assert len(car.trajectory) == 51 and car.trajectory[-1][0] == pytest.approx(1.0)


@pytest.mark.parametrize("plant", ["plant", "dbm"])
def test_full_throttle_accelerates_along_the_start_heading(plant):
    car = MockVehicle(MockVehicleConfig(plant=plant))
    # 2000 us is full forward effort: d_w = 1 * v_full = 8 m/s
    drive(car, 2000.0, 1500.0, 1)
    assert_allclose(car.command, [8.0, 0.0])
    drive(car, 2000.0, 1500.0, 49)
    speeds = np.array([s[VX] for _, s in car.trajectory])
    assert np.all(np.diff(speeds[5:]) > 0.0) and speeds[-1] > 2.0
    s = car.true_state
    assert s[PY] > 1.0 and abs(s[PX] - 8.3) < 1e-3  # straight up +y from (8.3, 0)


def test_non_finite_pulses_are_neutral():
    car = MockVehicle(MockVehicleConfig())
    drive(car, math.nan, math.inf, 10)
    assert_allclose(car.command, [0.0, 0.0])
    assert_allclose(car.true_state[VX], 0.0, atol=1e-12)


@pytest.mark.parametrize("rate, per_step", [(50.0, 1), (100.0, 2), (200.0, 4)])
def test_odometry_rate_gives_samples_on_its_grid(rate, per_step):
    car = MockVehicle(MockVehicleConfig(odom_rate_hz=rate))
    first = car.initial_odometry()
    assert [o.stamp for o in first] == [0.0]
    car.apply_pulses(1800.0, 1600.0)
    for n in range(5):
        out = car.advance()
        # control step n delivers samples k = n r + 1 .. (n + 1) r, stamped k / rate
        assert_allclose([o.stamp for o in out], (n * per_step + np.arange(1, per_step + 1)) / rate)
    assert_allclose(out[-1].state, car.true_state)  # the last sample is the state now (no latency, no noise)
    assert_allclose(car.time, 0.1)


def test_the_physics_on_the_control_grid_does_not_depend_on_the_odometry_rate():
    cars = {rate: MockVehicle(MockVehicleConfig(odom_rate_hz=rate)) for rate in (50.0, 100.0, 200.0)}
    for car in cars.values():
        drive(car, 1850.0, 1650.0, 60)
    # 50 Hz (2 RK4 sub-steps of 10 ms) and 100 Hz (1 of 10 ms) integrate with the same steps and delay
    assert_allclose(cars[100.0].true_state, cars[50.0].true_state, atol=1e-9)
    # 200 Hz integrates with 5 ms steps: close, not identical
    assert_allclose(cars[200.0].true_state, cars[50.0].true_state, atol=1e-3)
    assert not np.array_equal(cars[200.0].true_state, cars[50.0].true_state)


@pytest.mark.parametrize("rate, latency, lag", [(50.0, 0.04, 2), (100.0, 0.01, 1), (200.0, 0.015, 3)])
def test_latency_delays_samples_by_whole_periods(rate, latency, lag):
    prompt = MockVehicle(MockVehicleConfig(odom_rate_hz=rate))
    late = MockVehicle(MockVehicleConfig(odom_rate_hz=rate, latency=latency))
    assert late.initial_odometry() == []
    sent = list(prompt.initial_odometry())
    got = []
    for _ in range(8):
        for car in (prompt, late):
            car.apply_pulses(1900.0, 1400.0)
        sent += prompt.advance()
        got += late.advance()
    # sample k is delivered at (k + lag) / rate: after 8 steps of r samples, 8 r + 1 - lag have arrived
    r = round(0.02 * rate)
    assert len(got) == 8 * r + 1 - lag
    for a, b in zip(got, sent):
        assert a.stamp == b.stamp
        assert_allclose(a.state, b.state)
    assert_allclose(got[-1].stamp, late.time - latency)


def test_inversion_matches_the_pwm_chain():
    # An asymmetric calibration, to see that the vehicle inverts with its own config.actuation
    actuation = ActuationConfig(esc=EscMap(pulses=PulseRange(1520.0, 1200.0, 1900.0)),
                                servo=ServoMap(pulses=PulseRange(1480.0, 1100.0, 1900.0), steer_max=0.4),
                                gains=PDVelocityGains(kp=0.15))
    car = MockVehicle(MockVehicleConfig(actuation=actuation))
    pwm = PwmController(actuation)
    for _ in range(20):  # past the slew limits
        pulses = pwm.update(3.0, 0.2, 0.0, 0.02)
    car.apply_pulses(*pulses)
    # steer 0.2 of 0.4 -> 1480 + 0.5 * 420 = 1690 us; effort 3/8 + 0.15 * 3 = 0.825 -> d_w = 0.825 * 8 = 6.6 m/s
    assert_allclose(pulses.servo_us, 1690.0)
    assert_allclose(car.command, [6.6, 0.2], atol=1e-9)
    drive(car, *pulses, 50)
    assert float(yaw_of(car.true_state)) > math.pi / 2 + 0.2  # steering left turns left


def test_noise_is_seeded_and_leaves_the_truth_alone():
    def run(**kw):
        car = MockVehicle(MockVehicleConfig(**kw))
        out = list(car.initial_odometry())
        for _ in range(5):
            out += drive(car, 1800.0, 1550.0, 1)[0]
        return car, np.array([o.state for o in out])

    clean_car, clean = run()
    car_a, a = run(noise=True, seed=3)
    _, b = run(noise=True, seed=3)
    _, c = run(noise=True, seed=4)
    assert_allclose(a, b, rtol=0, atol=0)
    assert not np.allclose(a, c)
    assert_allclose(car_a.true_state, clean_car.true_state)
    # position noise of 1 cm: the error is of that order, never zero
    err = np.abs(a[:, :3] - clean[:, :3])
    assert 1e-4 < err.mean() < 0.05
    assert_allclose(np.linalg.norm(a[:, 3:7], axis=1), 1.0, atol=1e-9)


def test_start_pose_amplitude_follows_the_terrain():
    assert_allclose(MockVehicle(MockVehicleConfig(terrain="wet_grass_slope")).true_state[:2], [15.0, 0.0], atol=1e-12)
    assert_allclose(MockVehicle(MockVehicleConfig(amplitude=5.0)).true_state[:2], [5.0, 0.0], atol=1e-12)
    assert_allclose(MockVehicle(MockVehicleConfig()).true_state[:2], [START.x, START.y])
    # Laid like the controller's reference.origin/yaw: (A, 0) turned by +pi/2 is (0, A), moved by
    # (2, -1) it is (2, A - 1).
    moved = MockVehicle(MockVehicleConfig(origin=(2.0, -1.0), yaw=math.pi / 2)).start_pose
    assert_allclose([moved.x, moved.y], [2.0, 8.3 - 1.0], atol=1e-12)
    assert abs(moved.yaw - math.pi) < 1e-12  # heading +pi/2, turned by +pi/2


@pytest.mark.parametrize("kwargs, field", [
    ({"odom_rate_hz": 75.0}, "odom_rate_hz"),
    ({"latency": 0.015}, "latency"),
    ({"plant": "kart"}, "plant"),
    ({"yaw": float("nan")}, "yaw"),
    ({"origin": (0.0, float("inf"))}, "origin"),
    ({"seed": -1}, "seed"),
    ({"noise_std": (0.1, 0.1, 0.1)}, "noise_std"),
])
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=f"MockVehicleConfig.{field}"):
        MockVehicleConfig(**kwargs)


@pytest.mark.parametrize("kwargs, message", [
    ({"odom_rate_hz": 2000.0}, "MockVehicleConfig.odom_rate_hz must be a number in [1, 1000], got 2000.0"),
    ({"amplitude": 0.05}, "MockVehicleConfig.amplitude must be a number in [0.1, 1000], got 0.05"),
    ({"seed": 2**31}, "MockVehicleConfig.seed must be an integer in [0, 2.14748e+09], got 2147483648"),
    ({"latency": -0.02}, "MockVehicleConfig.latency must be a number in [0, 1], got -0.02"),
])
def test_a_number_out_of_its_bounds_names_the_field_the_range_and_the_value(kwargs, message):
    with pytest.raises(ValueError) as info:
        MockVehicleConfig(**kwargs)
    assert str(info.value) == message


def test_the_bounds_are_the_ranges_the_node_declared_before():
    # mock_vehicle's former RANGES, but amplitude: (0.0, 1000.0) there, 0.0 being the "none" sentinel; the record
    # refused 0 and takes [0.1, 1000] as the controller's reference.amplitude (params widens the ROS range to 0.0)
    was = {"dt": (0.001, 1.0), "odom_rate_hz": (1.0, 1000.0), "latency": (0.0, 1.0), "seed": (0, 2**31 - 1),
           "amplitude": (0.1, 1000.0), "yaw": (-2.0 * math.pi, 2.0 * math.pi)}
    bounds = field_bounds(MockVehicleConfig)
    assert {name: b for name, b in bounds.items() if not name.startswith("actuation.")} == \
        {name: Bounds(lo, hi) for name, (lo, hi) in was.items()}
    assert MockVehicleConfig(amplitude=None).amplitude is None


def test_load_from_a_mapping_and_a_file(tmp_path):
    cfg = load_mock_vehicle_config({"plant": "dbm", "odom_rate_hz": 100, "actuation": {"servo": {"steer_max": 0.35}}})
    assert cfg.plant == "dbm" and cfg.samples_per_step == 2 and cfg.actuation.servo.steer_max == 0.35
    with pytest.raises(ConfigError, match="unknown field.*odom_rate"):
        load_mock_vehicle_config({"odom_rate": 100})
    path = tmp_path / "mock.yaml"
    path.write_text("terrain: vegetation_dirt\nlatency: 0.04\n")
    cfg = load_mock_vehicle_config(path)
    assert cfg.terrain == "vegetation_dirt" and cfg.latency_samples == 2
    with pytest.raises(ValueError, match="unknown terrain preset"):
        MockVehicle(MockVehicleConfig(terrain="moon"))
