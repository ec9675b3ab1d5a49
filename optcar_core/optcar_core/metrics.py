"""Tracking and prediction metrics (numpy or torch in, the same kind out).

The one implementation of these errors: the trainer's validation (torch, on its device), the
open-loop evaluation, the replay of recorded drives (numpy) and the tests all call it, so a number
called ``ade_pos_10`` means the same everywhere.

Names used below:

- TTE (trajectory tracking error): the mean over time of the distance from the vehicle
  position to the closest point of the continuous reference curve (the projection onto the
  polyline's segments, never the nearest vertex).
- VTE (velocity tracking error): the mean over time of ``|v - v_ref|``.
- Per-step errors of predicted trajectories ``pred[..., N, D]`` against ``true[..., N, D]``:
  ``e_pos,k = ‖pred_k - true_k‖`` (Euclidean over the last axis, ``position_errors``) and, for
  headings ``ψ[..., N]``, ``e_yaw,k = |wrap(ψ^_k - ψ_k)|`` (``yaw_errors``).
- ADE / FDE (average / final displacement error) at horizon ``H`` (a prefix of ``H`` steps, e.g.
  10, 25 or 50; ``N`` by default): ``mean_{k < H} e_k`` and ``e_{H-1}``. ``ade``/``fde``/
  ``ade_yaw``/``fde_yaw`` also average over all batch dimensions (a scalar); ``horizon_errors``
  keeps one value per trajectory (window) under the names of the training logs, ``ade_pos_H``,
  ``fde_pos_H``, ``ade_yaw_H``, ``fde_yaw_H``, for running means and breakdowns by group.
  Pass positions (``state[..., :2]``, ``state[..., POS]``), not full states.
- ``RunningMeans``: means of such per-window values over many batches, summed in float64 where
  the values live (a CUDA tensor stays on its GPU: no host sync until the means are read).

The metrics reduce to a scalar (a 0-d array or tensor), except that ``tte`` and ``vte`` keep
leading batch dimensions (one value per trajectory), as do the per-step and per-window functions.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Iterable, Mapping

import numpy as np
import torch

from .backend import Array, as_floating, is_torch, like, namespace
from .reference import wrap_angle

if TYPE_CHECKING:
    from .reference import ReferencePath

__all__ = [
    "tte",
    "vte",
    "ade",
    "fde",
    "ade_yaw",
    "fde_yaw",
    "position_errors",
    "yaw_errors",
    "fitting_horizons",
    "horizon_means",
    "horizon_finals",
    "horizon_errors",
    "RunningMeans",
]


def tte(xy: Array, path: ReferencePath) -> Array:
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


def _pair(pred: Array, true: Array, *, name: str, min_ndim: int) -> tuple[Array, Array]:
    """``pred`` and ``true`` as floating arrays of one kind and the same shape.

    A numpy partner of a tensor becomes a tensor of that tensor's dtype and device; two tensors
    are left as they are (torch promotes their dtypes as in any subtraction), so a float32
    prediction is compared in float32 and a CUDA batch never leaves its device.
    """
    pred, true = as_floating(pred), as_floating(true)
    if is_torch(pred) != is_torch(true):
        if is_torch(pred):
            true = like(true, pred)
        else:
            pred = like(pred, true)
    if tuple(pred.shape) != tuple(true.shape):
        raise ValueError(f"{name}: pred shape {tuple(pred.shape)} != true shape {tuple(true.shape)}")
    if pred.ndim < min_ndim:
        raise ValueError(f"{name}: inputs need at least {min_ndim} dims, got shape {tuple(pred.shape)}")
    return pred, true


def _horizon(horizon: int | None, steps: int, *, name: str) -> int:
    """``horizon`` checked against the ``steps`` of the horizon axis (``None``: all of them)."""
    if horizon is None:
        return steps
    if isinstance(horizon, bool) or int(horizon) != horizon or not 1 <= horizon <= steps:
        raise ValueError(f"{name}: horizon must be in [1, {steps}], got {horizon}")
    return int(horizon)


def position_errors(pred: Array, true: Array) -> Array:
    """Per-step Euclidean error ``‖pred_k - true_k‖`` over the last axis: ``(..., N, D)`` -> ``(..., N)``.

    The norm is ``torch.linalg.vector_norm`` / ``np.linalg.norm``, the functions the trainer and the
    replay used before they shared this module, so their logged values did not move.
    """
    pred, true = _pair(pred, true, name="position_errors", min_ndim=1)
    diff = pred - true
    if is_torch(diff):
        return torch.linalg.vector_norm(diff, dim=-1)
    return np.linalg.norm(diff, axis=-1)


def yaw_errors(pred_yaw: Array, true_yaw: Array) -> Array:
    """Per-step absolute wrapped yaw error ``|wrap(ψ^ - ψ)|`` (rad, in ``[0, π]``), same shape as the inputs."""
    pred_yaw, true_yaw = _pair(pred_yaw, true_yaw, name="yaw_errors", min_ndim=0)
    return namespace(pred_yaw).abs(wrap_angle(pred_yaw - true_yaw))


def fitting_horizons(horizons: Iterable[int], steps: int) -> tuple[int, ...]:
    """The asked ``horizons`` that fit a prediction of ``steps`` steps, sorted and unique, else ``(steps,)``.

    A model that predicts fewer steps than every asked horizon is still scored, at its own length.
    """
    return tuple(sorted({int(h) for h in horizons if h <= steps})) or (int(steps),)


def _checked_horizons(err: Array, horizons: Iterable[int], name: str) -> tuple[int, ...]:
    if err.ndim < 1:
        raise ValueError(f"{name}: per-step errors need a horizon axis, got shape {tuple(err.shape)}")
    return tuple(_horizon(h, err.shape[-1], name=name) for h in horizons)


def horizon_means(err: Array, horizons: Iterable[int], *, name: str) -> dict[str, Array]:
    """``{f"{name}_{h}": mean of err[..., :h] over the last axis}`` for each ``h``: ``(..., N)`` -> ``(...)`` each.

    With ``name="ade_pos"`` and position errors this is the per-window ADE; with the absolute
    action errors of an inverse model (``name="mae_v"``) its mean absolute error over the prefix.
    """
    return {f"{name}_{h}": err[..., :h].mean(-1) for h in _checked_horizons(err, horizons, name)}


def horizon_finals(err: Array, horizons: Iterable[int], *, name: str) -> dict[str, Array]:
    """``{f"{name}_{h}": err[..., h - 1]}`` for each ``h``: the error at the last step of each prefix (FDE)."""
    return {f"{name}_{h}": err[..., h - 1] for h in _checked_horizons(err, horizons, name)}


def horizon_errors(pos_err: Array, yaw_err: Array, horizons: Iterable[int]) -> dict[str, Array]:
    """Per-window ADE and FDE of position and yaw at each horizon, from per-step errors ``(..., N)``.

    The keys are those of the training logs and the evaluation reports, by family then horizon:
    ``ade_pos_h``, ``fde_pos_h`` (the unit of ``pos_err``) and ``ade_yaw_h``, ``fde_yaw_h`` (rad);
    each value keeps the leading dimensions ``(...)``, one entry per window, for running means
    (``RunningMeans``) and breakdowns by speed or label.
    """
    horizons = tuple(horizons)
    out: dict[str, Array] = {}
    for family, err in (("pos", pos_err), ("yaw", yaw_err)):
        out.update(horizon_means(err, horizons, name=f"ade_{family}"))
        out.update(horizon_finals(err, horizons, name=f"fde_{family}"))
    return out


def ade(pred: Array, true: Array, *, horizon: int | None = None) -> Array:
    """Mean Euclidean error over the first ``horizon`` steps and the batch; ``(..., N, D)`` in."""
    pred, true = _pair(pred, true, name="ade", min_ndim=2)
    h = _horizon(horizon, pred.shape[-2], name="ade")
    return position_errors(pred[..., :h, :], true[..., :h, :]).mean()


def fde(pred: Array, true: Array, *, horizon: int | None = None) -> Array:
    """Mean over the batch of the Euclidean error at step ``horizon - 1``; ``(..., N, D)`` in."""
    pred, true = _pair(pred, true, name="fde", min_ndim=2)
    h = _horizon(horizon, pred.shape[-2], name="fde")
    return position_errors(pred[..., h - 1, :], true[..., h - 1, :]).mean()


def ade_yaw(pred_yaw: Array, true_yaw: Array, *, horizon: int | None = None) -> Array:
    """Mean absolute wrapped yaw error over the first ``horizon`` steps and the batch; ``(..., N)`` in."""
    pred_yaw, true_yaw = _pair(pred_yaw, true_yaw, name="ade_yaw", min_ndim=1)
    h = _horizon(horizon, pred_yaw.shape[-1], name="ade_yaw")
    return yaw_errors(pred_yaw[..., :h], true_yaw[..., :h]).mean()


def fde_yaw(pred_yaw: Array, true_yaw: Array, *, horizon: int | None = None) -> Array:
    """Mean over the batch of the absolute wrapped yaw error at step ``horizon - 1``; ``(..., N)`` in."""
    pred_yaw, true_yaw = _pair(pred_yaw, true_yaw, name="fde_yaw", min_ndim=1)
    h = _horizon(horizon, pred_yaw.shape[-1], name="fde_yaw")
    return yaw_errors(pred_yaw[..., h - 1], true_yaw[..., h - 1]).mean()


def _float64(x: Array) -> Array:
    """``x`` in float64, tensors on their device (sums of many float32 batches lose no precision)."""
    return x.double() if is_torch(x) else np.asarray(x, dtype=np.float64)


class RunningMeans:
    """Means of per-window values over many batches, for validation and evaluation loops.

    Each name keeps a float64 sum of the same kind and device as its values and the loop counts the
    windows on the host, so adding a CUDA batch is a few on-device additions and never waits for
    the GPU; the means are read once, after the loop (``totals`` first when ranks must sum them).
    """

    def __init__(self) -> None:
        self._sums: dict[str, Array] = {}
        self.windows = 0  # windows added so far (a host integer: counting them needs no device work)

    def add(self, windows: int, per_window: Mapping[str, Array] | None = None, *,
            batch_means: Mapping[str, Array] | None = None) -> None:
        """Add a batch of ``windows`` windows.

        Each ``per_window`` value holds one entry per window (``(windows,)``, e.g. from
        ``horizon_errors``) and is summed; each ``batch_means`` value is a 0-d mean over the same
        windows (e.g. a loss) and weighs ``windows``.
        """
        for name, value in (per_window or {}).items():
            if tuple(value.shape) != (windows,):
                raise ValueError(f"RunningMeans.add: {name!r} has shape {tuple(value.shape)}, expected ({windows},)")
            self._accumulate(name, _float64(value).sum())
        for name, value in (batch_means or {}).items():
            if getattr(value, "ndim", 0) != 0:
                raise ValueError(f"RunningMeans.add: batch mean {name!r} has shape {tuple(value.shape)}, expected ()")
            self._accumulate(name, _float64(value) * windows)
        self.windows += int(windows)

    def _accumulate(self, name: str, value: Array) -> None:
        self._sums[name] = self._sums[name] + value if name in self._sums else value

    def totals(self) -> tuple[list[str], Array]:
        """``(names sorted, sums in that order followed by the window count)`` as one float64 array.

        One ``all_reduce`` of the array sums several ranks; ``means_of`` divides it.
        """
        if not self._sums:
            raise ValueError("RunningMeans.totals: nothing was added")
        names = sorted(self._sums)
        first = self._sums[names[0]]
        if is_torch(first):
            count = torch.tensor(float(self.windows), dtype=torch.float64, device=first.device)
            return names, torch.stack([self._sums[n] for n in names] + [count])
        return names, np.stack([self._sums[n] for n in names] + [np.float64(self.windows)])

    @staticmethod
    def means_of(names: list[str], totals: Array) -> dict[str, float]:
        """``{name: sum / count}`` of ``totals`` (``RunningMeans.totals``' layout), as Python floats."""
        return {n: float(v) for n, v in zip(names, (totals[:-1] / totals[-1]).tolist())}

    def means(self) -> dict[str, float]:
        """The means of this process's batches (empty if none was added)."""
        return self.means_of(*self.totals()) if self._sums else {}
