"""Tests for optcar_core.metrics: TTE, VTE, ADE/FDE and their yaw variants."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from optcar_core.metrics import ade, ade_yaw, fde, fde_yaw, tte, vte
from optcar_core.reference import Path, figure8_point

# --------------------------------------------------------------------------------------- TTE


def test_tte_lateral_offset_on_straight():
    ref = Path.straight(20.0)
    x = np.linspace(1.0, 19.0, 50)
    # Every point is 0.5 m from the segment, whichever side: TTE = 0.5.
    assert float(tte(np.stack([x, np.full(50, 0.5)], -1), ref)) == pytest.approx(0.5, abs=1e-12)
    side = np.where(np.arange(50) % 2 == 0, 0.5, -0.5)
    assert float(tte(np.stack([x, side], -1), ref)) == pytest.approx(0.5, abs=1e-12)
    # Beyond the ends the distance is to the end points: (-3, 4) -> 5 and (23, 4) -> 5;
    # with (10, 1) -> 1 the mean is (5 + 5 + 1)/3 = 11/3.
    assert float(tte(np.array([[-3.0, 4.0], [23.0, 4.0], [10.0, 1.0]]), ref)) == pytest.approx(11 / 3)


def test_tte_circle_of_larger_radius():
    R, d, n = 5.0, 0.3, 1000
    ref = Path.circle(R, samples=n)
    phi = np.linspace(0.0, 2 * math.pi, 300, endpoint=False) + 0.0123
    xy = (R + d) * np.stack([np.cos(phi), np.sin(phi)], -1)
    # Chords sit inside the circle by at most the sagitta R(1 - cos(π/n)) = 2.47e-5 m,
    # so TTE is in [d, d + 2.47e-5].
    sagitta = R * (1 - math.cos(math.pi / n))
    value = float(tte(xy, ref))
    assert d <= value <= d + sagitta * 1.0001


def test_tte_uses_segments_not_vertices():
    # Points of the analytic figure-8 half-way between the vertices of a coarse polyline: TTE is
    # the chord gap (< κ h²/8 = 4.9e-3 m), whereas snapping to vertices would give about h/2.
    n = 250
    ref = Path.figure8(samples=n)
    theta = 2 * math.pi * (np.arange(n) + 0.5) / n
    f = figure8_point(theta)
    xy = np.stack([f.x, f.y], -1)
    assert float(tte(xy, ref)) < 5e-3
    snapped = np.min(np.linalg.norm(xy[:, None] - ref.xy[None, :-1], axis=-1), axis=1).mean()
    assert snapped > 0.08


def test_tte_batch_and_torch():
    ref = Path.straight(20.0)
    x = np.linspace(2.0, 18.0, 10)
    offsets = np.array([0.1, -0.2, 0.7])
    xy = np.stack([np.broadcast_to(x, (3, 10)), np.broadcast_to(offsets[:, None], (3, 10))], -1)
    # One TTE per trajectory: |offset|.
    assert_allclose(tte(xy, ref), [0.1, 0.2, 0.7], atol=1e-12)
    t = tte(torch.as_tensor(xy), ref)
    assert isinstance(t, torch.Tensor)
    assert_allclose(t.numpy(), [0.1, 0.2, 0.7], atol=1e-12)
    with pytest.raises(ValueError, match="tte xy"):
        tte(np.zeros((5, 3)), ref)


# --------------------------------------------------------------------------------------- VTE


def test_vte_scalar_and_per_step():
    # |1.5-2| + |2.5-2| + |2-2| + |1-2| = 0.5 + 0.5 + 0 + 1 = 2, over 4 steps: 0.5.
    assert float(vte(np.array([1.5, 2.5, 2.0, 1.0]), 2.0)) == pytest.approx(0.5)
    # Per-step reference [1, 2, 3, 4] for speeds [1.5, 1.5, 3.5, 4]: (0.5 + 0.5 + 0.5 + 0)/4 = 0.375.
    assert float(vte(np.array([1.5, 1.5, 3.5, 4.0]), np.array([1.0, 2.0, 3.0, 4.0]))) == pytest.approx(0.375)
    # Batched: one value per run; the second run [6, 6] at 6 m/s has no error.
    assert_allclose(vte(np.array([[5.0, 7.0], [6.0, 6.0]]), 6.0), [1.0, 0.0])
    t = vte(torch.tensor([1.5, 2.5, 2.0, 1.0]), 2.0)
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
    assert float(t) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="vte speed"):
        vte(np.zeros(0), 2.0)


# ------------------------------------------------------------------------------------ ADE/FDE


def _example() -> tuple[np.ndarray, np.ndarray]:
    # Batch of 2, horizon 3, planar. Errors: run 0 -> 5 (3-4-5), 1, 10 (6-8-10); run 1 -> 1, 2, 0.
    pred = np.array([[[3.0, 4.0], [0.0, 1.0], [6.0, 8.0]], [[1.0, 0.0], [0.0, 2.0], [0.0, 0.0]]])
    true = np.zeros_like(pred)
    return pred + 1.0, true + 1.0  # a common offset changes nothing


def test_ade_fde_hand_values():
    pred, true = _example()
    # ADE = (5 + 1 + 10 + 1 + 2 + 0)/6 = 19/6; FDE = (10 + 0)/2 = 5.
    assert float(ade(pred, true)) == pytest.approx(19 / 6)
    assert float(fde(pred, true)) == pytest.approx(5.0)
    # horizon=2: ADE = (5 + 1 + 1 + 2)/4 = 2.25, FDE = (1 + 2)/2 = 1.5;
    # horizon=1: both (5 + 1)/2 = 3.
    assert float(ade(pred, true, horizon=2)) == pytest.approx(2.25)
    assert float(fde(pred, true, horizon=2)) == pytest.approx(1.5)
    assert float(ade(pred, true, horizon=1)) == pytest.approx(3.0)
    assert float(fde(pred, true, horizon=1)) == pytest.approx(3.0)
    # 3-D positions: an error of (1, 2, 2) has length 3.
    assert float(ade(np.array([[1.0, 2.0, 2.0]]), np.zeros((1, 3)))) == pytest.approx(3.0)
    # Extra batch dims are averaged too: stacking the example twice keeps the values.
    assert float(ade(np.stack([pred, pred]), np.stack([true, true]))) == pytest.approx(19 / 6)


def test_ade_fde_prefix_horizons():
    # A straight-line drift of 0.1 m per step: error at step k (0-based) is 0.1(k + 1).
    # ADE over a prefix H is 0.1(H + 1)/2, FDE 0.1 H: H = 10 -> 0.55, 1.0; 25 -> 1.3, 2.5;
    # 50 -> 2.55, 5.0.
    k = np.arange(50)
    true = np.zeros((4, 50, 2))
    pred = true.copy()
    pred[..., 0] = 0.1 * (k + 1)
    for h, a, f in [(10, 0.55, 1.0), (25, 1.3, 2.5), (50, 2.55, 5.0), (None, 2.55, 5.0)]:
        assert float(ade(pred, true, horizon=h)) == pytest.approx(a)
        assert float(fde(pred, true, horizon=h)) == pytest.approx(f)


def test_yaw_variants_wrap():
    # Errors wrap(3 - (-3)) = 6 - 2π -> |.| = 0.283185 and 0.5: ADE = 0.391593, FDE = 0.5.
    pred = np.array([[3.0, 0.5]])
    true = np.array([[-3.0, 0.0]])
    assert float(ade_yaw(pred, true)) == pytest.approx((2 * math.pi - 6 + 0.5) / 2)
    assert float(fde_yaw(pred, true)) == pytest.approx(0.5)
    assert float(fde_yaw(pred, true, horizon=1)) == pytest.approx(2 * math.pi - 6)
    # An error of exactly π counts as π.
    assert float(ade_yaw(np.array([math.pi]), np.array([0.0]))) == pytest.approx(math.pi)


def test_prediction_metrics_torch_matches_numpy():
    rng = np.random.default_rng(0)
    pred, true = rng.normal(size=(2, 8, 50, 3))
    yp, yt = rng.uniform(-4, 4, size=(2, 8, 50))
    for fn, a, b in [(ade, pred, true), (fde, pred, true), (ade_yaw, yp, yt), (fde_yaw, yp, yt)]:
        for h in (10, 25, 50):
            expected = float(fn(a, b, horizon=h))
            got = fn(torch.as_tensor(a), torch.as_tensor(b), horizon=h)
            assert isinstance(got, torch.Tensor) and got.ndim == 0
            assert float(got) == pytest.approx(expected, rel=1e-12)
    # float32 tensors stay float32; a numpy partner is converted to the tensor's kind.
    got = ade(torch.as_tensor(pred, dtype=torch.float32), true)
    assert got.dtype == torch.float32
    assert float(got) == pytest.approx(float(ade(pred, true)), rel=1e-5)


def test_prediction_metrics_validation():
    pred, true = _example()
    with pytest.raises(ValueError, match="horizon must be in \\[1, 3\\]"):
        ade(pred, true, horizon=4)
    with pytest.raises(ValueError, match="horizon"):
        fde(pred, true, horizon=0)
    with pytest.raises(ValueError, match="shape"):
        ade(pred, true[:, :2])
    with pytest.raises(ValueError, match="ade_yaw"):
        ade_yaw(np.zeros(3), np.zeros(4))
