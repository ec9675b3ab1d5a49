r"""The terrain plant: a richer planar vehicle model that stands in for the real car in tests.

It extends the paper's DBM (``dbm.py``) with what a learned model should capture and the DBM cannot:
saturating magic-formula tires with combined slip, longitudinal wheel slip on a drivetrain speed
state, load transfer from a CoM height, ESC and steering-servo lags, a transport delay, a slope,
patchy friction and a towed cart. docs/physics.md states every equation; the names used here:

- ``x``: plant state, layout ``STATE_FIELDS`` followed by the delay line (``state_dim(vehicle)``)::

      0 px, 1 py, 2 yaw, 3 v_long, 4 v_lat, 5 yaw_rate   as in the DBM (plane coordinates, body frame)
      6 v_w          drivetrain wheel-edge speed (m/s); all four wheels are driven through a spool
      7 kappa_f, 8 kappa_r   transient longitudinal slip of the front / rear axle
      9 alpha_f, 10 alpha_r  transient lateral slip (tangent of the slip angle), front / rear
      11 v_esc       the ESC's speed set-point after its first-order lag (m/s)
      12 steer       the actual steering angle after the servo lag (rad)
      13 ...         delay line: the last D commands, oldest first [d_w(k-D), steer(k-D), ..., d_w(k-1), steer(k-1)]

- ``u = [d_w, steer]``: commanded wheel-edge speed (m/s) and steering angle (rad), as for the DBM.
- ``v_cx, v_cy``: velocity of an axle's contact point in its wheel frame; ``d = sqrt(v_cx^2 + eps^2)``.
- ``sigma_x, sigma_y``: relaxation lengths; ``tau_c``: tire carcass damping time.
- ``B, C, E``: magic-formula factors (``B`` quoted at ``mu = 1``), ``D = d mu F_z`` the peak force.
- ``F_z``: axle normal load; ``N`` the total; ``h`` the CoM height; ``L = l_f + l_r``.

``step`` holds the delayed command over the control period ``dt`` and integrates with
``vehicle.substeps`` RK4 sub-steps; the two lag states are integrated exactly (exponentials), and
friction is looked up at the axle positions once per sub-step. Inputs are numpy arrays or torch
tensors (any device, float32/float64) batched over leading dimensions; outputs are the same kind.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, Callable, NamedTuple, Sequence, cast

import numpy as np
import torch

from ..backend import Array, FloatOrArray, Generator, clip, like, namespace
from ..config import load_record, save_record
from ..defaults import DT
from ..geometry import quat_from_rotvec, quat_mul
from ..state import from_planar, to_planar
from . import dbm
from .dbm import DBMParams
from .terrain import Slope, Terrain, load_terrain, surface_at

__all__ = [
    "PLANT_SPEC",
    "dbm_params_for",
    "GRAVITY",
    "STATE_FIELDS",
    "CORE_DIM",
    "U_DIM",
    "NOISE_FIELDS",
    "PlantParams",
    "load_plant_params",
    "save_plant_params",
    "state_dim",
    "initial_state",
    "from_state13",
    "to_state13",
    "to_dbm_state",
    "derivatives",
    "PlantForces",
    "forces",
    "step",
    "rollout",
    "PlantBatch",
    "plant_batch",
    "step_batch",
    "OdometryNoise",
    "corrupt_odometry",
    "linearised_dbm_params",
    "TerrainPlant",
]

GRAVITY = 9.80665

STATE_FIELDS: tuple[str, ...] = (
    "px", "py", "yaw", "v_long", "v_lat", "yaw_rate", "v_w",
    "kappa_f", "kappa_r", "alpha_f", "alpha_r", "v_esc", "steer",
)
CORE_DIM = len(STATE_FIELDS)
U_DIM = 2
# States integrated by RK4 (the two lag states after them are integrated exactly).
_N_RK = 11
# Process noise is given per derivative of these states (the DBM's seven).
NOISE_FIELDS: tuple[str, ...] = STATE_FIELDS[:7]

_TINY = 1e-12

# A generator, an int seed for a numpy one (where allowed), or none (no noise).
Seed = int | np.integer | Generator | None


@dataclass(frozen=True)
class PlantParams:
    """Vehicle parameters of the plant (SI units, angles in rad); defaults: the 1/5-scale target car.

    Mass, inertia, geometry and limits equal the DBM's ``vehicles/target.yaml``; the tire factors are
    chosen so that the linear regime reproduces its cornering stiffnesses on a ``mu = 1`` road
    (``B C F_z = 400`` and ``450`` N/rad at the static axle loads). Fields may be floats or arrays of
    shape ``(B,)`` (one per vehicle, the last batch dimension), except the integers.
    """

    mass: float = 12.0                      # kg
    yaw_inertia: float = 0.8425             # kg m^2
    l_f: float = 0.27                       # CoM to front axle, m
    l_r: float = 0.27                       # CoM to rear axle, m
    com_height: float = 0.12                # h, m
    steer_max: float = 0.41                 # rad
    wheel_speed_min: float = -2.0           # command limits, m/s
    wheel_speed_max: float = 8.0
    esc_time_constant: float = 0.25         # first-order lag of the ESC set-point, s
    steer_time_constant: float = 0.05       # first-order lag of the steering servo, s
    delay_steps: int = 2                    # transport delay of commands, control steps
    drive_constant: float = 25.0            # speed-loop gain C_a of the ESC + motor, N s/m
    drive_force_max: float = 80.0           # motor force limit at the wheel edge, N
    drive_power_max: float = 500.0          # motor power limit, W
    drivetrain_inertia: float = 1.0         # wheels + motor reflected to the wheel edge, kg
    tire_b_lat_front: float = 4.856         # magic-formula B (lateral, front axle) at mu = 1, 1/rad
    tire_b_lat_rear: float = 5.463          # magic-formula B (lateral, rear axle) at mu = 1, 1/rad
    tire_c_lat: float = 1.4                 # magic-formula C, lateral
    tire_e_lat: float = 0.0                 # magic-formula E, lateral
    tire_b_long: float = 10.0               # magic-formula B, longitudinal, at mu = 1
    tire_c_long: float = 1.6                # magic-formula C, longitudinal
    tire_e_long: float = 0.0                # magic-formula E, longitudinal
    tire_d: float = 1.0                     # grip factor: D = tire_d * mu * F_z
    relaxation_length_long: float = 0.1     # sigma_x, m
    relaxation_length_lat: float = 0.15     # sigma_y, m
    tire_damping: float = 0.005             # carcass damping time tau_c, s
    slip_speed_eps: float = 0.1             # eps in d = sqrt(v_cx^2 + eps^2), m/s
    rolling_resistance: float = 0.051       # c_rr (6 N at 12 kg, as the DBM's C_r)
    rolling_speed: float = 0.05             # F_roll ~ tanh(v_long / rolling_speed), m/s
    drag_coefficient: float = 0.15          # N s^2 / m^2
    substeps: int = 2                       # RK4 sub-steps per control period

    def __post_init__(self) -> None:
        positive = ("mass", "yaw_inertia", "l_f", "l_r", "drive_force_max", "drive_power_max",
                    "drivetrain_inertia", "tire_b_lat_front", "tire_b_lat_rear", "tire_c_lat",
                    "tire_b_long", "tire_c_long", "tire_d", "relaxation_length_long",
                    "relaxation_length_lat", "slip_speed_eps", "rolling_speed")
        non_negative = ("com_height", "steer_max", "esc_time_constant", "steer_time_constant",
                        "drive_constant", "tire_damping", "rolling_resistance", "drag_coefficient")
        for name in positive + non_negative:
            values = _host(getattr(self, name))
            bad = values <= 0.0 if name in positive else values < 0.0
            if not np.all(np.isfinite(values)) or np.any(bad):
                kind = "positive" if name in positive else "non-negative"
                raise ValueError(f"PlantParams.{name} must be {kind} and finite, got {getattr(self, name)!r}")
        for name in ("tire_c_lat", "tire_c_long"):
            if np.any(_host(getattr(self, name)) >= 2.0):
                raise ValueError(f"PlantParams.{name} must be below 2 (a force that keeps its sign)")
        for name in ("tire_e_lat", "tire_e_long"):
            if np.any(_host(getattr(self, name)) > 1.0):
                raise ValueError(f"PlantParams.{name} must be at most 1")
        if np.any(_host(self.wheel_speed_min) >= _host(self.wheel_speed_max)):
            raise ValueError("PlantParams.wheel_speed_min must be below wheel_speed_max")
        for name in ("delay_steps", "substeps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < (0 if name == "delay_steps" else 1):
                raise ValueError(f"PlantParams.{name} must be an integer >= "
                                 f"{0 if name == 'delay_steps' else 1}, got {value!r}")

    def replace(self, **changes: Any) -> "PlantParams":
        return dataclasses.replace(self, **changes)

    def as_arrays(self, ref: Array) -> "PlantParams":
        """Array-valued (per-vehicle) fields converted once to ``ref``'s kind, dtype and device.

        Float fields stay Python floats, the cheapest form in both backends.
        """
        return dataclasses.replace(self, **{f.name: like(getattr(self, f.name), ref) for f in dataclasses.fields(self)
                                            if not isinstance(getattr(self, f.name), (int, float))})


def _host(value: FloatOrArray) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=float)


def load_plant_params(path: str | Path) -> PlantParams:
    """Plant parameters from a YAML file of ``PlantParams`` fields (missing fields keep their defaults)."""
    return load_record(PlantParams, path)


def save_plant_params(params: PlantParams, path: str | Path, *, header: str = "") -> None:
    save_record(params, path, header=header)


def state_dim(vehicle: PlantParams) -> int:
    """Length of the plant state: the 13 core states plus two per step of delay."""
    return CORE_DIM + U_DIM * vehicle.delay_steps


def _as_terrain(terrain: Terrain | str | Path) -> Terrain:
    return terrain if isinstance(terrain, Terrain) else load_terrain(terrain)


# --- coefficients, converted once per call ----------------------------------------------------------


def _c(value: FloatOrArray, ref: Array) -> FloatOrArray:
    """Floats stay Python floats (cheap in any backend); arrays become ``ref``'s kind."""
    return float(value) if isinstance(value, (int, float)) else like(value, ref)


