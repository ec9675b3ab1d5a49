r"""The dynamic bicycle model (DBM) with wheel-velocity actuation, exactly as the paper's appendix C.

State ``x = [px, py, yaw, v_long, v_lat, r, v_w]`` (world position, yaw, body-frame velocities, yaw
rate, wheel-edge speed) and input ``u = [d_w, steer]`` (commanded wheel-edge speed in m/s, steering
angle in rad). With the clamped inputs ``d~ = clip(d_w, v_w_min, v_w_max)`` and
``psi~ = clip(steer, -psi_max, psi_max)``::

    alpha_f = psi~ - atan2(v_lat + r l_f, v_long)         front slip angle
    alpha_r =      - atan2(v_lat - r l_r, |v_long|)       rear slip angle
    F_drive = C_a (v_w - v_long) / 2                      on each axle
    F_f = C_tf alpha_f,  F_r = C_tr alpha_r               tire lateral forces
    F_roll = C_r sign(v_long),  F_drag = C_d v_long |v_long|
    F_long = F_drive cos psi~ + F_drive - F_f sin psi~ - F_roll - F_drag
    F_lat  = F_drive sin psi~ + F_f cos psi~ + F_r
    tau_z  = F_drive l_f sin psi~ + F_f l_f cos psi~ - F_r l_r

    d(px)/dt = v_long cos(yaw) - v_lat sin(yaw)     d(v_long)/dt = F_long / m + v_lat r
    d(py)/dt = v_long sin(yaw) + v_lat cos(yaw)     d(v_lat)/dt  = F_lat / m - v_long r
    d(yaw)/dt = r                                   d(r)/dt      = tau_z / I
                                                    d(v_w)/dt    = (d~ - v_w) / T_w

``step`` integrates this with one RK4 step of length ``dt``, holding ``u`` over the step. Every
function takes numpy arrays or torch tensors (any device, float32 or float64), batched over leading
dimensions, and returns the same kind. Parameters are floats, or arrays of shape ``(B,)`` for a batch
of B different vehicles (the last batch dimension of ``x``).
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from ..backend import Array, FloatOrArray, clip, like, namespace
from ..config import (
    ConfigError,
    is_positive_number,
    load_preset,
    preset_names,
    read_yaml,
    record_from_mapping,
    save_record,
)
from ..state import from_planar, to_planar

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "STATE_FIELDS",
    "X_DIM",
    "U_DIM",
    "Source",
    "PARAM_SOURCES",
    "DBMParams",
    "coefficients",
    "DELAY_KEY",
    "ENVELOPE_KEY",
    "Identified",
    "load_params",
    "load_identified",
    "save_params",
    "vehicle_presets",
    "derivatives",
    "step",
    "rollout",
    "delayed_commands",
    "to_state13",
    "from_state13",
]

STATE_FIELDS: tuple[str, ...] = ("px", "py", "yaw", "v_long", "v_lat", "yaw_rate", "v_w")
X_DIM = len(STATE_FIELDS)
U_DIM = 2

_VEHICLE_DIR = Path(__file__).with_name("vehicles")


class Source(enum.Enum):
    """Where a DBM parameter comes from (the paper's Table, column "Src.")."""

    MEASURED = "measured"
    APPROXIMATED = "approximated"
    ASSUMED = "assumed"
    LIMIT = "limit"
    IDENTIFIED = "identified"


PARAM_SOURCES: dict[str, Source] = {
    "mass": Source.MEASURED,
    "yaw_inertia": Source.APPROXIMATED,
    "l_f": Source.ASSUMED,
    "l_r": Source.ASSUMED,
    "steer_max": Source.LIMIT,
    "wheel_speed_min": Source.LIMIT,
    "wheel_speed_max": Source.LIMIT,
    "wheel_time_constant": Source.IDENTIFIED,
    "drive_constant": Source.IDENTIFIED,
    "cornering_stiffness_front": Source.IDENTIFIED,
    "cornering_stiffness_rear": Source.IDENTIFIED,
    "rolling_resistance": Source.IDENTIFIED,
    "drag_coefficient": Source.IDENTIFIED,
}

_POSITIVE = ("mass", "yaw_inertia", "l_f", "l_r", "wheel_time_constant")
_NON_NEGATIVE = ("steer_max", "drive_constant", "cornering_stiffness_front", "cornering_stiffness_rear",
                 "rolling_resistance", "drag_coefficient")


def _host_values(value: FloatOrArray) -> np.ndarray:
    import numpy as np

    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=float)


