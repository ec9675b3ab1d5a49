import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from numpy.testing import assert_allclose
from scipy.optimize import brentq

from optcar_core.dynamics import dbm, plant as P
from optcar_core.dynamics.terrain import (
    FrictionPatch,
    Slope,
    Terrain,
    load_terrain,
    save_terrain,
    surface_at,
    terrain_presets,
)
from optcar_core.state import STATE_DIM, yaw_of

G = P.GRAVITY
DT = 0.02
VEH = P.PlantParams()
ROAD = load_terrain("road")
GRASS = load_terrain("wet_grass_slope")
FLAT = Terrain(name="flat", mu=1.0)


def simulate(x, u, terrain, seconds, vehicle=VEH):
    n = round(seconds / DT)
    actions = np.broadcast_to(np.asarray(u, dtype=float), x.shape[:-1] + (n, 2))
    return P.rollout(x, actions, vehicle, terrain, DT)


def random_actions(rng, batch, n, hold=10):
    # Aggressive piecewise-constant commands: full range of speed and steering, changed every `hold` steps.
    d_w = np.repeat(rng.uniform(-2.0, 8.0, (batch, n // hold)), hold, 1)
    steer = np.repeat(rng.uniform(-0.41, 0.41, (batch, n // hold)), hold, 1)
    return np.stack([d_w, steer], -1)


# --- parameters and their DBM counterpart ----------------------------------------------------------


def test_defaults_match_the_dbm_target_vehicle():
    # Same car as dynamics/vehicles/target.yaml; the tire B factors give its cornering stiffnesses on a
    # mu = 1 road: B C F_z0 with F_z0 = m g l_r / L = 12 * 9.80665 / 2 = 58.84 N:
    # 4.856 * 1.4 * 58.84 = 400.0 and 5.463 * 1.4 * 58.84 = 450.0 N/rad. C_r = c_rr m g = 0.051 * 117.68 = 6.0 N.
    target = dbm.load_params("target")
    lin = P.linearised_dbm_params(VEH, ROAD)
    for field in dataclasses.fields(dbm.DBMParams):
        assert_allclose(getattr(lin, field.name), getattr(target, field.name), rtol=1e-3, err_msg=field.name)


def test_linearised_dbm_params_include_the_cart_and_the_slope():
    # Cart: m + m_c = 18 kg, I + m_c l_h^2 = 0.8425 + 6 * 0.55^2 = 2.6575. Tongue load W_h = 0.15 * 6 * g
    # = 8.826 N; front axle load (l_r m g - (l_h - l_r) W_h) / L = (0.27 * 117.68 - 0.28 * 8.826) / 0.54
    # = 54.264 N; rear = 117.68 + 8.826 - 54.264 = 72.242 N. C_r = 0.051 * 126.506 + 0.04 * 0.85 * 6 g.
    cart = load_terrain("cart_pulling")
    lin = P.linearised_dbm_params(VEH, cart)
    mg = 12 * G
    w_h = 0.15 * 6 * G
    fz_f = (0.27 * mg - 0.28 * w_h) / 0.54
    fz_r = mg + w_h - fz_f
    assert_allclose([lin.mass, lin.yaw_inertia], [18.0, 0.8425 + 6 * 0.55**2])
    assert_allclose(lin.cornering_stiffness_front, 4.856 * 1.4 * fz_f)
    assert_allclose(lin.cornering_stiffness_rear, 5.463 * 1.4 * fz_r)
    assert_allclose(lin.rolling_resistance, 0.051 * (mg + w_h) + 0.04 * 0.85 * 6 * G)
    # Wet grass: loads scale with cos(grade), stiffness with the terrain's stiffness_scale 0.8.
    lin = P.linearised_dbm_params(VEH, GRASS)
    assert_allclose(lin.cornering_stiffness_front, 4.856 * 1.4 * 0.8 * 0.5 * mg * math.cos(0.0698))
    assert_allclose(lin.rolling_resistance, (0.051 + 0.03) * mg * math.cos(0.0698))


def test_params_validation_and_yaml_round_trip(tmp_path):
    with pytest.raises(ValueError, match="mass"):
        P.PlantParams(mass=-1.0)
    with pytest.raises(ValueError, match="delay_steps"):
        P.PlantParams(delay_steps=1.5)
    with pytest.raises(ValueError, match="tire_c_lat"):
        P.PlantParams(tire_c_lat=2.5)
    params = VEH.replace(mass=11.0, delay_steps=3)
    path = tmp_path / "car.yaml"
    P.save_plant_params(params, path)
    assert P.load_plant_params(path) == params
    path.write_text("mass: 11.0\nmas: 3\n")
    with pytest.raises(ValueError, match=r"car\.yaml.*mas"):
        P.load_plant_params(path)
    path.write_text("com_height: tall\n")
    with pytest.raises(ValueError, match=r"car\.yaml.*com_height"):
        P.load_plant_params(path)


# --- terrains -----------------------------------------------------------------------------------------


def test_presets_load_and_round_trip(tmp_path):
    assert set(terrain_presets()) >= {"road", "wet_grass_slope", "vegetation_dirt", "cart_pulling"}
    for name in terrain_presets():
        terrain = load_terrain(name)
        assert terrain.name == name
        save_terrain(terrain, tmp_path / f"{name}.yaml")
        assert load_terrain(tmp_path / f"{name}.yaml") == terrain
    veg = load_terrain("vegetation_dirt")
    lo, hi = veg.mu_range
    assert lo <= 0.35 and hi >= 0.9 and veg.rolling_resistance > 0.0
    assert GRASS.mu == pytest.approx(0.45) and 0.0 < GRASS.slope.grade < 0.1
    assert load_terrain("cart_pulling").cart is not None and ROAD.cart is None


def test_terrain_errors_name_the_file_and_field(tmp_path):
    with pytest.raises(ValueError, match="road.*wet_grass_slope"):
        load_terrain("moon")
    path = tmp_path / "bad.yaml"
    path.write_text("name: bad\nmu: high\n")
    with pytest.raises(ValueError, match=r"bad\.yaml.*'mu'"):
        load_terrain(path)
    path.write_text("name: bad\nmu: 0.5\nfriction: 1\n")
    with pytest.raises(ValueError, match=r"bad\.yaml.*friction"):
        load_terrain(path)
    path.write_text("name: bad\nmu: 0.5\npatches:\n  - {mu: 0.3, circle: [0, 0, 1], rect: [0, 0, 1, 1]}\n")
    with pytest.raises(ValueError, match=r"bad\.yaml.*patches.*exactly one"):
        load_terrain(path)
    path.write_text("name: bad\nmu: -0.5\n")
    with pytest.raises(ValueError, match=r"bad\.yaml.*mu must be positive"):
        load_terrain(path)
    with pytest.raises(ValueError, match="missing.yaml"):
        load_terrain(tmp_path / "missing.yaml")


def test_surface_changes_at_patch_boundaries_and_last_patch_wins():
    terrain = Terrain(name="t", mu=0.8, rolling_resistance=0.01, patches=(
        FrictionPatch(mu=0.3, circle=(0.0, 0.0, 1.0), rolling_resistance=0.2),
        FrictionPatch(mu=0.6, rect=(0.5, -1.0, 3.0, 1.0)),
    ))
    px = np.array([[0.0, 0.999, 1.001], [-0.7, 0.501, 2.99]])
    py = np.array([[0.0, 0.0, 0.0], [0.0, 0.999, 1.001]])
    s = surface_at(terrain, px, py)
    # (0,0): circle; (0.999,0): inside both, the rect is listed last; (1.001,0): rect only;
    # (-0.7,0): circle; (0.501,0.999): rect; (2.99,1.001): outside everything.
    assert_allclose(s.mu, [[0.3, 0.6, 0.6], [0.3, 0.6, 0.8]])
    assert_allclose(s.rolling_resistance, [[0.2, 0.2, 0.01], [0.2, 0.01, 0.01]])
    st_torch = surface_at(terrain, torch.as_tensor(px, dtype=torch.float32), torch.as_tensor(py, dtype=torch.float32))
    assert st_torch.mu.dtype == torch.float32
    assert_allclose(st_torch.mu.numpy(), s.mu, rtol=1e-6)


def test_braking_deceleration_follows_the_patch_under_each_axle():
    # Full braking (d_w = -2 m/s) at 5 m/s heading +x. Outside, mu = 1; in a rectangle x > 0, mu = 0.3.
    # Per axle the longitudinal force is at most mu F_z, so the deceleration is at most mu g (plus drag and
    # rolling resistance: (0.15 * 25 + 6) / 12 = 0.8 m/s^2).
    terrain = Terrain(name="t", mu=1.0, patches=(FrictionPatch(mu=0.3, rect=(0.0, -5.0, 100.0, 5.0)),))
    veh = VEH.replace(delay_steps=0)
    x0 = P.initial_state(veh, (2,), px=np.array([-30.0, 5.0]), v_long=5.0)
    xs = simulate(x0, [-2.0, 0.0], terrain, 0.6, veh)
    decel = -np.diff(xs[..., 3], axis=-1) / DT
    resist = (0.15 * 25 + 6.0) / 12.0
    assert decel[1].max() <= 0.3 * G + resist
    assert decel[0].max() > 0.6 * G          # the high-mu one brakes much harder
    f = P.forces(xs[1], veh, terrain)
    assert_allclose(f.mu_front, 0.3) and assert_allclose(f.mu_rear, 0.3)
    # Straddling the boundary: front axle (x = px + 0.27) on the patch, rear axle (px - 0.27) off it.
    f = P.forces(P.initial_state(veh, px=-0.1, v_long=3.0), veh, terrain)
    assert_allclose([f.mu_front, f.mu_rear], [0.3, 1.0])


# --- physics --------------------------------------------------------------------------------------------


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), terrain_name=st.sampled_from(["road", "wet_grass_slope", "vegetation_dirt"]))
def test_lateral_acceleration_never_exceeds_mu_g(seed, terrain_name):
    # The total tire force lies in the friction circle mu F_z per axle and the axle loads sum to m g cos(beta),
    # so |a_y| = |d(v_lat)/dt + v_long r| <= mu_max g cos(beta) + g sin(beta) (slope gravity). Aggressive
    # random steering and throttle at up to 7 m/s must reach the limit, never pass it.
    terrain = load_terrain(terrain_name)
    rng = np.random.default_rng(seed)
    batch, n = 48, 150
    x0 = P.initial_state(VEH, (batch,), v_long=rng.uniform(3.0, 7.0, batch), yaw=rng.uniform(-3, 3, batch))
    xs = P.rollout(x0, random_actions(rng, batch, n), VEH, terrain, DT)
    assert np.isfinite(xs).all()
    mu = terrain.mu_range[1]
    beta = terrain.slope.grade
    f = P.forces(xs, VEH, terrain)
    assert np.abs(f.tire_accel_lat).max() <= mu * G * math.cos(beta) * (1 + 1e-9)
    assert np.abs(f.tire_accel_lat).max() >= 0.8 * terrain.mu * G * math.cos(beta)
    # The same bound from the trajectory alone, by finite differences (10% margin for the discretisation).
    ay = np.diff(xs[..., 4], axis=-1) / DT + 0.5 * (xs[..., 1:, 3] * xs[..., 1:, 5] + xs[..., :-1, 3] * xs[..., :-1, 5])
    assert np.abs(ay).max() <= 1.1 * (mu * G * math.cos(beta) + G * math.sin(beta))
    # Friction circle per axle (tire_d = 1).
    axles = ((f.fx_front, f.fy_front, f.fz_front, f.mu_front), (f.fx_rear, f.fy_rear, f.fz_rear, f.mu_rear))
    for fx, fy, fz, mu_axle in axles:
        assert (np.hypot(fx, fy) <= mu_axle * fz * (1 + 1e-9) + 1e-9).all()


def test_load_transfer_balances_the_pitch_moment():
    # Launch with full throttle: rear axle gains load. Moment balance about the CoM with forces at the
    # ground: F_zf L = l_r m g - h (F_xf cos(steer) - F_yf sin(steer) + F_xr), F_zf + F_zr = m g.
    xs = simulate(P.initial_state(VEH), [8.0, 0.2], ROAD, 1.0)
    f = P.forces(xs, VEH, ROAD)
    steer = xs[..., 12]
    fx_body = f.fx_front * np.cos(steer) - f.fy_front * np.sin(steer) + f.fx_rear
    assert_allclose(f.fz_front * 0.54, 0.27 * 12 * G - 0.12 * fx_body, rtol=1e-9, atol=1e-9)
    assert_allclose(f.fz_front + f.fz_rear, 12 * G)
    assert (f.fz_rear[10:] - f.fz_front[10:] > 5.0).all()   # tens of N of drive force -> several N shifted


def test_rest_stays_at_rest_without_creep_or_nan():
    for name in ("road", "vegetation_dirt", "cart_pulling"):
        terrain = load_terrain(name)
        x0 = P.initial_state(VEH, (3,), px=np.array([0.0, 6.0, -11.0]), py=np.array([0.0, 5.0, 3.5]),
                             yaw=np.array([0.0, 1.0, -2.0]))
        xs = simulate(x0, [0.0, 0.0], terrain, 4.0)
        assert np.isfinite(xs).all()
        assert_allclose(xs[..., -1, :], x0, atol=1e-12, err_msg=name)
    xt = torch.zeros(2, P.state_dim(VEH), dtype=torch.float32)
    for _ in range(100):
        xt = P.step(xt, torch.zeros(2, 2), VEH, ROAD, DT)
    assert torch.equal(xt, torch.zeros_like(xt))


def test_full_throttle_from_rest_reaches_the_drive_balance():
    # Steady state at d_w = 8, steer 0: ESC set-point 8; motor force C_a (8 - v_w) = rolling + drag =
    # 6.0017 tanh(v / 0.05) + 0.15 v^2 = R(v); each axle pulls R/2 ~ F_z B_x C_x kappa (linear, F_z = 58.84 N
    # per axle, slips equal), so v_w = v + kappa sqrt(v^2 + 0.1^2) with kappa = R / (117.68 * 16).
    # The power limit 500 W allows 500 / 7.7 = 65 N > R: not active. Solve for v numerically.
    x = simulate(P.initial_state(VEH), [8.0, 0.0], ROAD, 25.0)[-1]
    assert np.isfinite(x).all()
    rolling = 0.051 * 12 * G

    def residual(v):
        resist = rolling * np.tanh(v / 0.05) + 0.15 * v * v
        kappa = resist / (12 * G * 16.0)
        return 25.0 * (8.0 - (v + kappa * np.sqrt(v * v + 0.01))) - resist

    v = brentq(residual, 5.0, 8.0)
    assert_allclose(x[3], v, rtol=2e-3)
    assert_allclose(x[[1, 2, 4, 5, 9, 10]], 0.0, atol=1e-12)


def test_slope_rolls_the_car_downhill_against_the_motor_brake():
    # Grade 0.1 rad rising towards +x, car facing uphill at rest, d_w = 0. The ESC holds the wheels at
    # zero speed only through its speed loop, so the car rolls back until C_a |v| balances the slope:
    # m g sin(0.1) - c_rr m g cos(0.1) = 11.753 - 5.972 = 5.781 N  ->  v = -5.781 / 25 = -0.231 m/s
    # (the tire slip adds < 0.2%).
    terrain = Terrain(name="slope", mu=1.0, slope=Slope(grade=0.1, uphill_heading=0.0))
    xs = simulate(P.initial_state(VEH), [0.0, 0.0], terrain, 8.0)
    assert np.isfinite(xs).all()
    assert (xs[50:, 3] < 0.0).all() and xs[-1, 0] < -1.0
    expected = -(12 * G * math.sin(0.1) - 0.051 * 12 * G * math.cos(0.1)) / 25.0
    assert_allclose(xs[-1, 3], expected, rtol=5e-3)
    # Facing downhill it rolls forwards at the same speed.
    xs = simulate(P.initial_state(VEH, yaw=math.pi), [0.0, 0.0], terrain, 8.0)
    assert_allclose(xs[-1, 3], -expected, rtol=5e-3)
    assert xs[-1, 0] < -1.0


def test_command_has_no_effect_until_the_delay_has_passed():
    # x_{j+1} = step(x_j, u_j). With D = 3 the command u_k is applied during step k + D, so the physical
    # states x_1 .. x_{k+D} are unchanged and x_{k+D+1} differs.
    k, delay = 5, 3
    veh = VEH.replace(delay_steps=delay)
    actions = np.tile([2.0, 0.0], (20, 1))
    changed = actions.copy()
    changed[k] = [6.0, 0.3]
    x0 = P.initial_state(veh, v_long=2.0)
    a = P.rollout(x0, actions, veh, ROAD, DT)[:, :P.CORE_DIM]
    b = P.rollout(x0, changed, veh, ROAD, DT)[:, :P.CORE_DIM]
    first_affected = k + delay  # index into the rollout: row j holds x_{j+1}
    assert_allclose(a[:first_affected], b[:first_affected], rtol=0, atol=0)
    assert np.abs(a[first_affected, 11:] - b[first_affected, 11:]).min() > 0.01   # ESC set-point and servo
    assert np.abs(a[first_affected + 1, 3] - b[first_affected + 1, 3]) > 1e-4     # then the speed
    # Without delay it acts in the same step.
    veh0 = VEH.replace(delay_steps=0)
    x0 = P.initial_state(veh0, v_long=2.0)
    a = P.rollout(x0, actions, veh0, ROAD, DT)
    b = P.rollout(x0, changed, veh0, ROAD, DT)
    assert_allclose(a[:k], b[:k], rtol=0, atol=0)
    assert np.abs(a[k, 11] - b[k, 11]) > 0.01


def test_cart_accelerates_and_turns_slower_than_the_bare_car():
    cart = load_terrain("cart_pulling")
    x0 = P.initial_state(VEH)
    bare = simulate(x0, [5.0, 0.0], ROAD, 1.5)
    towed = simulate(x0, [5.0, 0.0], cart, 1.5)
    # 6 kg more on 12 + 1 (drivetrain) kg; the drive force is the same speed-loop law, so speeds at 0.5 s are
    # roughly in the ratio of the masses (13 / 19 ~ 0.68) and stay lower until both settle.
    assert towed[24, 3] < 0.8 * bare[24, 3]
    assert (towed[5:, 3] < bare[5:, 3]).all()
    # Steering step at 3 m/s: the added yaw inertia m_c l_h^2 slows the yaw rate build-up.
    x0 = P.initial_state(VEH, v_long=3.0)
    bare = simulate(x0, [3.3, 0.3], ROAD, 0.3)
    towed = simulate(x0, [3.3, 0.3], cart, 0.3)
    assert towed[-1, 5] < 0.8 * bare[-1, 5]


# --- agreement with the DBM ----------------------------------------------------------------------------


def dbm_vs_plant(terrain, v0, steer, seconds, vehicle=VEH):
    """Final-position distance between the plant and the linearised DBM under the same commands.

    Both start cruising straight at v0 with d_w = v0 + (C_r + C_d v0^2) / C_a (the DBM's steady command);
    the DBM gets the commands delayed by the plant's delay_steps (a pure input shift)."""
    params = P.linearised_dbm_params(vehicle, terrain)
    n = round(seconds / DT)
    d_w = v0 + (params.rolling_resistance + params.drag_coefficient * v0**2) / params.drive_constant
    actions = np.tile([d_w, steer], (n, 1))
    delay = vehicle.delay_steps
    shifted = np.concatenate([np.tile([v0, 0.0], (delay, 1)), actions[:n - delay]]) if delay else actions
    xp = P.rollout(P.initial_state(vehicle, v_long=v0), actions, vehicle, terrain, DT)
    xd = dbm.rollout(np.array([0.0, 0.0, 0.0, v0, 0.0, 0.0, v0]), shifted, params, DT)
    return float(np.linalg.norm(xp[-1, :2] - xd[-1, :2])), xp, xd


def test_plant_agrees_with_the_linearised_dbm_at_low_speed_on_the_road():
    # 2 m/s, steer 0.1 rad for 4 s: about 8 m along a circle of radius ~5.5 m (a_y = 0.07 g, slip angles
    # < 0.02 rad, deep in the linear regime). What the DBM lacks still moves the plant by a little:
    # - the servo lag (50 ms) and the lateral tire relaxation (sigma_y / v = 75 ms) delay the yaw build-up
    #   by ~0.125 s, a heading lag of r * 0.125 = 0.045 rad, i.e. ~0.1-0.2 m sideways at the end of the arc;
    # - drive load transfer (h F_x / L ~ 1.5 N of 59 N) and the front-rear scrub of the spool drivetrain
    #   lower the yaw rate by ~1.5% (0.3636 vs 0.3691 rad/s), i.e. 0.02 rad of heading, ~0.1 m.
    # So 0.3 m (4% of the distance) bounds it; measured: 0.21 m, and 0.085 m without the servo lag.
    err, xp, xd = dbm_vs_plant(ROAD, 2.0, 0.1, 4.0)
    assert np.abs(np.diff(xp[:, :2], axis=0)).sum() > 7.0
    assert err < 0.3
    assert_allclose(xp[-1, 3], xd[-1, 3], rtol=0.02)     # speeds within 2%
    assert_allclose(xp[-1, 5], xd[-1, 5], rtol=0.03)     # yaw rates within 3%
    # Without the servo lag and the transport delay only tire relaxation, load transfer and scrub remain.
    bare = VEH.replace(delay_steps=0, steer_time_constant=0.0)
    err_bare, _, _ = dbm_vs_plant(ROAD, 2.0, 0.1, 4.0, bare)
    assert err_bare < 0.12


def test_plant_departs_from_the_dbm_at_high_speed_on_wet_grass():
    # 6 m/s with 0.3 rad of steer: the linear DBM turns at r ~ v steer / L ~ 3 rad/s, a_y ~ 18 m/s^2 = 1.8 g;
    # on mu = 0.45 the plant's tires saturate at 0.45 g and it runs wide (and the slope pulls it downhill),
    # so after 2 s the two are metres apart (measured: 10.3 m), versus 0.21 m in the low-speed road case.
    err, xp, xd = dbm_vs_plant(GRASS, 6.0, 0.3, 2.0)
    assert err > 5.0
    assert np.abs(xd[-1, 5]) > 2.0 * np.abs(xp[-1, 5])
    f = P.forces(xp, VEH, GRASS)
    assert np.abs(f.tire_accel_lat).max() <= 0.45 * G
    low, _, _ = dbm_vs_plant(ROAD, 2.0, 0.1, 4.0)
    assert err > 20.0 * low


# --- states, noise, backends ------------------------------------------------------------------------------


def test_initial_state_is_steady_and_exports_13d():
    x = P.initial_state(VEH, (4, 2), px=1.0, yaw=np.linspace(-3, 3, 8).reshape(4, 2), v_long=3.0, v_lat=0.1,
                        yaw_rate=0.2, steer=0.05)
    assert x.shape == (4, 2, P.state_dim(VEH)) == (4, 2, 17)
    # The slips start at their steady values: their derivatives vanish.
    xdot = P.derivatives(x, np.array([3.0, 0.05]), VEH, ROAD)
    assert_allclose(xdot[..., 7:13], 0.0, atol=1e-12)
    s13 = P.to_state13(x)
    assert s13.shape == (4, 2, STATE_DIM)
    assert_allclose(yaw_of(s13), x[..., 2], atol=1e-12)
    assert_allclose(s13[..., [7, 8, 12]], x[..., [3, 4, 5]])
    back = P.from_state13(s13, VEH, steer=0.05)
    assert_allclose(back, x, atol=1e-12)
    assert_allclose(P.to_dbm_state(x), x[..., :7])


def test_derivative_by_hand():
    # Cruising at v = 2 m/s, v_w = v_esc = 2, steer 0, no slip, except a rear lateral slip alpha_r = 0.01:
    #   d(alpha_r)/dt = (-(v_lat - r l_r) - d_r alpha_r) / sigma_y = -sqrt(4 + 0.01) * 0.01 / 0.15 = -0.133500
    #   damped slip 0.01 + 0.005 * (-0.133500) = 0.0093325; S = B_r * 0.0093325 = 5.463 * 0.0093325 = 0.050983
    #   F_yr / F_zr = sin(1.4 atan(S)) = 0.071255 (mu = 1, E = 0), F_zr = m g / 2 = 58.840 N -> 4.19262 N
    #   d(v_lat)/dt = 4.19262 / 12 = 0.349385; d(r)/dt = -0.27 * 4.19262 / 0.8425 = -1.343628
    #   d(v_long)/dt = -(c_rr m g tanh(2 / 0.05) + C_d 4) / m = -(6.00167 + 0.6) / 12 = -0.550139
    x = P.initial_state(VEH, v_long=2.0)
    x[10] = 0.01
    xdot = P.derivatives(x, np.array([2.0, 0.0]), VEH, ROAD)
    s = 5.463 * (0.01 - 0.005 * math.sqrt(4.01) * 0.01 / 0.15)
    f_yr = math.sin(1.4 * math.atan(s)) * 6 * G
    assert_allclose(xdot[:7], [2.0, 0.0, 0.0, -(0.051 * 12 * G * math.tanh(40.0) + 0.6) / 12, f_yr / 12,
                               -0.27 * f_yr / 0.8425, 0.0], rtol=1e-9, atol=1e-12)
    assert_allclose(xdot[[3, 4, 5]], [-0.550139, 0.349385, -1.343628], rtol=2e-6)
    assert_allclose(xdot[10], -math.sqrt(4.01) * 0.01 / 0.15, rtol=1e-12)


def test_tilted_export_puts_the_car_on_the_slope_plane():
    slope = GRASS.slope        # uphill +y, grade 0.0698
    x = P.initial_state(VEH, px=0.0, py=2.0, yaw=math.pi / 2, v_long=1.0)
    s13 = P.to_state13(x, slope=slope)
    beta = slope.grade
    # 2 m uphill in the plane -> 2 cos(beta) along +y and 2 sin(beta) up.
    assert_allclose(s13[:3], [0.0, 2 * math.cos(beta), 2 * math.sin(beta)], atol=1e-4)
    assert_allclose(np.linalg.norm(s13[3:7]), 1.0)
    # The car faces uphill: its body x-axis climbs at the grade; its z-axis is the plane normal.
    qx, qy, qz, qw = s13[3:7]
    body_x = [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy + qz * qw), 2 * (qx * qz - qy * qw)]
    body_z = [2 * (qx * qz + qy * qw), 2 * (qy * qz - qx * qw), 1 - 2 * (qx * qx + qy * qy)]
    assert_allclose(body_x, [0.0, math.cos(beta), math.sin(beta)], atol=1e-4)
    assert_allclose(body_z, [0.0, -math.sin(beta), math.cos(beta)], atol=1e-4)
    assert_allclose(s13[7:], P.to_state13(x)[7:])


def test_process_noise_is_seeded_and_scaled():
    x0 = P.initial_state(VEH, (4000,), v_long=3.0)
    u = np.array([3.3, 0.0])
    std = [0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0]   # on d(yaw)/dt only: on a flat road yaw feeds only px, py
    a = P.step(x0, u, VEH, ROAD, DT, process_noise=std, generator=np.random.default_rng(1))
    b = P.step(x0, u, VEH, ROAD, DT, process_noise=std, generator=np.random.default_rng(1))
    c = P.step(x0, u, VEH, ROAD, DT, process_noise=std, generator=np.random.default_rng(2))
    clean = P.step(x0, u, VEH, ROAD, DT)
    assert_allclose(a, b, rtol=0, atol=0)
    assert not np.allclose(a, c)
    # A held derivative perturbation 0.5 z moves the yaw by 0.5 z dt: std 0.01 rad.
    dyaw = a[:, 2] - clean[:, 2]
    assert_allclose(dyaw.std(), 0.5 * DT, rtol=0.05)
    assert_allclose(a[:, 3:], clean[:, 3:], atol=1e-12)
    with pytest.raises(ValueError, match="generator"):
        P.step(x0, u, VEH, ROAD, DT, process_noise=std)
    g = torch.Generator().manual_seed(0)
    xt = P.step(torch.as_tensor(x0[:3]), torch.as_tensor(u), VEH, ROAD, DT, process_noise=std, generator=g)
    assert isinstance(xt, torch.Tensor) and torch.isfinite(xt).all()


def test_odometry_noise():
    s13 = P.to_state13(P.initial_state(VEH, (5000,), v_long=2.0, yaw=0.3))
    noise = P.OdometryNoise(position=0.05, orientation=0.01, linear_velocity=0.1, angular_velocity=0.02)
    noisy = P.corrupt_odometry(s13, noise, generator=np.random.default_rng(0))
    again = P.corrupt_odometry(s13, noise, generator=np.random.default_rng(0))
    assert_allclose(noisy, again, rtol=0, atol=0)
    assert_allclose((noisy[:, :3] - s13[:, :3]).std(0), 0.05, rtol=0.05)
    assert_allclose((noisy[:, 7:10] - s13[:, 7:10]).std(0), 0.1, rtol=0.05)
    assert_allclose(np.linalg.norm(noisy[:, 3:7], axis=-1), 1.0, atol=1e-12)
    assert_allclose((yaw_of(noisy) - 0.3).std(), 0.01, rtol=0.1)
    assert_allclose(P.corrupt_odometry(s13, P.OdometryNoise(), generator=np.random.default_rng(0)), s13, atol=1e-15)


@pytest.mark.parametrize("batch", [7, 10_000])   # the small batch goes through the numpy fast path
def test_numpy_and_torch_agree(batch):
    rng = np.random.default_rng(3)
    terrain = load_terrain("vegetation_dirt")
    x0 = P.initial_state(VEH, (batch,), px=rng.uniform(-15, 15, batch), py=rng.uniform(-8, 8, batch),
                         v_long=rng.uniform(0, 7, batch), yaw=rng.uniform(-3, 3, batch))
    actions = random_actions(rng, batch, 10, hold=5)
    ref = P.rollout(x0, actions, VEH, terrain, DT)
    out = P.rollout(torch.as_tensor(x0), torch.as_tensor(actions), VEH, terrain, DT)
    assert out.dtype == torch.float64
    assert_allclose(out.numpy(), ref, rtol=1e-9, atol=1e-9)
    out32 = P.rollout(torch.as_tensor(x0, dtype=torch.float32), torch.as_tensor(actions, dtype=torch.float32),
                      VEH, terrain, DT)
    assert out32.dtype == torch.float32
    # float32 over 10 steps, including slides that amplify rounding: compare the physical states loosely.
    err = np.abs(out32.numpy()[..., :7].astype(float) - ref[..., :7])
    assert np.median(err) < 1e-4 and np.percentile(err, 99) < 1e-2
    x32 = P.step(x0.astype(np.float32), actions[:, 0].astype(np.float32), VEH, terrain, DT)
    assert x32.dtype == np.float32


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    x0 = torch.as_tensor(P.initial_state(VEH, (16,), v_long=4.0))
    u = torch.tensor([6.0, 0.3], dtype=torch.float64)
    cpu = P.step(x0, u, VEH, GRASS, DT)
    gpu = P.step(x0.cuda(), u.cuda(), VEH, GRASS, DT)
    assert gpu.device.type == "cuda"
    assert_allclose(gpu.cpu().numpy(), cpu.numpy(), rtol=1e-9, atol=1e-9)


def test_per_vehicle_parameters_broadcast_over_the_batch():
    masses = np.array([8.0, 12.0, 20.0])
    veh = VEH.replace(mass=masses)
    xs = simulate(P.initial_state(veh, (3,)), [5.0, 0.0], ROAD, 0.5, veh)
    single = [simulate(P.initial_state(VEH), [5.0, 0.0], ROAD, 0.5, VEH.replace(mass=m))[-1] for m in masses]
    assert_allclose(xs[:, -1], np.stack(single), rtol=1e-10, atol=1e-12)
    assert xs[0, -1, 3] > xs[1, -1, 3] > xs[2, -1, 3]
    # Tensor parameters take the torch path, and gradients flow through it: a heavier car is slower.
    mass = torch.tensor(masses, requires_grad=True)
    veh_t = VEH.replace(mass=mass)
    x = torch.as_tensor(P.initial_state(veh, (3,)))
    for _ in range(25):
        x = P.step(x, torch.tensor([5.0, 0.0], dtype=torch.float64), veh_t, ROAD, DT)
    assert_allclose(x.detach().numpy(), xs[:, -1], rtol=1e-10, atol=1e-12)
    x[:, 3].sum().backward()
    assert (mass.grad < 0).all()


def test_a_batch_on_several_terrains_steps_each_vehicle_as_step_does():
    # Three masses on the road and on the patchy vegetation_dirt (terrain_of 0, 1, 0, 1, ...):
    # step_batch of all six equals step of each vehicle on its own terrain, on numpy and on torch.
    # tests/core/data/test_generate.py checks the same for the generator's random vehicles.
    masses = np.array([8.0, 12.0, 20.0, 9.0, 15.0, 11.0])
    veh = VEH.replace(delay_steps=0, mass=masses)
    terrains = [ROAD, load_terrain("vegetation_dirt")]
    terrain_of = np.arange(6) % 2
    x0 = P.initial_state(veh, (6,), px=np.linspace(-12.0, 12.0, 6), v_long=3.0)
    u = np.array([[6.0, 0.3]] * 6)
    expect = np.stack([P.step(x0[i], u[i], VEH.replace(delay_steps=0, mass=m), terrains[terrain_of[i]], DT)
                       for i, m in enumerate(masses)])
    got = P.step_batch(x0, u, P.plant_batch(veh, terrains, terrain_of, np.zeros(())))
    assert_allclose(got, expect, rtol=1e-12, atol=1e-12)
    batch_t = P.plant_batch(veh, terrains, terrain_of, torch.zeros((), dtype=torch.float64))
    got_t = P.step_batch(torch.as_tensor(x0), torch.as_tensor(u), batch_t)
    assert_allclose(got_t.numpy(), expect, rtol=1e-12, atol=1e-12)
    assert isinstance(batch_t.coeffs.inv_m, torch.Tensor)  # per-vehicle: an array of ref's kind
    with pytest.raises(ValueError, match="delay_steps must be 0"):
        P.plant_batch(VEH.replace(delay_steps=2), terrains, terrain_of, np.zeros(()))


def test_terrain_plant_wrapper():
    plant = P.TerrainPlant(terrain="wet_grass_slope", process_noise=[0, 0, 0, 0.2, 0.2, 0.1, 0],
                           odometry_noise=P.OdometryNoise(position=0.01), generator=0)
    x = plant.initial_state((2,), v_long=1.0)
    assert x.shape == (2, plant.state_dim)
    xs = plant.rollout(x, np.tile([2.0, 0.1], (2, 10, 1)))
    assert xs.shape == (2, 10, plant.state_dim) and np.isfinite(xs).all()
    obs = plant.observe(xs[:, -1])
    assert obs.shape == (2, STATE_DIM)
    assert not np.allclose(obs, plant.to_state13(xs[:, -1]))
    # Uphill +y: the tilted height is py sin(grade).
    last = xs[:, -1]
    assert_allclose(plant.to_state13(last, tilted=True)[:, 2], last[:, 1] * math.sin(GRASS.slope.grade), atol=1e-5)
    assert plant.dbm_params().cornering_stiffness_front < 400.0
    with pytest.raises(ValueError, match="generator"):
        P.TerrainPlant(process_noise=[0.1] * 7)
    with pytest.raises(ValueError, match="17"):
        plant.step(np.zeros(13), np.zeros(2))