class _Coeffs(NamedTuple):
    l_f: FloatOrArray
    l_r: FloatOrArray
    length: FloatOrArray
    h: FloatOrArray
    steer_max: FloatOrArray
    v_min: FloatOrArray
    v_max: FloatOrArray
    t_esc: FloatOrArray
    t_steer: FloatOrArray
    c_a: FloatOrArray
    f_max: FloatOrArray
    p_max: FloatOrArray
    v_power: FloatOrArray
    inv_j: FloatOrArray
    b_x: FloatOrArray
    b_yf: FloatOrArray
    b_yr: FloatOrArray
    c_x: FloatOrArray
    e_x: FloatOrArray
    c_y: FloatOrArray
    e_y: FloatOrArray
    grip: FloatOrArray
    inv_sig_x: FloatOrArray
    inv_sig_y: FloatOrArray
    tau_c: FloatOrArray
    eps2: FloatOrArray
    crr: FloatOrArray
    inv_v_roll: FloatOrArray
    c_d: FloatOrArray
    inv_m: FloatOrArray
    inv_i: FloatOrArray
    n_total: FloatOrArray
    zf_num: FloatOrArray
    cart_roll: FloatOrArray
    g_sin: FloatOrArray
    cos_up: float
    sin_up: float
    mu_base: float
    crr_base: float
    has_patches: bool
    terrain: Terrain


def _coeffs(p: PlantParams, terrain: Terrain, ref: Array) -> _Coeffs:
    v = {f.name: _c(getattr(p, f.name), ref) for f in dataclasses.fields(p)
         if f.name not in ("delay_steps", "substeps")}
    beta = terrain.slope.grade
    g_n = GRAVITY * math.cos(beta)
    cart = terrain.cart
    m_c = cart.mass if cart else 0.0
    l_h = cart.hitch_distance if cart else 0.0
    w_h = cart.tongue_load_fraction * m_c * g_n if cart else 0.0
    cart_roll = cart.rolling_resistance * (m_c * g_n - w_h) if cart else 0.0
    scale = terrain.stiffness_scale
    return _Coeffs(
        l_f=v["l_f"], l_r=v["l_r"], length=v["l_f"] + v["l_r"], h=v["com_height"],
        steer_max=v["steer_max"], v_min=v["wheel_speed_min"], v_max=v["wheel_speed_max"],
        t_esc=v["esc_time_constant"], t_steer=v["steer_time_constant"],
        c_a=v["drive_constant"], f_max=v["drive_force_max"], p_max=v["drive_power_max"],
        v_power=v["drive_power_max"] / v["drive_force_max"], inv_j=1.0 / v["drivetrain_inertia"],
        b_x=v["tire_b_long"] * scale / v["tire_d"], b_yf=v["tire_b_lat_front"] * scale / v["tire_d"],
        b_yr=v["tire_b_lat_rear"] * scale / v["tire_d"],
        c_x=v["tire_c_long"], e_x=v["tire_e_long"], c_y=v["tire_c_lat"], e_y=v["tire_e_lat"],
        grip=v["tire_d"], inv_sig_x=1.0 / v["relaxation_length_long"],
        inv_sig_y=1.0 / v["relaxation_length_lat"], tau_c=v["tire_damping"],
        eps2=v["slip_speed_eps"] ** 2, crr=v["rolling_resistance"], inv_v_roll=1.0 / v["rolling_speed"],
        c_d=v["drag_coefficient"], inv_m=1.0 / (v["mass"] + m_c),
        inv_i=1.0 / (v["yaw_inertia"] + m_c * l_h * l_h),
        n_total=v["mass"] * g_n + w_h,
        zf_num=v["l_r"] * v["mass"] * g_n - (l_h - v["l_r"]) * w_h,
        cart_roll=cart_roll, g_sin=GRAVITY * math.sin(beta),
        cos_up=math.cos(terrain.slope.uphill_heading), sin_up=math.sin(terrain.slope.uphill_heading),
        mu_base=terrain.mu, crr_base=terrain.rolling_resistance, has_patches=bool(terrain.patches),
        terrain=terrain,
    )