@dataclass(frozen=True)
class DBMParams:
    """Parameters of the DBM (SI units).

    Each field is a float, or an array or tensor of shape ``(B,)`` for a batch of B vehicles.
    """

    mass: float
    yaw_inertia: float
    l_f: float
    l_r: float
    steer_max: float
    wheel_speed_min: float
    wheel_speed_max: float
    wheel_time_constant: float
    drive_constant: float
    cornering_stiffness_front: float
    cornering_stiffness_rear: float
    rolling_resistance: float
    drag_coefficient: float

    def __post_init__(self) -> None:
        import numpy as np

        for name in _POSITIVE:
            values = _host_values(getattr(self, name))
            if not np.all(np.isfinite(values)) or np.any(values <= 0.0):
                raise ValueError(f"DBMParams.{name} must be positive and finite, got {getattr(self, name)!r}")
        for name in _NON_NEGATIVE:
            values = _host_values(getattr(self, name))
            if not np.all(np.isfinite(values)) or np.any(values < 0.0):
                raise ValueError(f"DBMParams.{name} must be non-negative and finite, got {getattr(self, name)!r}")
        lo, hi = _host_values(self.wheel_speed_min), _host_values(self.wheel_speed_max)
        if np.any(lo >= hi):
            raise ValueError("DBMParams.wheel_speed_min must be below wheel_speed_max, "
                             f"got {self.wheel_speed_min!r} >= {self.wheel_speed_max!r}")

    def as_arrays(self, ref: Array) -> "DBMParams":
        """Per-vehicle (array) fields converted once to ``ref``'s array kind, dtype and device.

        Float fields stay Python floats, the cheapest form in either backend. ``step`` converts
        array fields of another kind on every call; convert them once here for a GPU hot path.
        """
        return dataclasses.replace(self, **{name: like(value, ref) for name, value in self._items()
                                            if not isinstance(value, (int, float))})

    def _items(self) -> list[tuple[str, FloatOrArray]]:
        return [(f.name, getattr(self, f.name)) for f in dataclasses.fields(self)]

    def replace(self, **changes: Any) -> "DBMParams":
        return dataclasses.replace(self, **changes)


def vehicle_presets() -> list[str]:
    """Names of the vehicle YAML files shipped with the package."""
    return preset_names(_VEHICLE_DIR)


# The key of an ``optcar sysid`` file that holds the command delay identified with the parameters. It is
# not a DBM parameter (the DBM has no delay): the DBM-MPPI rollouts shift their actions by it.
DELAY_KEY = "command_delay_steps"
# not a DBM parameter either: the lateral acceleration (m/s^2) within which the data of the fit drove
# (``sysid``); the DBM's tires have no friction limit, so beyond it the model is an extrapolation, and
# ``optcar synth`` can keep its rollouts inside it.
ENVELOPE_KEY = "lateral_accel_envelope"


