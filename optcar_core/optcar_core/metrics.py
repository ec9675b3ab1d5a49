"""Tracking and prediction metrics (numpy or torch in, the same kind out).

Names used below:

- TTE (trajectory tracking error): the mean over time of the distance from the vehicle
  position to the closest point of the continuous reference curve (the projection onto the
  polyline's segments, never the nearest vertex).
- VTE (velocity tracking error): the mean over time of ``|v - v_ref|``.
- ADE / FDE (average / final displacement error) of predicted trajectories ``pred[..., N, D]``
  against ``true[..., N, D]``: the Euclidean error ``‖pred_k - true_k‖`` over the last axis,
  averaged over the horizon ``k < H`` and all batch dimensions (ADE), or taken at step
  ``k = H - 1`` and averaged over the batch (FDE). ``H`` is ``horizon`` (a prefix, e.g. 10, 25
  or 50 steps) and defaults to ``N``. Pass positions (``state[..., :2]`` or
  ``state[..., POS]``), not full states.
- The yaw variants use the absolute wrapped yaw error ``|wrap(ψ_pred - ψ_true)|``.

The metrics reduce to a scalar (a 0-d array or tensor), except that ``tte`` and ``vte`` keep
leading batch dimensions (one value per trajectory).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .backend import Array, as_floating, is_torch, like, namespace
from .reference import wrap_angle

if TYPE_CHECKING:
    from .reference import Path

__all__ = ["tte", "vte", "ade", "fde", "ade_yaw", "fde_yaw"]



def tte(xy: Array, path: Path) -> Array:
    """Mean distance from positions ``xy`` ``(..., T, 2)`` to ``path``: ``(...)``."""
    xy = as_floating(xy)
    if xy.ndim < 2 or xy.shape[-1] != 2 or xy.shape[-2] == 0:
        raise ValueError(f"tte xy must have shape (..., T >= 1, 2), got {tuple(xy.shape)}")
    return path.closest(xy).distance.mean(-1)


def vte(speed: Array, v_ref: Array) -> Array:
    """Mean ``|speed - v_ref|`` over the last axis of ``speed`` ``(..., T)``.

    ``v_ref`` is a scalar or anything that broadcasts against ``speed`` (e.g. per step, ``(T,)``).
    """
    speed = as_floating(speed)
    if speed.ndim < 1 or speed.shape[-1] == 0:
        raise ValueError(f"vte speed must have shape (..., T >= 1), got {tuple(speed.shape)}")
    xp = namespace(speed)
    return xp.abs(speed - like(v_ref, speed)).mean(-1)


def _prefix(pred: Array, true: Array, horizon: int | None, *, name: str, min_ndim: int) -> tuple[Array, Array]:
    pred, true = as_floating(pred), as_floating(true)
    if is_torch(pred) or is_torch(true):
        ref = pred if is_torch(pred) else true
        pred, true = like(pred, ref), like(true, ref)
    if tuple(pred.shape) != tuple(true.shape):
        raise ValueError(f"{name}: pred shape {tuple(pred.shape)} != true shape {tuple(true.shape)}")
    if pred.ndim < min_ndim:
        raise ValueError(f"{name}: inputs need at least {min_ndim} dims, got shape {tuple(pred.shape)}")
    steps = pred.shape[-min_ndim]  # N: the horizon axis is the last (yaw) or next to last (positions)
    if horizon is None:
        horizon = steps
    if not 1 <= horizon <= steps:
        raise ValueError(f"{name}: horizon must be in [1, {steps}], got {horizon}")
    if min_ndim == 2:
        return pred[..., :horizon, :], true[..., :horizon, :]
    return pred[..., :horizon], true[..., :horizon]


def _displacement(pred: Array, true: Array) -> Array:
    xp = namespace(pred)
    return xp.sqrt(((pred - true) ** 2).sum(-1))


def ade(pred: Array, true: Array, *, horizon: int | None = None) -> Array:
    """Mean Euclidean error over the first ``horizon`` steps and the batch; ``(..., N, D)`` in."""
    pred, true = _prefix(pred, true, horizon, name="ade", min_ndim=2)
    return _displacement(pred, true).mean()


def fde(pred: Array, true: Array, *, horizon: int | None = None) -> Array:
    """Mean over the batch of the Euclidean error at step ``horizon - 1``; ``(..., N, D)`` in."""
    pred, true = _prefix(pred, true, horizon, name="fde", min_ndim=2)
    return _displacement(pred[..., -1, :], true[..., -1, :]).mean()


def ade_yaw(pred_yaw: Array, true_yaw: Array, *, horizon: int | None = None) -> Array:
    """Mean absolute wrapped yaw error over the first ``horizon`` steps and the batch; ``(..., N)`` in."""
    pred_yaw, true_yaw = _prefix(pred_yaw, true_yaw, horizon, name="ade_yaw", min_ndim=1)
    xp = namespace(pred_yaw)
    return xp.abs(wrap_angle(pred_yaw - true_yaw)).mean()


def fde_yaw(pred_yaw: Array, true_yaw: Array, *, horizon: int | None = None) -> Array:
    """Mean over the batch of the absolute wrapped yaw error at step ``horizon - 1``; ``(..., N)`` in."""
    pred_yaw, true_yaw = _prefix(pred_yaw, true_yaw, horizon, name="fde_yaw", min_ndim=1)
    xp = namespace(pred_yaw)
    return xp.abs(wrap_angle(pred_yaw[..., -1] - true_yaw[..., -1])).mean()