class _Surface(NamedTuple):
    """Per-axle friction terms, held over a sub-step."""

    bx_f: FloatOrArray   # B_x / mu at the front axle (the mu-scaled stiffness factor)
    by_f: FloatOrArray
    bx_r: FloatOrArray
    by_r: FloatOrArray
    mud_f: FloatOrArray  # d * mu, the peak force per unit load
    mud_r: FloatOrArray
    crr_f: FloatOrArray  # total rolling-resistance coefficient
    crr_r: FloatOrArray
    mu_f: FloatOrArray
    mu_r: FloatOrArray


def _surface(y: Array, c: _Coeffs) -> _Surface:
    """Friction at the axles of states ``y (11, ...)`` (component first)."""
    if c.has_patches:
        xp = namespace(y)
        px, py, yaw = y[0], y[1], y[2]
        cy, sy = xp.cos(yaw), xp.sin(yaw)
        front = surface_at(c.terrain, px + c.l_f * cy, py + c.l_f * sy)
        rear = surface_at(c.terrain, px - c.l_r * cy, py - c.l_r * sy)
        mu_f, mu_r, crr_f, crr_r = front.mu, rear.mu, front.rolling_resistance, rear.rolling_resistance
    else:
        mu_f = mu_r = c.mu_base
        crr_f = crr_r = c.crr_base
    return _Surface(
        bx_f=c.b_x / mu_f, by_f=c.b_yf / mu_f, bx_r=c.b_x / mu_r, by_r=c.b_yr / mu_r,
        mud_f=c.grip * mu_f, mud_r=c.grip * mu_r, crr_f=c.crr + crr_f, crr_r=c.crr + crr_r,
        mu_f=mu_f, mu_r=mu_r,
    )


# --- the continuous-time model ------------------------------------------------------------------------


def _mf_over_s(xp: ModuleType, s: Array, c_factor: FloatOrArray, e_factor: FloatOrArray) -> Array:
    """``sin(C atan(s - E (s - atan s))) / s`` for ``s > 0`` (``-> C`` as ``s -> 0``)."""
    if isinstance(e_factor, float) and e_factor == 0.0:
        phi = s
    else:
        phi = s - e_factor * (s - xp.atan(s))
    return xp.sin(c_factor * xp.atan(phi)) / s


class _Terms(NamedTuple):
    deriv: Array   # (11, ...) derivatives of the RK4 states, component first
    fz_f: Array
    fz_r: Array
    fx_f: Array
    fx_r: Array
    fy_f: Array
    fy_r: Array
    drive: Array
    f_lat: Array   # total lateral tire force (body frame)
    f_long: Array  # total longitudinal tire force (body frame)


def _terms(y: Array, esc: Array, steer: Array, s: _Surface, c: _Coeffs) -> _Terms:
    """The model at states ``y (11, ...)``, component first (contiguous rows are faster than columns)."""
    xp = namespace(y)
    yaw, vx, vy, r, vw, k_f, k_r, a_f, a_r = (y[i] for i in range(2, _N_RK))
    cs, sn = xp.cos(steer), xp.sin(steer)
    cy, sy = xp.cos(yaw), xp.sin(yaw)

    # Contact-point velocities in the wheel frames.
    vyf = vy + r * c.l_f
    vcx_f = vx * cs + vyf * sn
    vcy_f = vyf * cs - vx * sn
    vcy_r = vy - r * c.l_r
    d_f = xp.sqrt(vcx_f * vcx_f + c.eps2)
    d_r = xp.sqrt(vx * vx + c.eps2)

    # Transient slips (relaxation-length model) and the damped slips the tires see.
    dk_f = ((vw - vcx_f) - d_f * k_f) * c.inv_sig_x
    dk_r = ((vw - vx) - d_r * k_r) * c.inv_sig_x
    da_f = (-vcy_f - d_f * a_f) * c.inv_sig_y
    da_r = (-vcy_r - d_r * a_r) * c.inv_sig_y
    sx_f = s.bx_f * (k_f + c.tau_c * dk_f)
    sy_f = s.by_f * (a_f + c.tau_c * da_f)
    sx_r = s.bx_r * (k_r + c.tau_c * dk_r)
    sy_r = s.by_r * (a_r + c.tau_c * da_r)

    # Combined slip: one magic formula on the B-normalised slip magnitude, split by direction, so
    # (F_x / D)^2 + (F_y / D)^2 <= 1 (friction circle) and pure slip gives the plain magic formula.
    big_f = xp.sqrt(sx_f * sx_f + sy_f * sy_f + _TINY)
    big_r = xp.sqrt(sx_r * sx_r + sy_r * sy_r + _TINY)
    fx_f = s.mud_f * sx_f * _mf_over_s(xp, big_f, c.c_x, c.e_x)   # per unit load, wheel frame
    fy_f = s.mud_f * sy_f * _mf_over_s(xp, big_f, c.c_y, c.e_y)
    fx_r = s.mud_r * sx_r * _mf_over_s(xp, big_r, c.c_x, c.e_x)
    fy_r = s.mud_r * sy_r * _mf_over_s(xp, big_r, c.c_y, c.e_y)
    ax_f = fx_f * cs - fy_f * sn                                     # per unit load, body frame
    ay_f = fx_f * sn + fy_f * cs

    # Normal loads: pitch-moment balance with the tire forces, solved exactly (they are linear in F_z).
    den = clip(c.length + c.h * (ax_f - fx_r), 0.25 * c.length, None)
    fz_f = clip((c.zf_num - c.h * fx_r * c.n_total) / den, 0.0, c.n_total)
    fz_r = c.n_total - fz_f

    f_long = fz_f * ax_f + fz_r * fx_r
    f_lat = fz_f * ay_f + fz_r * fy_r
    tau_z = c.l_f * fz_f * ay_f - c.l_r * fz_r * fy_r

    # Motor: the ESC speed loop, limited in force and power.
    f_lim = c.p_max / clip(xp.abs(vw), c.v_power, None)
    drive = c.c_a * (esc - vw)
    drive = xp.minimum(xp.maximum(drive, -f_lim), f_lim)

    roll = xp.tanh(vx * c.inv_v_roll)
    resist = (s.crr_f * fz_f + s.crr_r * fz_r + c.cart_roll) * roll + c.c_d * vx * xp.abs(vx)
    # Gravity along the plane: -g sin(beta) times the uphill unit vector, in the body frame.
    cos_rel = cy * c.cos_up + sy * c.sin_up
    sin_rel = sy * c.cos_up - cy * c.sin_up

    deriv = xp.stack(
        [
            vx * cy - vy * sy,
            vx * sy + vy * cy,
            r,
            (f_long - resist) * c.inv_m - c.g_sin * cos_rel + vy * r,
            f_lat * c.inv_m + c.g_sin * sin_rel - vx * r,
            tau_z * c.inv_i,
            (drive - fz_f * fx_f - fz_r * fx_r) * c.inv_j,
            dk_f, dk_r, da_f, da_r,
        ],
        0,
    )
    return _Terms(deriv, fz_f, fz_r, fz_f * fx_f, fz_r * fx_r, fz_f * fy_f, fz_r * fy_r, drive, f_lat, f_long)


