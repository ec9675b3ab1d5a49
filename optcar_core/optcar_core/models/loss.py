r"""Training losses (paper, appendix A, Eq. loss).

For predicted and true body-frame increments over a horizon of ``N`` steps::

    L_pos  = sum_k || dp^_k - dp_k ||^2
    L_quat = sum_k d_geo(dq^_k, dq_k)            (geometry.quat_geodesic; the same for dq and -dq)
    L      = lambda_p L_pos + lambda_q L_quat     (lambda_p = 1.0, lambda_q = 0.3)

each summed over the horizon and averaged over the batch (every leading dimension). The IKD
baseline regresses actions: ``L_act = sum_k sum_j w_j (a^_kj - a_kj)^2``, averaged over the batch.
Inputs are torch tensors or numpy arrays; the terms come back as the same kind (0-d).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

from ..backend import Array, like
from ..geometry import quat_geodesic

__all__ = ["LossTerms", "fkd_loss", "ikd_loss"]


class LossTerms(NamedTuple):
    total: Array  # lambda_p * position + lambda_q * rotation
    position: Array  # L_pos, unweighted
    rotation: Array  # L_quat (rad), unweighted


def _check_pair(pred: Array, true: Array, size: int, name: str) -> None:
    if pred.ndim < 2 or pred.shape[-1] != size:
        raise ValueError(f"pred_{name} must have shape (..., N, {size}), got {tuple(pred.shape)}")
    if tuple(pred.shape) != tuple(true.shape):
        raise ValueError(f"pred_{name} and true_{name} must have the same shape, "
                         f"got {tuple(pred.shape)} and {tuple(true.shape)}")


def fkd_loss(pred_dp: Array, pred_dq: Array, true_dp: Array, true_dq: Array, *,
             lambda_p: float = 1.0, lambda_q: float = 0.3) -> LossTerms:
    """The FKD loss of increments ``dp (..., N, 3)`` and unit ``dq (..., N, 4)``."""
    _check_pair(pred_dp, true_dp, 3, "dp")
    _check_pair(pred_dq, true_dq, 4, "dq")
    if pred_dp.shape[:-1] != pred_dq.shape[:-1]:
        raise ValueError(f"pred_dp {tuple(pred_dp.shape)} and pred_dq {tuple(pred_dq.shape)} must cover the "
                         "same batch and steps")
    position = ((pred_dp - true_dp) ** 2).sum(-1).sum(-1).mean()
    rotation = quat_geodesic(pred_dq, true_dq).sum(-1).mean()
    return LossTerms(lambda_p * position + lambda_q * rotation, position, rotation)


def ikd_loss(pred_actions: Array, true_actions: Array, *, weights: Sequence[float] | None = None) -> Array:
    """Squared error of actions ``(..., N, 2)``, summed over the horizon (optionally weighted per channel)."""
    _check_pair(pred_actions, true_actions, 2, "actions")
    sq = (pred_actions - true_actions) ** 2
    if weights is not None:
        if len(weights) != sq.shape[-1]:
            raise ValueError(f"weights must have one entry per action channel ({sq.shape[-1]}), got {len(weights)}")
        sq = sq * like(list(weights), sq)
    return sq.sum(-1).sum(-1).mean()