def _is_step_count(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


class Identified(NamedTuple):
    """A DBM parameters file: the parameters, the command delay identified with them (control steps) and
    the lateral-acceleration envelope of the data they were fitted on (m/s^2); each None where the file
    names none (a preset, or a file written before sysid wrote them)."""

    params: DBMParams
    delay_steps: int | None
    lateral_envelope: float | None = None


def load_params(name_or_path: str | Path = "target") -> DBMParams:
    """DBM parameters from a shipped preset name (``"target"``) or a YAML file path (an ``optcar sysid``
    file's command delay and envelope are read past: ``load_identified`` returns them)."""
    if Path(name_or_path).suffix in (".yaml", ".yml"):
        return load_identified(name_or_path).params
    return load_preset(DBMParams, _VEHICLE_DIR, name_or_path, kind="vehicle")


def load_identified(path: str | Path) -> Identified:
    """The parameters, the identified command delay (``DELAY_KEY``) and the data's lateral-acceleration
    envelope (``ENVELOPE_KEY``) of a YAML file; a delay that is not an integer >= 0, or an envelope that
    is not a positive number, is a ``ConfigError`` naming the file and the key."""
    data = read_yaml(path, "DBMParams")
    delay = envelope = None
    if isinstance(data, dict) and (DELAY_KEY in data or ENVELOPE_KEY in data):
        data = dict(data)
        delay = data.pop(DELAY_KEY, None)
        envelope = data.pop(ENVELOPE_KEY, None)
        if delay is not None and not _is_step_count(delay):
            raise ConfigError(f"{path}: field '{DELAY_KEY}' must be an integer >= 0 (control steps), got {delay!r}")
        if envelope is not None:
            if not is_positive_number(envelope):
                raise ConfigError(f"{path}: field '{ENVELOPE_KEY}' must be a positive number (m/s^2), got {envelope!r}")
            envelope = float(envelope)
    return Identified(record_from_mapping(DBMParams, data, source=str(path)), delay, envelope)


def save_params(params: DBMParams, path: str | Path, *, header: str = "", delay_steps: int | None = None,
                lateral_envelope: float | None = None) -> None:
    """Write parameters as YAML with the same keys that ``load_params`` reads, and ``delay_steps`` (the
    identified command delay) under ``DELAY_KEY`` and ``lateral_envelope`` under ``ENVELOPE_KEY`` when given."""
    if delay_steps is not None and not _is_step_count(delay_steps):
        raise ValueError(f"save_params: delay_steps must be an integer >= 0, got {delay_steps!r}")
    if lateral_envelope is not None and not is_positive_number(lateral_envelope):
        raise ValueError(f"save_params: lateral_envelope must be a positive number, got {lateral_envelope!r}")
    save_record(params, path, header=header)
    with Path(path).open("a") as f:
        if delay_steps is not None:
            f.write(f"{DELAY_KEY}: {delay_steps}\n")
        if lateral_envelope is not None:
            f.write(f"{ENVELOPE_KEY}: {float(lateral_envelope)!r}\n")


class _Coeffs(NamedTuple):
    """DBMParams as used by the hot path: floats as floats, arrays of the state's kind; no validation."""

    mass: FloatOrArray
    yaw_inertia: FloatOrArray
    l_f: FloatOrArray
    l_r: FloatOrArray
    steer_max: FloatOrArray
    wheel_speed_min: FloatOrArray
    wheel_speed_max: FloatOrArray
    wheel_time_constant: FloatOrArray
    drive_constant: FloatOrArray
    cornering_stiffness_front: FloatOrArray
    cornering_stiffness_rear: FloatOrArray
    rolling_resistance: FloatOrArray
    drag_coefficient: FloatOrArray


def coefficients(params: DBMParams | _Coeffs, ref: Array) -> _Coeffs:
    """``params`` ready for ``step`` and ``rollout`` on ``ref``'s kind (arrays converted once, not
    validated again): for a caller that steps the same vehicles many times."""
    if isinstance(params, _Coeffs):
        return params
    return _Coeffs(*(value if isinstance(value, (int, float)) else like(value, ref)
                     for _, value in params._items()))


class _Inputs(NamedTuple):
    d_w: Array
    steer: Array
    cos_steer: Array
    sin_steer: Array


def _clamped_inputs(u: Array, p: _Coeffs) -> _Inputs:
    xp = namespace(u)
    d_w = clip(u[..., 0], p.wheel_speed_min, p.wheel_speed_max)
    steer = clip(u[..., 1], -p.steer_max, p.steer_max)
    return _Inputs(d_w, steer, xp.cos(steer), xp.sin(steer))


def _derivatives(x: Array, inp: _Inputs, p: _Coeffs) -> Array:
    xp = namespace(x)
    _, _, yaw, v_long, v_lat, r, v_w = (x[..., i] for i in range(X_DIM))

    alpha_f = inp.steer - xp.atan2(v_lat + r * p.l_f, v_long)
    alpha_r = -xp.atan2(v_lat - r * p.l_r, xp.abs(v_long))
    f_drive = 0.5 * p.drive_constant * (v_w - v_long)
    f_front = p.cornering_stiffness_front * alpha_f
    f_rear = p.cornering_stiffness_rear * alpha_r
    f_roll = p.rolling_resistance * xp.sign(v_long)
    f_drag = p.drag_coefficient * v_long * xp.abs(v_long)

    cos_s, sin_s = inp.cos_steer, inp.sin_steer
    f_long = f_drive * cos_s + f_drive - f_front * sin_s - f_roll - f_drag
    f_lat = f_drive * sin_s + f_front * cos_s + f_rear
    tau_z = (f_drive * sin_s + f_front * cos_s) * p.l_f - f_rear * p.l_r

    cos_y, sin_y = xp.cos(yaw), xp.sin(yaw)
    return xp.stack(
        [
            v_long * cos_y - v_lat * sin_y,
            v_long * sin_y + v_lat * cos_y,
            r,
            f_long / p.mass + v_lat * r,
            f_lat / p.mass - v_long * r,
            tau_z / p.yaw_inertia,
            (inp.d_w - v_w) / p.wheel_time_constant,
        ],
        -1,
    )


def derivatives(x: Array, u: Array, params: DBMParams) -> Array:
    """Time derivative of the DBM state ``x (..., 7)`` under input ``u (..., 2)``."""
    p = coefficients(params, x)
    return _derivatives(x, _clamped_inputs(u, p), p)


def step(x: Array, u: Array, params: DBMParams | _Coeffs, dt: float) -> Array:
    """One RK4 step of length ``dt`` with ``u`` held over the step."""
    p = coefficients(params, x)
    inp = _clamped_inputs(u, p)
    k1 = _derivatives(x, inp, p)
    k2 = _derivatives(x + (0.5 * dt) * k1, inp, p)
    k3 = _derivatives(x + (0.5 * dt) * k2, inp, p)
    k4 = _derivatives(x + dt * k3, inp, p)
    return x + (dt / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


_NUMPY_BELOW = 10_000  # vehicles: below this, a CPU tensor rollout runs faster through numpy


def _numpy_is_faster(x0: Array, actions: Array, params: DBMParams | _Coeffs) -> bool:
    import torch

    tensors = (x0, actions)
    return (all(isinstance(t, torch.Tensor) and t.device.type == "cpu" and not t.requires_grad for t in tensors)
            and x0.numel() < _NUMPY_BELOW * X_DIM
            and not any(isinstance(v, torch.Tensor) for v in (params if isinstance(params, _Coeffs) else
                                                                [v for _, v in params._items()])))


def rollout(x0: Array, actions: Array, params: DBMParams, dt: float) -> Array:
    """States after each of the N actions: ``x0 (..., 7)``, ``actions (..., N, 2)`` -> ``(..., N, 7)``.

    Small CPU tensor batches (no grad) are integrated through numpy views, which is several times
    faster there than torch's per-operation overhead; the result is a tensor either way.
    """
    if _numpy_is_faster(x0, actions, params):
        import torch

        out = rollout(x0.detach().numpy(), actions.detach().numpy(), params, dt)
        return torch.from_numpy(out)
    xp = namespace(x0, actions)
    p = coefficients(params, x0)
    states = []
    x = x0
    for k in range(actions.shape[-2]):
        x = step(x, actions[..., k, :], p, dt)
        states.append(x)
    return xp.stack(states, -2)


def delayed_commands(commands: np.ndarray, delay: int) -> np.ndarray:
    """The commands in effect at each step ``(..., T, 2)`` when each acts ``delay`` steps after it was
    sent: ``a_{k - delay}`` at step ``k``, the first command held before it (a car rolling on it). The
    DBM has no delay of its own; ``sysid`` fits it, and ``synth`` rolls it out, through this."""
    import numpy as np

    if isinstance(delay, bool) or not isinstance(delay, int) or not 0 <= delay < commands.shape[-2]:
        raise ValueError(f"delay must be an integer in [0, {commands.shape[-2]}) steps, got {delay!r}")
    if not delay:
        return commands
    held = np.repeat(commands[..., :1, :], delay, -2)
    return np.concatenate([held, commands[..., :-delay, :]], -2)


def to_state13(x: Array) -> Array:
    """13-D state (z = 0, roll = pitch = 0, yaw as a quaternion, body-frame velocities)."""
    return from_planar(x[..., 0], x[..., 1], x[..., 2], x[..., 3], x[..., 4], x[..., 5])


def from_state13(state: Array, v_w: Array | None = None) -> Array:
    """DBM state from a 13-D state; the wheel speed defaults to ``v_long`` (rolling without slip)."""
    xp = namespace(state)
    planar = to_planar(state)
    wheel = planar.v_long if v_w is None else v_w + xp.zeros_like(planar.v_long)
    return xp.stack([*planar, wheel], -1)