def _rows(x: Array) -> Array:
    """The RK4 states of ``x (..., S)`` as contiguous rows ``(11, ...)``."""
    y = x[..., :_N_RK]
    if isinstance(y, torch.Tensor):
        return y.movedim(-1, 0).contiguous()
    return np.ascontiguousarray(np.moveaxis(y, -1, 0))


def _columns(y: Array) -> Array:
    return y.movedim(0, -1) if isinstance(y, torch.Tensor) else np.moveaxis(y, 0, -1)


def _clamped(u: Array, c: _Coeffs) -> tuple[Array, Array]:
    xp = namespace(u)
    d_w = xp.minimum(xp.maximum(u[..., 0], like(c.v_min, u)), like(c.v_max, u))
    steer = xp.minimum(xp.maximum(u[..., 1], like(-c.steer_max, u)), like(c.steer_max, u))
    return d_w, steer


def _decay(xp: ModuleType, dt: float, tc: FloatOrArray, ref: Array) -> FloatOrArray:
    """``exp(-dt / T)`` (0 for ``T = 0``)."""
    if isinstance(tc, float):
        return math.exp(-dt / tc) if tc > 0.0 else 0.0
    return xp.where(tc > 0.0, xp.exp(-dt / clip(tc, _TINY, None)), xp.zeros_like(tc))


# The lags' exact factors over half and whole sub-steps: ESC half, ESC whole, servo half, servo whole.
_Decays = tuple[FloatOrArray, FloatOrArray, FloatOrArray, FloatOrArray]


def _check_state(x: Array, vehicle: PlantParams) -> None:
    if x.shape[-1] != state_dim(vehicle):
        raise ValueError(f"plant state must have {state_dim(vehicle)} entries in its last dimension "
                         f"(13 + 2 x delay_steps {vehicle.delay_steps}), got shape {tuple(x.shape)}")


def derivatives(x: Array, u: Array, vehicle: PlantParams, terrain: Terrain | str) -> Array:
    """Time derivative of the 13 core states of ``x`` with ``u`` reaching the ESC and servo now.

    The delay line is ignored (``u`` is taken as the command already through it); friction is the
    one at the current axle positions.
    """
    terrain = _as_terrain(terrain)
    xp = namespace(x, u)
    u = like(u, x)
    c = _coeffs(vehicle, terrain, x)
    d_w, steer_cmd = _clamped(u, c)
    y, esc, steer = _rows(x), x[..., 11], x[..., 12]
    t = _terms(y, esc, steer, _surface(y, c), c)
    zeros = xp.zeros_like(esc)
    d_esc = (d_w - esc) / c.t_esc if not (isinstance(c.t_esc, float) and c.t_esc == 0.0) else zeros
    d_steer = (steer_cmd - steer) / c.t_steer if not (isinstance(c.t_steer, float) and c.t_steer == 0.0) else zeros
    return xp.concatenate([_columns(t.deriv), d_esc[..., None], d_steer[..., None]], -1)


class PlantForces(NamedTuple):
    """Forces at a plant state (N; front/rear axle, tire forces in their wheel frames)."""

    fz_front: Array
    fz_rear: Array
    fx_front: Array
    fx_rear: Array
    fy_front: Array
    fy_rear: Array
    mu_front: Array
    mu_rear: Array
    drive: Array           # motor force at the wheel edge
    accel_long: Array      # body-frame acceleration d(v_long)/dt - v_lat r, m/s^2
    accel_lat: Array       # body-frame acceleration d(v_lat)/dt + v_long r, m/s^2
    tire_accel_lat: Array  # the tires' share of accel_lat (total lateral tire force / mass)


def forces(x: Array, vehicle: PlantParams, terrain: Terrain | str) -> PlantForces:
    """Tire, motor and load diagnostics at states ``x``; they depend on the state only."""
    terrain = _as_terrain(terrain)
    xp = namespace(x)
    c = _coeffs(vehicle, terrain, x)
    y, esc, steer = _rows(x), x[..., 11], x[..., 12]
    s = _surface(y, c)
    t = _terms(y, esc, steer, s, c)
    vx, vy, r = y[3], y[4], y[5]
    zeros = xp.zeros_like(vx)
    return PlantForces(
        t.fz_f, t.fz_r, t.fx_f, t.fx_r, t.fy_f, t.fy_r, s.mu_f + zeros, s.mu_r + zeros, t.drive,
        t.deriv[3] - vy * r, t.deriv[4] + vx * r, t.f_lat * c.inv_m,
    )


# --- discrete step ------------------------------------------------------------------------------------


