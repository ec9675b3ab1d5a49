"""Tests for optcar_core.models.loss: hand-derived values, double-cover invariance, shapes, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from numpy.testing import assert_allclose

from optcar_core import geometry as g
from optcar_core.models.loss import fkd_loss, ikd_loss

IDENTITY = [0.0, 0.0, 0.0, 1.0]


def about_z(angle: float) -> list[float]:
    return [0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)]


def hand_example(kind):
    # Batch of 2 windows, horizon 2.
    # Window 0: true dp = (1, 0, 0) then (0, 2, 0), predicted 0 -> 1 + 4 = 5; true dq turns 0.5 rad
    #           about z at step 1, predicted identity -> 0.5 rad.
    # Window 1: dp exact -> 0; true dq turns pi/2 about z at step 2 -> pi/2 rad.
    # Means over the batch: position (5 + 0) / 2 = 2.5, rotation (0.5 + pi/2) / 2.
    pred_dp = np.zeros((2, 2, 3))
    true_dp = np.array([[[1.0, 0, 0], [0, 2.0, 0]], [[0, 0, 0], [0, 0, 0]]])
    pred_dq = np.array([[IDENTITY, IDENTITY], [IDENTITY, IDENTITY]])
    true_dq = np.array([[about_z(0.5), IDENTITY], [IDENTITY, about_z(math.pi / 2)]])
    return tuple(kind(a) for a in (pred_dp, pred_dq, true_dp, true_dq))


@pytest.mark.parametrize("kind", [np.asarray, torch.as_tensor], ids=["numpy", "torch"])
def test_hand_derived_value(kind):
    terms = fkd_loss(*hand_example(kind))
    rotation = (0.5 + math.pi / 2) / 2
    assert_allclose(float(terms.position), 2.5, rtol=1e-12)
    assert_allclose(float(terms.rotation), rotation, rtol=1e-12)
    assert_allclose(float(terms.total), 2.5 + 0.3 * rotation, rtol=1e-12)
    weighted = fkd_loss(*hand_example(kind), lambda_p=2.0, lambda_q=0.0)
    assert_allclose(float(weighted.total), 5.0, rtol=1e-12)
    assert isinstance(terms.total, torch.Tensor) == (kind is torch.as_tensor)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), batch=st.integers(1, 4), steps=st.integers(1, 6))
def test_flipping_the_sign_of_any_quaternion_leaves_the_loss_unchanged(seed, batch, steps):
    rng = np.random.default_rng(seed)
    pred_dp, true_dp = rng.normal(size=(2, batch, steps, 3))
    pred_dq, true_dq = (g.quat_normalize(q) for q in rng.normal(size=(2, batch, steps, 4)))
    base = fkd_loss(pred_dp, pred_dq, true_dp, true_dq)
    flip_pred = np.where(rng.random((batch, steps, 1)) < 0.5, -1.0, 1.0)
    flip_true = np.where(rng.random((batch, steps, 1)) < 0.5, -1.0, 1.0)
    flipped = fkd_loss(pred_dp, flip_pred * pred_dq, true_dp, flip_true * true_dq)
    assert_allclose(np.array(flipped), np.array(base), rtol=1e-12, atol=1e-12)
    assert 0.0 <= base.rotation <= steps * math.pi + 1e-12


def test_loss_is_zero_with_finite_gradients_at_a_perfect_prediction():
    true_dp = torch.randn(3, 5, 3, dtype=torch.float64)
    true_dq = g.quat_from_rotvec(0.1 * torch.randn(3, 5, 3, dtype=torch.float64))
    pred_dp = true_dp.clone().requires_grad_()
    pred_dq = (-true_dq).clone().requires_grad_()  # the same rotations, other cover
    terms = fkd_loss(pred_dp, pred_dq, true_dp, true_dq)
    terms.total.backward()
    assert float(terms.total.detach()) == pytest.approx(0.0, abs=1e-12)
    assert torch.isfinite(pred_dp.grad).all() and torch.isfinite(pred_dq.grad).all()


def test_batch_mean_and_horizon_sum_over_several_leading_dims():
    # Every step off by (0, 0, 1): 1 per step, 4 steps -> L_pos = 4 whatever the batch shape.
    dp = torch.zeros(2, 3, 4, 3)
    dq = torch.tensor(IDENTITY).expand(2, 3, 4, 4)
    terms = fkd_loss(dp, dq, dp + torch.tensor([0.0, 0.0, 1.0]), dq)
    assert float(terms.position) == pytest.approx(4.0)
    assert float(terms.rotation) == 0.0


def test_shape_errors_name_the_argument():
    dp, dq = torch.zeros(2, 5, 3), torch.zeros(2, 5, 4)
    with pytest.raises(ValueError, match="pred_dp and true_dp"):
        fkd_loss(dp, dq, dp[:, :4], dq)
    with pytest.raises(ValueError, match="pred_dq"):
        fkd_loss(dp, dq[..., :3], dp, dq[..., :3])
    with pytest.raises(ValueError, match="same batch and steps"):
        fkd_loss(dp, dq[:, :4], dp, dq[:, :4])


def test_ikd_loss_hand_value_and_weights():
    # Window 0: errors (1, 0.5) and (0, 0) -> 1.25; window 1: (0, 0), (2, 0) -> 4. Mean 2.625.
    # Weighted (1, 4): 1 + 4 * 0.25 = 2 and 4 -> mean 3.
    pred = torch.zeros(2, 2, 2)
    true = torch.tensor([[[1.0, 0.5], [0.0, 0.0]], [[0.0, 0.0], [2.0, 0.0]]])
    assert float(ikd_loss(pred, true)) == pytest.approx(2.625)
    assert float(ikd_loss(pred, true, weights=(1.0, 4.0))) == pytest.approx(3.0)
    with pytest.raises(ValueError, match="weights"):
        ikd_loss(pred, true, weights=(1.0,))
    with pytest.raises(ValueError, match="pred_actions"):
        ikd_loss(pred[..., :1], true[..., :1])
