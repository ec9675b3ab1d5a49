"""The 13-D vehicle state used everywhere in OptCar (DESIGN.md, "Conventions").

``[px, py, pz, qx, qy, qz, qw, vx, vy, vz, wx, wy, wz]``: world position, the body-to-world
orientation as a unit quaternion in ROS order (x, y, z, w), and the linear and angular velocity
in the body frame. Arrays are batched over any leading dimensions; numpy and torch both work.
"""

from __future__ import annotations

from typing import NamedTuple

from .backend import Array, namespace

__all__ = [
    "STATE_DIM",
    "FIELDS",
    "POS",
    "QUAT",
    "LIN_VEL",
    "ANG_VEL",
    "PX", "PY", "PZ", "QX", "QY", "QZ", "QW", "VX", "VY", "VZ", "WX", "WY", "WZ",
    "PlanarState",
    "from_planar",
    "to_planar",
    "yaw_of",
]

FIELDS: tuple[str, ...] = (
    "px", "py", "pz", "qx", "qy", "qz", "qw", "vx", "vy", "vz", "wx", "wy", "wz",
)
STATE_DIM = len(FIELDS)
PX, PY, PZ, QX, QY, QZ, QW, VX, VY, VZ, WX, WY, WZ = range(STATE_DIM)

POS = slice(PX, PZ + 1)
QUAT = slice(QX, QW + 1)
LIN_VEL = slice(VX, VZ + 1)
ANG_VEL = slice(WX, WZ + 1)


class PlanarState(NamedTuple):
    """The planar part of a 13-D state: what a yaw-only model (DBM, plant) evolves."""

    px: Array
    py: Array
    yaw: Array
    v_long: Array
    v_lat: Array
    yaw_rate: Array


def from_planar(px: Array, py: Array, yaw: Array, v_long: Array, v_lat: Array, yaw_rate: Array) -> Array:
    """13-D states with z = 0, roll = pitch = 0 and the yaw as a quaternion about +z."""
    xp = namespace(px, py, yaw, v_long, v_lat, yaw_rate)
    zero = xp.zeros_like(px)
    half = 0.5 * yaw
    return xp.stack(
        [px, py, zero, zero, zero, xp.sin(half), xp.cos(half),
         v_long, v_lat, zero, zero, zero, yaw_rate],
        -1,
    )


def yaw_of(state: Array) -> Array:
    """Yaw (rotation about world +z) of the orientation in a 13-D state, in (-pi, pi]."""
    xp = namespace(state)
    qx, qy, qz, qw = (state[..., i] for i in (QX, QY, QZ, QW))
    return xp.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def to_planar(state: Array) -> PlanarState:
    """The planar components of 13-D states (out-of-plane parts are dropped)."""
    return PlanarState(
        state[..., PX], state[..., PY], yaw_of(state),
        state[..., VX], state[..., VY], state[..., WZ],
    )