def _noise_sample(shape: tuple[int, ...], ref: Array, generator: Generator | None) -> Array:
    if isinstance(generator, np.random.Generator):
        return like(generator.standard_normal(shape), ref)
    if isinstance(generator, torch.Generator):
        # Draw in ref's precision whichever array kind ref is, so the stream does not depend on it.
        dtype = ref.dtype if isinstance(ref, torch.Tensor) else torch.from_numpy(np.zeros(0, ref.dtype)).dtype
        z = torch.randn(shape, generator=generator, device=generator.device, dtype=dtype)
        return like(z, ref)
    raise ValueError("process noise and odometry noise need generator= a numpy Generator or a torch "
                     f"Generator (or an int seed where allowed), got {generator!r}")


def _process_noise(process_noise: Sequence[float] | Array | None, x: Array,
                   generator: Generator | None) -> Array | None:
    if process_noise is None:
        return None
    std = like(process_noise, x)
    if std.shape[-1:] != (len(NOISE_FIELDS),):
        raise ValueError(f"process_noise must hold {len(NOISE_FIELDS)} standard deviations, one per "
                         f"derivative of {NOISE_FIELDS}, got shape {tuple(std.shape)}")
    xp = namespace(x)
    z = _noise_sample(tuple(x.shape[:-1]) + (len(NOISE_FIELDS),), x, generator)
    zero = xp.zeros_like(z[..., : _N_RK - len(NOISE_FIELDS)])
    return _rows(xp.concatenate([std * z, zero], -1))


def _decays(xp: ModuleType, h: float, c: _Coeffs, ref: Array) -> _Decays:
    """The lags' exact factors over half and whole sub-steps ``h``: ESC, then servo."""
    return (_decay(xp, 0.5 * h, c.t_esc, ref), _decay(xp, h, c.t_esc, ref),
            _decay(xp, 0.5 * h, c.t_steer, ref), _decay(xp, h, c.t_steer, ref))


def _advance(x: Array, d_w: Array, steer_cmd: Array, c: _Coeffs, dt: float, substeps: int,
             noise: Array | None, *, surface: Callable[[Array], _Surface] | None = None,
             decays: _Decays | None = None) -> tuple[Array, Array, Array]:
    """The core states after ``dt``: ``substeps`` RK4 sub-steps, the lags exact. ``surface`` gives the
    friction at the axles of ``y`` (default: the one terrain of ``c``); ``decays``, ``_decays``
    computed once (a batch's)."""
    xp = namespace(x)
    h = dt / substeps
    e_esc_half, e_esc, e_st_half, e_st = decays if decays is not None else _decays(xp, h, c, x)
    surface = surface if surface is not None else (lambda y: _surface(y, c))
    y, esc, steer = _rows(x), x[..., 11], x[..., 12]

    def f(state: Array, esc_t: Array, steer_t: Array, surf: _Surface) -> Array:
        k = _terms(state, esc_t, steer_t, surf, c).deriv
        return k if noise is None else k + noise

    for _ in range(substeps):
        surf = surface(y)
        esc_mid = d_w + (esc - d_w) * e_esc_half
        steer_mid = steer_cmd + (steer - steer_cmd) * e_st_half
        esc_end = d_w + (esc - d_w) * e_esc
        steer_end = steer_cmd + (steer - steer_cmd) * e_st
        k1 = f(y, esc, steer, surf)
        k2 = f(y + (0.5 * h) * k1, esc_mid, steer_mid, surf)
        k3 = f(y + (0.5 * h) * k2, esc_mid, steer_mid, surf)
        k4 = f(y + h * k3, esc_end, steer_end, surf)
        y = y + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
        esc, steer = esc_end, steer_end
    return _columns(y), esc, steer


# Below this many vehicles torch's per-operation overhead dominates on a CPU, and the same float
# arithmetic runs several times faster through numpy (zero-copy views in and out).
_NUMPY_BELOW = 10_000


def _numpy_is_faster(x: Array, u: Array, vehicle: PlantParams) -> bool:
    return (isinstance(x, torch.Tensor) and x.device.type == "cpu" and not x.requires_grad
            and not (isinstance(u, torch.Tensor) and (u.requires_grad or u.device.type != "cpu"))
            and x.numel() < _NUMPY_BELOW * x.shape[-1]
            and not any(isinstance(getattr(vehicle, f.name), torch.Tensor) for f in dataclasses.fields(vehicle)))


def step(x: Array, u: Array, vehicle: PlantParams, terrain: Terrain | str, dt: float, *,
         process_noise: Sequence[float] | Array | None = None, generator: Generator | None = None) -> Array:
    """One control period: push ``u (..., 2)`` into the delay line, apply the oldest command for ``dt``.

    ``process_noise``: standard deviations, one per derivative of ``NOISE_FIELDS`` (units of those
    derivatives, e.g. m/s^2 for ``v_long``); a standard-normal draw per vehicle, held over the step, is
    scaled by them and added to the derivatives. It needs ``generator`` (numpy or torch Generator).
    """
    _check_state(x, vehicle)
    terrain = _as_terrain(terrain)
    if _numpy_is_faster(x, u, vehicle):
        return torch.from_numpy(step(x.numpy(), like(u, x).numpy(), vehicle, terrain, dt,
                                     process_noise=process_noise, generator=generator))
    xp = namespace(x, u)
    u = like(u, x)
    if u.shape[:-1] != x.shape[:-1]:
        u = xp.zeros_like(x[..., :U_DIM]) + u
    c = _coeffs(vehicle, terrain, x)
    n_delay = vehicle.delay_steps
    if n_delay:
        applied = x[..., CORE_DIM:CORE_DIM + U_DIM]
        line = xp.concatenate([x[..., CORE_DIM + U_DIM:], u], -1)
    else:
        applied, line = u, x[..., CORE_DIM:]
    d_w, steer_cmd = _clamped(applied, c)
    noise = _process_noise(process_noise, x, generator)
    y, esc, steer = _advance(x, d_w, steer_cmd, c, dt, vehicle.substeps, noise)
    return xp.concatenate([y, esc[..., None], steer[..., None], line], -1)


# --- many vehicles, each on its own terrain ---------------------------------------------------------


class _PatchSlots(NamedTuple):
    """The friction patches of every terrain of a batch as ``P`` slots in listing order, ``(P,)`` each.

    Vehicle ``i`` sees only its own terrain's slots (``active[i]``); where several contain a point
    the last one wins, and a slot without its own rolling resistance keeps the one below, as in
    ``terrain.surface_at``. A circle slot has an empty rectangle and the other way round.
    """

    cx: Array
    cy: Array
    r2: Array        # radius^2 (-1: no circle)
    x0: Array        # rectangle (x0 = +inf: no rectangle)
    y0: Array
    x1: Array
    y1: Array
    mu: Array
    crr: Array
    rank: Array      # int64 1..P
    crr_rank: Array  # rank where the slot sets a rolling resistance, else 0
    active: Array    # (n, P) bool


