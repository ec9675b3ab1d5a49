import dataclasses

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp

from optcar_core.config import ConfigError
from optcar_core.dynamics import dbm
from optcar_core.state import STATE_DIM, yaw_of

TARGET = dbm.load_params("target")


def simple_params(**changes):
    # Round numbers so that the steady states below can be derived by hand.
    base = dict(mass=10.0, yaw_inertia=1.0, l_f=0.25, l_r=0.25, steer_max=0.4, wheel_speed_min=-2.0,
                wheel_speed_max=8.0, wheel_time_constant=0.2, drive_constant=10.0,
                cornering_stiffness_front=100.0, cornering_stiffness_rear=120.0,
                rolling_resistance=11.0, drag_coefficient=1.0)
    base.update(changes)
    return dbm.DBMParams(**base)


def simulate(x, u, params, seconds, dt=0.02):
    for _ in range(round(seconds / dt)):
        x = dbm.step(x, u, params, dt)
    return x


def test_straight_line_steady_state_balances_drive_against_rolling_and_drag():
    # Straight, steer 0: v_lat = r = 0 stay 0 and v_w -> d_w = 5. At steady state the total drive force
    # C_a (v_w - v) equals C_r + C_d v^2:  10 (5 - v) = 11 + v^2  ->  v^2 + 10 v - 39 = 0  ->  v = 3.
    # It starts rolling at 1 m/s: from rest the paper's front slip atan2(v_lat + r l_f, v_long) jumps to
    # pi as soon as an RK4 stage sees v_long < 0 (see test_slip_angle_forms_front_signed_rear_absolute).
    x0 = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0])
    x = simulate(x0, np.array([5.0, 0.0]), simple_params(), seconds=30.0)
    assert_allclose(x[3], 3.0, atol=1e-6)
    assert_allclose(x[6], 5.0, atol=1e-6)
    assert_allclose(x[[1, 2, 4, 5]], 0.0, atol=1e-12)


def test_derivative_by_hand():
    # v_long = 2, v_lat = r = 0, v_w = 2 (no drive force), steer = 0.1 rad, yaw = 0:
    #   alpha_f = 0.1 - atan2(0, 2) = 0.1, alpha_r = 0, F_f = 100 * 0.1 = 10 N
    #   F_long = -F_f sin(0.1) - C_r - C_d 2^2 = -0.99833 - 11 - 4 = -15.99833 -> dv_long = -1.599833
    #   F_lat = F_f cos(0.1) = 9.95004 -> dv_lat = 0.995004 - v_long r = 0.995004
    #   tau = F_f l_f cos(0.1) = 2.48751 -> dr = 2.48751;  dv_w = (3 - 2) / 0.2 = 5
    x = np.array([0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 2.0])
    xdot = dbm.derivatives(x, np.array([3.0, 0.1]), simple_params())
    expected = [2.0, 0.0, 0.0, -1.5998334, 0.9950042, 2.4875104, 5.0]
    assert_allclose(xdot, expected, rtol=1e-6)


def test_input_clamps():
    p = simple_params()
    x = np.array([0.0, 0.0, 0.3, 3.0, 0.1, 0.2, 3.0])
    assert_allclose(dbm.step(x, np.array([100.0, 2.0]), p, 0.02),
                    dbm.step(x, np.array([8.0, 0.4]), p, 0.02), rtol=0, atol=0)
    assert_allclose(dbm.step(x, np.array([-100.0, -2.0]), p, 0.02),
                    dbm.step(x, np.array([-2.0, -0.4]), p, 0.02), rtol=0, atol=0)
    # The wheel speed settles at the clamped command, not at the raw one.
    assert_allclose(simulate(np.zeros(7), np.array([50.0, 0.0]), p, 10.0)[6], 8.0, atol=1e-6)


def test_slip_angle_forms_front_signed_rear_absolute():
    # Reversing at v_long = -1 with a tiny v_lat = 1e-3 and r = 0, steer 0:
    #   front: alpha_f = -atan2(1e-3, -1) = -(pi - 1e-3)  (uses v_long as written)
    #   rear:  alpha_r = -atan2(1e-3, |-1|) = -1e-3
    # dv_lat = (C_tf alpha_f + C_tr alpha_r) / m   (no drive: v_w = v_long; cos 0 = 1; v_long r = 0)
    p = simple_params(rolling_resistance=0.0, drag_coefficient=0.0)
    x = np.array([0.0, 0.0, 0.0, -1.0, 1e-3, 0.0, -1.0])
    xdot = dbm.derivatives(x, np.array([-1.0, 0.0]), p)
    alpha_f = -(np.pi - np.arctan(1e-3))
    alpha_r = -np.arctan(1e-3)
    assert_allclose(xdot[4], (100.0 * alpha_f + 120.0 * alpha_r) / 10.0, rtol=1e-12)