class PlantBatch(NamedTuple):
    """``n`` vehicles of the terrain plant, each on its own terrain (``plant_batch``), for ``step_batch``."""

    coeffs: _Coeffs               # the per-vehicle coefficients (``plant_batch``'s ``as_floats`` stay floats)
    mu: Array                     # (n,) base friction of each vehicle's terrain
    crr: Array                    # (n,) its extra rolling-resistance coefficient
    decays: _Decays               # the lags' exact factors over half and whole sub-steps
    patches: _PatchSlots | None
    substeps: int
    dt: float

    def surface_at(self, px: Array, py: Array) -> tuple[Array, Array]:
        """``mu`` and the terrain's extra ``c_rr`` at points ``(px, py) (n,)``, each on its vehicle's
        terrain (``terrain.surface_at`` of each)."""
        pt = self.patches
        if pt is None:
            return self.mu, self.crr
        xp = namespace(px)
        qx, qy = px[:, None], py[:, None]
        inside = ((qx - pt.cx) ** 2 + (qy - pt.cy) ** 2 <= pt.r2) | (
            (qx >= pt.x0) & (qx <= pt.x1) & (qy >= pt.y0) & (qy <= pt.y1))
        inside = inside & pt.active
        best = xp.amax(xp.where(inside, pt.rank, 0), 1)          # 1 + the last patch holding the point, or 0
        best_crr = xp.amax(xp.where(inside, pt.crr_rank, 0), 1)
        mu = xp.where(best > 0, pt.mu[xp.clip(best - 1, 0, None)], self.mu)
        crr = xp.where(best_crr > 0, pt.crr[xp.clip(best_crr - 1, 0, None)], self.crr)
        return mu, crr

    def _surface(self, y: Array) -> _Surface:
        """``_surface`` with each vehicle's own terrain (``y (11, n)``, component first)."""
        c = self.coeffs
        if self.patches is None:
            mu_f = mu_r = self.mu
            crr_f = crr_r = self.crr
        else:
            xp = namespace(y)
            px, py, yaw = y[0], y[1], y[2]
            cy, sy = xp.cos(yaw), xp.sin(yaw)
            mu_f, crr_f = self.surface_at(px + c.l_f * cy, py + c.l_f * sy)
            mu_r, crr_r = self.surface_at(px - c.l_r * cy, py - c.l_r * sy)
        return _Surface(
            bx_f=c.b_x / mu_f, by_f=c.b_yf / mu_f, bx_r=c.b_x / mu_r, by_r=c.b_yr / mu_r,
            mud_f=c.grip * mu_f, mud_r=c.grip * mu_r, crr_f=c.crr + crr_f, crr_r=c.crr + crr_r, mu_f=mu_f, mu_r=mu_r,
        )


def plant_batch(vehicle: PlantParams, terrains: Sequence[Terrain], terrain_of: np.ndarray, ref: Array, *,
                dt: float = DT, patch_slots: int = 0, as_floats: frozenset[str] = frozenset()) -> PlantBatch:
    """``n`` vehicles (``vehicle``'s fields floats or ``(n,)`` arrays, ``delay_steps`` 0), vehicle ``i``
    on ``terrains[terrain_of[i]]``, ready for ``step_batch`` on ``ref``'s device and dtype.

    The coefficients are computed per terrain in float64 on the host and scattered into one array
    per coefficient. Those named in ``as_floats`` that are the same for every vehicle stay Python
    floats (a compiled step then holds them as constants). ``patch_slots``: at least this many patch
    slots (padding), so that batches of other terrains keep the same shapes."""
    if vehicle.delay_steps:
        raise ValueError("plant_batch: vehicle.delay_steps must be 0; step_batch applies the command given "
                         "now, and the caller keeps each vehicle's delay line")
    terrain_of = np.asarray(terrain_of)
    n = terrain_of.size
    arrays = {f.name for f in dataclasses.fields(vehicle) if np.ndim(getattr(vehicle, f.name)) > 0}
    columns: dict[str, np.ndarray] = {}
    for v, terrain in enumerate(terrains):
        sel = np.flatnonzero(terrain_of == v)
        if sel.size == 0:
            continue
        rows = vehicle.replace(**{name: np.asarray(getattr(vehicle, name))[sel] for name in arrays})
        for name, value in _coeffs(rows, terrain, np.zeros(()))._asdict().items():
            if name not in ("has_patches", "terrain"):
                columns.setdefault(name, np.zeros(n))[sel] = value
    fields = {name: float(col[0]) if name in as_floats and np.all(col == col[0]) else like(col, ref)
              for name, col in columns.items()}
    c = _Coeffs(**fields, has_patches=False, terrain=None)  # type: ignore[arg-type]  # read only with patches
    decays = _decays(namespace(ref), dt / vehicle.substeps, c, ref)

    slots = [(v, p) for v, t in enumerate(terrains) for p in t.patches]
    count = max(patch_slots, len(slots))
    patches = None
    if count:
        inf = math.inf
        g = {name: np.full(count, fill) for name, fill in
             (("cx", inf), ("cy", 0.0), ("r2", -1.0), ("x0", inf), ("y0", inf), ("x1", -inf), ("y1", -inf),
              ("mu", 1.0), ("crr", 0.0))}
        own_crr = np.zeros(count, dtype=bool)
        slot_terrain = np.full(count, -1)
        for j, (v, p) in enumerate(slots):
            if p.circle is not None:
                g["cx"][j], g["cy"][j], r = p.circle
                g["r2"][j] = r * r
            else:
                assert p.rect is not None  # a patch is a circle or a rect
                g["x0"][j], g["y0"][j], g["x1"][j], g["y1"][j] = p.rect
            g["mu"][j] = p.mu
            if p.rolling_resistance is not None:
                g["crr"][j], own_crr[j] = p.rolling_resistance, True
            slot_terrain[j] = v
        rank = np.arange(1, count + 1)
        device = ref.device if isinstance(ref, torch.Tensor) else None
        as_index = (lambda a: torch.as_tensor(a, device=device)) if device is not None else np.asarray
        patches = _PatchSlots(**{k: like(a, ref) for k, a in g.items()}, rank=as_index(rank),
                              crr_rank=as_index(np.where(own_crr, rank, 0)),
                              active=as_index(terrain_of[:, None] == slot_terrain[None, :]))
    return PlantBatch(c, like(columns["mu_base"], ref), like(columns["crr_base"], ref), decays, patches,
                      vehicle.substeps, float(dt))


def step_batch(x: Array, u: Array, batch: PlantBatch) -> Array:
    """One control period ``batch.dt`` of core states ``x (n, 13)``, each vehicle on its own terrain, with
    ``u (n, 2)`` applied now (no delay line, no process noise): ``step``'s RK4 sub-steps and exact lags."""
    c = batch.coeffs
    d_w = clip(u[:, 0], c.v_min, c.v_max)
    steer_cmd = clip(u[:, 1], -c.steer_max, c.steer_max)
    y, esc, steer = _advance(x, d_w, steer_cmd, c, batch.dt, batch.substeps, None, surface=batch._surface,
                             decays=batch.decays)
    return namespace(x).concatenate([y, esc[:, None], steer[:, None]], -1)


def _make_generator(generator: Seed) -> Generator | None:
    if isinstance(generator, (int, np.integer)) and not isinstance(generator, bool):
        return np.random.default_rng(int(generator))
    return cast("Generator | None", generator)  # a bool is no seed: it passes on and fails where noise is drawn


def rollout(x0: Array, actions: Array, vehicle: PlantParams, terrain: Terrain | str, dt: float, *,
            process_noise: Sequence[float] | Array | None = None, generator: Seed = None) -> Array:
    """States after each of the N actions: ``x0 (..., S)``, ``actions (..., N, 2)`` -> ``(..., N, S)``.

    ``generator`` may also be an int seed here (one generator for the whole rollout).
    """
    xp = namespace(x0, actions)
    terrain = _as_terrain(terrain)
    generator = _make_generator(generator)
    states = []
    x = x0
    for k in range(actions.shape[-2]):
        x = step(x, actions[..., k, :], vehicle, terrain, dt, process_noise=process_noise, generator=generator)
        states.append(x)
    return xp.stack(states, -2)


# --- states -------------------------------------------------------------------------------------------


def _steady_slips(xp: ModuleType, vx: Array, vy: Array, r: Array, vw: Array, steer: Array,
                  vehicle: PlantParams) -> tuple[Array, Array, Array, Array]:
    eps2 = vehicle.slip_speed_eps ** 2
    cs, sn = xp.cos(steer), xp.sin(steer)
    vyf = vy + r * vehicle.l_f
    vcx_f = vx * cs + vyf * sn
    vcy_f = vyf * cs - vx * sn
    d_f = xp.sqrt(vcx_f * vcx_f + eps2)
    d_r = xp.sqrt(vx * vx + eps2)
    return (vw - vcx_f) / d_f, (vw - vx) / d_r, -vcy_f / d_f, -(vy - r * vehicle.l_r) / d_r


def initial_state(vehicle: PlantParams, batch_shape: tuple[int, ...] = (), *, px: FloatOrArray = 0.0,
                  py: FloatOrArray = 0.0, yaw: FloatOrArray = 0.0, v_long: FloatOrArray = 0.0,
                  v_lat: FloatOrArray = 0.0, yaw_rate: FloatOrArray = 0.0, steer: FloatOrArray = 0.0,
                  v_w: FloatOrArray | None = None, command: Sequence[float] | Array | None = None,
                  like_array: Array | None = None) -> Array:
    """A plant state rolling freely: the tire slips at their steady values for the given motion.

    The wheel speed ``v_w`` and the ESC set-point default to ``v_long``; the delay line is filled with
    ``command (..., 2)``, by default ``[v_w, steer]`` (keep doing what it was doing). Every field
    broadcasts against ``batch_shape``; ``like_array`` picks the array kind, dtype and device
    (default numpy float64).
    """
    ref = np.zeros((), dtype=np.float64) if like_array is None else like_array
    xp = namespace(ref)
    base = like(np.zeros(batch_shape), ref)
    px, py, yaw, vx, vy, r, st = (like(v, ref) + base for v in (px, py, yaw, v_long, v_lat, yaw_rate, steer))
    vw = vx if v_w is None else like(v_w, ref) + base
    k_f, k_r, a_f, a_r = _steady_slips(xp, vx, vy, r, vw, st, vehicle)
    core = xp.stack([px, py, yaw, vx, vy, r, vw, k_f, k_r, a_f, a_r, vw, st], -1)
    if command is None:
        cmd = xp.stack([vw, st], -1)
    else:
        cmd = like(command, ref) + xp.zeros_like(core[..., :U_DIM])
    line = xp.concatenate([cmd] * vehicle.delay_steps, -1) if vehicle.delay_steps else core[..., :0]
    return xp.concatenate([core, line], -1)


def from_state13(state: Array, vehicle: PlantParams, *, steer: FloatOrArray = 0.0,
                 v_w: FloatOrArray | None = None, command: Sequence[float] | Array | None = None) -> Array:
    """A plant state at a 13-D state's planar pose and velocity (see ``initial_state``)."""
    p = to_planar(state)
    return initial_state(vehicle, tuple(state.shape[:-1]), px=p.px, py=p.py, yaw=p.yaw, v_long=p.v_long,
                         v_lat=p.v_lat, yaw_rate=p.yaw_rate, steer=steer, v_w=v_w, command=command,
                         like_array=state)


def to_dbm_state(x: Array) -> Array:
    """The DBM's seven states ``[px, py, yaw, v_long, v_lat, r, v_w]`` of plant states."""
    return x[..., :7]


def to_state13(x: Array, *, slope: Slope | None = None) -> Array:
    """13-D states of plant states.

    By default planar (z = 0, yaw-only quaternion), in the slope plane's own coordinates, like the
    DBM. With ``slope`` the pose is tilted onto that plane in 3-D (the car's z-axis along its
    normal), as a real odometry would report it; body-frame velocities are the same either way.
    """
    planar = from_planar(x[..., 0], x[..., 1], x[..., 2], x[..., 3], x[..., 4], x[..., 5])
    if slope is None or slope.grade == 0.0:
        return planar
    xp = namespace(x)
    beta, phi = slope.grade, slope.uphill_heading
    kx, ky = math.sin(phi), -math.cos(phi)     # tilt axis: uphill direction x world z
    s, c = math.sin(0.5 * beta), math.cos(0.5 * beta)
    px, py = x[..., 0], x[..., 1]
    along = kx * px + ky * py
    sz, cz = planar[..., 5], planar[..., 6]
    pos = [px * math.cos(beta) + kx * along * (1.0 - math.cos(beta)),
           py * math.cos(beta) + ky * along * (1.0 - math.cos(beta)),
           (kx * py - ky * px) * math.sin(beta)]
    quat = [cz * kx * s + ky * s * sz, cz * ky * s - kx * s * sz, c * sz, c * cz]
    return xp.stack([*pos, *quat, *(planar[..., i] for i in range(7, 13))], -1)