def test_rk4_is_fourth_order_against_a_tight_ode_solution():
    # One RK4 step has local error O(dt^5): halving dt divides it by about 2^5 = 32 (Euler: 4, midpoint: 8).
    x0 = np.array([1.0, -2.0, 0.4, 3.0, 0.2, 0.5, 3.5])
    u = np.array([5.0, 0.2])

    def local_error(dt):
        exact = solve_ivp(lambda t, x: dbm.derivatives(x, u, TARGET), (0.0, dt), x0,
                          method="DOP853", rtol=1e-13, atol=1e-13).y[:, -1]
        return np.linalg.norm(dbm.step(x0, u, TARGET, dt) - exact)

    e1, e2 = local_error(0.02), local_error(0.01)
    assert e1 < 1e-3
    assert 20.0 < e1 / e2 < 45.0


def random_batch(rng, n):
    return np.stack([rng.normal(0, 5, n), rng.normal(0, 5, n), rng.uniform(-np.pi, np.pi, n),
                     rng.uniform(-1, 7, n), rng.normal(0, 0.5, n), rng.normal(0, 1, n),
                     rng.uniform(-1, 8, n)], -1), np.stack([rng.uniform(-3, 9, n), rng.uniform(-0.6, 0.6, n)], -1)


def test_numpy_and_torch_agree():
    x, u = random_batch(np.random.default_rng(0), 256)
    out_np = dbm.rollout(x, np.repeat(u[:, None], 10, axis=1), TARGET, 0.02)
    out_t = dbm.rollout(torch.from_numpy(x), torch.from_numpy(u)[:, None].expand(-1, 10, -1), TARGET, 0.02)
    assert isinstance(out_t, torch.Tensor) and out_t.dtype == torch.float64
    assert_allclose(out_t.numpy(), out_np, rtol=1e-12, atol=1e-12)
    out_f32 = dbm.step(torch.from_numpy(x).float(), torch.from_numpy(u).float(), TARGET, 0.02)
    assert out_f32.dtype == torch.float32
    assert_allclose(out_f32.numpy(), dbm.step(x, u, TARGET, 0.02), rtol=1e-4, atol=1e-4)


def test_batched_params_are_one_vehicle_per_row():
    rng = np.random.default_rng(1)
    x, u = random_batch(rng, 5)
    masses = np.array([8.0, 10.0, 12.0, 14.0, 16.0])
    stiff = rng.uniform(200, 600, 5)
    batched = TARGET.replace(mass=masses, cornering_stiffness_front=stiff)
    out = dbm.step(x, u, batched, 0.02)
    for i in range(5):
        single = TARGET.replace(mass=float(masses[i]), cornering_stiffness_front=float(stiff[i]))
        assert_allclose(out[i], dbm.step(x[i], u[i], single, 0.02), rtol=1e-12)
    # The same batch as tensors, converted once for the hot path.
    xt = torch.from_numpy(x)
    assert_allclose(dbm.step(xt, torch.from_numpy(u), batched.as_arrays(xt), 0.02).numpy(), out, rtol=1e-12)


@pytest.mark.parametrize("field", ["mass", "yaw_inertia", "l_f", "l_r", "wheel_time_constant"])
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_non_positive_parameters_are_rejected_by_name(field, value):
    with pytest.raises(ValueError, match=field):
        TARGET.replace(**{field: value})
    with pytest.raises(ValueError, match=field):
        TARGET.replace(**{field: np.array([1.0, value])})


def test_yaml_round_trip_and_errors(tmp_path):
    path = tmp_path / "car.yaml"
    changed = TARGET.replace(mass=13.5, drag_coefficient=0.2)
    dbm.save_params(changed, path, header="identified on road")
    assert path.read_text().startswith("# identified on road\n")
    assert dbm.load_params(path) == changed
    assert set(dbm.PARAM_SOURCES) == {f.name for f in dataclasses.fields(dbm.DBMParams)}

    path.write_text(path.read_text().replace("mass:", "mas:"))
    with pytest.raises(ConfigError, match=r"car\.yaml.*mas\b"):
        dbm.load_params(path)
    path.write_text("mass: heavy\n")
    with pytest.raises(ConfigError, match=r"car\.yaml.*missing"):
        dbm.load_params(path)
    bad = {f.name: getattr(TARGET, f.name) for f in dataclasses.fields(dbm.DBMParams)} | {"mass": "heavy"}
    import yaml
    path.write_text(yaml.safe_dump(bad))
    with pytest.raises(ConfigError, match=r"car\.yaml.*'mass'.*number"):
        dbm.load_params(path)
    with pytest.raises(ConfigError, match="target"):
        dbm.load_params("no_such_car")