# --- odometry noise -----------------------------------------------------------------------------------


class OdometryNoise(NamedTuple):
    """Standard deviations of white odometry noise, per axis."""

    position: float = 0.0          # m
    orientation: float = 0.0       # rad, a small body-frame rotation
    linear_velocity: float = 0.0   # m/s
    angular_velocity: float = 0.0  # rad/s


def corrupt_odometry(state: Array, noise: OdometryNoise, *, generator: Generator | None) -> Array:
    """A noisy copy of 13-D states: Gaussian position, orientation (rotation vector), velocity noise."""
    xp = namespace(state)
    z = _noise_sample(tuple(state.shape[:-1]) + (12,), state, generator)
    pos = state[..., 0:3] + noise.position * z[..., 0:3]
    quat = quat_mul(state[..., 3:7], quat_from_rotvec(noise.orientation * z[..., 3:6]))
    lin = state[..., 7:10] + noise.linear_velocity * z[..., 6:9]
    ang = state[..., 10:13] + noise.angular_velocity * z[..., 9:12]
    return xp.concatenate([pos, quat, lin, ang], -1)


# --- the matching DBM ---------------------------------------------------------------------------------


def linearised_dbm_params(vehicle: PlantParams, terrain: Terrain | str) -> DBMParams:
    """DBM parameters that reproduce the plant's linear (small-slip) regime on ``terrain``'s base surface.

    - cornering stiffness = ``B C F_z0 * stiffness_scale`` per axle: the magic formula's slope at zero
      slip (``B`` is scaled by ``1/mu`` and ``D = d mu F_z``, so mu cancels); ``F_z0`` is the static
      axle load on the slope plane, hitch load included;
    - the ESC lag becomes the DBM's wheel time constant and the speed-loop gain its drive constant;
    - rolling resistance ``C_r = c_rr N`` (vehicle + terrain + the cart's wheels), drag unchanged;
    - mass and yaw inertia include the cart (``m + m_c``, ``I + m_c l_h^2``).

    Not captured: saturation, combined slip, load transfer, tire relaxation, drivetrain inertia,
    motor limits, the servo lag and the transport delay (shift the DBM's inputs by ``delay_steps``).
    """
    terrain = _as_terrain(terrain)
    c = _coeffs(vehicle, terrain, np.zeros(()))
    fz_f = c.zf_num / c.length
    fz_r = c.n_total - fz_f
    scale = terrain.stiffness_scale
    cart = terrain.cart
    m_c = cart.mass if cart else 0.0
    l_h = cart.hitch_distance if cart else 0.0
    return DBMParams(
        mass=vehicle.mass + m_c,
        yaw_inertia=vehicle.yaw_inertia + m_c * l_h * l_h,
        l_f=vehicle.l_f,
        l_r=vehicle.l_r,
        steer_max=vehicle.steer_max,
        wheel_speed_min=vehicle.wheel_speed_min,
        wheel_speed_max=vehicle.wheel_speed_max,
        wheel_time_constant=vehicle.esc_time_constant,
        drive_constant=vehicle.drive_constant,
        cornering_stiffness_front=vehicle.tire_b_lat_front * vehicle.tire_c_lat * scale * fz_f,
        cornering_stiffness_rear=vehicle.tire_b_lat_rear * vehicle.tire_c_lat * scale * fz_r,
        rolling_resistance=(vehicle.rolling_resistance + terrain.rolling_resistance) * c.n_total + c.cart_roll,
        drag_coefficient=vehicle.drag_coefficient,
    )


PLANT_SPEC = "plant:"


def dbm_params_for(spec: str) -> DBMParams:
    """DBM parameters named by ``spec``: a vehicle preset or YAML path (``dbm.load_params``), or
    ``plant:<terrain>`` for this plant's linearisation on that terrain (``linearised_dbm_params``)."""
    if spec.startswith(PLANT_SPEC):
        return linearised_dbm_params(PlantParams(), spec[len(PLANT_SPEC):])
    return dbm.load_params(spec)


# --- convenience wrapper ------------------------------------------------------------------------------


class TerrainPlant:
    """A vehicle on a terrain, with optional process and odometry noise: the mock car's physics.

    ``generator`` (numpy or torch Generator, or an int seed for a numpy one) drives both noises.
    """

    def __init__(self, vehicle: PlantParams | None = None, terrain: Terrain | str = "road", *,
                 dt: float = DT, process_noise: Sequence[float] | None = None,
                 odometry_noise: OdometryNoise | None = None, generator: Seed = None) -> None:
        self.vehicle = vehicle if vehicle is not None else PlantParams()
        self.terrain = _as_terrain(terrain)
        self.dt = float(dt)
        self.process_noise = process_noise
        self.odometry_noise = odometry_noise
        self.generator = _make_generator(generator)
        if (process_noise is not None or odometry_noise is not None) and self.generator is None:
            raise ValueError("TerrainPlant: noise needs generator= a seed, numpy Generator or torch Generator")

    @property
    def state_dim(self) -> int:
        return state_dim(self.vehicle)

    def initial_state(self, batch_shape: tuple[int, ...] = (), **fields: Any) -> Array:
        return initial_state(self.vehicle, batch_shape, **fields)

    def step(self, x: Array, u: Array) -> Array:
        return step(x, u, self.vehicle, self.terrain, self.dt, process_noise=self.process_noise,
                    generator=self.generator)

    def rollout(self, x0: Array, actions: Array) -> Array:
        return rollout(x0, actions, self.vehicle, self.terrain, self.dt, process_noise=self.process_noise,
                       generator=self.generator)

    def to_state13(self, x: Array, *, tilted: bool = False) -> Array:
        return to_state13(x, slope=self.terrain.slope if tilted else None)

    def observe(self, x: Array, *, tilted: bool = False) -> Array:
        """The 13-D state as odometry reports it (with ``odometry_noise`` if set)."""
        state = self.to_state13(x, tilted=tilted)
        if self.odometry_noise is None:
            return state
        return corrupt_odometry(state, self.odometry_noise, generator=self.generator)

    def forces(self, x: Array) -> PlantForces:
        return forces(x, self.vehicle, self.terrain)

    def dbm_params(self) -> DBMParams:
        return linearised_dbm_params(self.vehicle, self.terrain)