def test_an_identified_delay_travels_beside_the_parameters(tmp_path):
    path = tmp_path / "road.yaml"
    changed = TARGET.replace(cornering_stiffness_front=369.0)
    dbm.save_params(changed, path, header="identified on road", delay_steps=5)
    assert dbm.load_identified(path) == (changed, 5, None)
    assert dbm.load_params(path) == changed  # the DBM itself has no delay: read past it
    dbm.save_params(changed, path)
    assert dbm.load_identified(path) == (changed, None, None)  # a file from before delays were identified
    for bad in ("-1", "2.5", "true", "four"):
        path.write_text(path.read_text().split(dbm.DELAY_KEY)[0] + f"{dbm.DELAY_KEY}: {bad}\n")
        with pytest.raises(ConfigError, match=rf"road\.yaml: field '{dbm.DELAY_KEY}' must be an integer >= 0"):
            dbm.load_params(path)
    with pytest.raises(ValueError, match="delay_steps"):
        dbm.save_params(changed, path, delay_steps=-2)


def test_the_data_envelope_travels_beside_the_parameters(tmp_path):
    path = tmp_path / "grass.yaml"
    dbm.save_params(TARGET, path, delay_steps=6, lateral_envelope=4.25)
    assert dbm.load_identified(path) == (TARGET, 6, 4.25)
    dbm.save_params(TARGET, path, lateral_envelope=3)  # an envelope without a delay
    assert dbm.load_identified(path) == (TARGET, None, 3.0)
    assert dbm.load_params(path) == TARGET
    for bad in ("0", "-1.5", ".inf", "true", "high"):
        path.write_text(path.read_text().split(dbm.ENVELOPE_KEY)[0] + f"{dbm.ENVELOPE_KEY}: {bad}\n")
        with pytest.raises(ConfigError, match=rf"grass\.yaml: field '{dbm.ENVELOPE_KEY}' must be a positive number"):
            dbm.load_identified(path)
    for bad in (0.0, -2.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="lateral_envelope"):
            dbm.save_params(TARGET, path, lateral_envelope=bad)


def test_state13_export():
    x = np.array([[1.0, 2.0, 0.7, 3.0, -0.2, 0.4, 3.1]])
    s = dbm.to_state13(x)
    assert s.shape == (1, STATE_DIM)
    assert_allclose(s[0, [0, 1, 2]], [1.0, 2.0, 0.0])
    assert_allclose(s[0, 3:7], [0.0, 0.0, np.sin(0.35), np.cos(0.35)])
    assert_allclose(s[0, 7:], [3.0, -0.2, 0.0, 0.0, 0.0, 0.4])
    assert_allclose(yaw_of(s), [0.7])
    assert_allclose(dbm.from_state13(s, v_w=3.1), x)
    assert_allclose(dbm.from_state13(s)[0, 6], 3.0)


def test_at_rest_with_zero_command_stays_at_rest():
    x = simulate(np.zeros(7), np.zeros(2), TARGET, 5.0)
    assert_allclose(x, 0.0, atol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu_with_per_vehicle_parameters():
    x, u = random_batch(np.random.default_rng(4), 64)
    batched = TARGET.replace(mass=np.linspace(8.0, 16.0, 64))
    xc = torch.from_numpy(x).cuda()
    out = dbm.step(xc, torch.from_numpy(u).cuda(), batched.as_arrays(xc), 0.02)
    assert out.device.type == "cuda"
    assert_allclose(out.cpu().numpy(), dbm.step(x, u, batched, 0.02), rtol=1e-12, atol=1e-12)


def test_delayed_commands_hold_the_first_and_shift_the_rest():
    # 5 steps of commands a_0..a_4 acting 2 steps late: in effect a_0, a_0, a_0, a_1, a_2.
    a = np.arange(10.0).reshape(5, 2)
    np.testing.assert_array_equal(dbm.delayed_commands(a, 2), a[[0, 0, 0, 1, 2]])
    assert dbm.delayed_commands(a, 0) is a
    for bad in (-1, 5, 1.5):
        with pytest.raises(ValueError, match=r"delay must be an integer in \[0, 5\) steps"):
            dbm.delayed_commands(a, bad)
