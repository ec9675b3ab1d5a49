"""Tests for optcar_core.metrics: TTE, VTE, ADE/FDE and their yaw variants, per-window errors, running means."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from optcar_core import metrics
from optcar_core.metrics import (
    RunningMeans,
    ade,
    ade_yaw,
    fde,
    fde_yaw,
    fitting_horizons,
    horizon_errors,
    horizon_finals,
    horizon_means,
    position_errors,
    tte,
    vte,
    yaw_errors,
)
from optcar_core.reference import ReferencePath, figure8_point, wrap_angle

# --------------------------------------------------------------------------------------- TTE


def test_tte_lateral_offset_on_straight():
    ref = ReferencePath.straight(20.0)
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
    ref = ReferencePath.circle(R, samples=n)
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
    ref = ReferencePath.figure8(samples=n)
    theta = 2 * math.pi * (np.arange(n) + 0.5) / n
    f = figure8_point(theta)
    xy = np.stack([f.x, f.y], -1)
    assert float(tte(xy, ref)) < 5e-3
    snapped = np.min(np.linalg.norm(xy[:, None] - ref.xy[None, :-1], axis=-1), axis=1).mean()
    assert snapped > 0.08


def test_tte_batch_and_torch():
    ref = ReferencePath.straight(20.0)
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


# ------------------------------------------------------------------- per-step and per-window errors


def _yaw_example() -> tuple[np.ndarray, np.ndarray]:
    # Errors: run 0 -> |wrap(6)| = 2π - 6 (0.2832), 0.5, |wrap(-6)| = 2π - 6; run 1 -> 0.1, 0.2, 0.3.
    return np.array([[3.0, 0.5, -3.0], [0.1, 0.2, 0.3]]), np.array([[-3.0, 0.0, 3.0], [0.0, 0.0, 0.0]])


def _old_trainer_errors(pred, true, pred_yaw, true_yaw, horizons):
    """``train.evaluate``'s forward-model errors as written before it called ``metrics`` (torch)."""
    pos_err = torch.linalg.norm(pred - true, dim=-1)
    yaw_err = wrap_angle(pred_yaw - true_yaw).abs()
    out = {}
    for h in horizons:
        out[f"ade_pos_{h}"] = pos_err[:, :h].mean(1)
        out[f"fde_pos_{h}"] = pos_err[:, h - 1]
        out[f"ade_yaw_{h}"] = yaw_err[:, :h].mean(1)
        out[f"fde_yaw_{h}"] = yaw_err[:, h - 1]
    return out


def _old_replay_errors(pred, true, pred_yaw, true_yaw, horizons):
    """``eval.replay``'s ``_errors`` and ``_metrics`` as written before they called ``metrics`` (numpy)."""
    e_pos = np.linalg.norm(pred - true, axis=-1)
    e_yaw = np.abs(wrap_angle(pred_yaw - true_yaw))
    out = {}
    for family, e in (("pos", e_pos), ("yaw", e_yaw)):
        for kind in ("ade", "fde"):
            for h in horizons:
                out[f"{kind}_{family}_{h}"] = e[:, :h].mean(1) if kind == "ade" else e[:, h - 1]
    return out


def test_horizon_errors_hand_values_and_the_old_trainer_and_replay_code():
    pred, true = _example()
    yp, yt = _yaw_example()
    c = 2 * math.pi - 6
    # Position errors [[5, 1, 10], [1, 2, 0]] (module docstring of _example), one value per run:
    # ade_pos_1 = fde_pos_1 = [5, 1]; ade_pos_2 = [(5 + 1)/2, (1 + 2)/2] = [3, 1.5], fde_pos_2 = [1, 2];
    # ade_pos_3 = [16/3, 3/3] = [5.333, 1], fde_pos_3 = [10, 0].
    # Yaw errors [[c, 0.5, c], [0.1, 0.2, 0.3]] with c = 2π - 6 = 0.2832:
    # ade_yaw_1 = fde_yaw_1 = [c, 0.1]; ade_yaw_2 = [(c + 0.5)/2, 0.15] = [0.3916, 0.15], fde_yaw_2 = [0.5, 0.2];
    # ade_yaw_3 = [(2c + 0.5)/3, 0.2] = [0.3555, 0.2], fde_yaw_3 = [c, 0.3].
    hand = {"ade_pos_1": [5, 1], "ade_pos_2": [3, 1.5], "ade_pos_3": [16 / 3, 1],
            "fde_pos_1": [5, 1], "fde_pos_2": [1, 2], "fde_pos_3": [10, 0],
            "ade_yaw_1": [c, 0.1], "ade_yaw_2": [(c + 0.5) / 2, 0.15], "ade_yaw_3": [(2 * c + 0.5) / 3, 0.2],
            "fde_yaw_1": [c, 0.1], "fde_yaw_2": [0.5, 0.2], "fde_yaw_3": [c, 0.3]}
    horizons = (1, 2, 3)
    got = horizon_errors(position_errors(pred, true), yaw_errors(yp, yt), horizons)
    # By family then horizon, the replay's (and the reports') order.
    assert list(got) == [f"{k}_{f}_{h}" for f in ("pos", "yaw") for k in ("ade", "fde") for h in horizons]
    for k, v in hand.items():
        assert_allclose(got[k], v, rtol=1e-12, atol=1e-15, err_msg=k)
    # The replay's numpy code, bit for bit.
    old = _old_replay_errors(pred, true, yp, yt, horizons)
    assert list(old) == list(got)
    for k in old:
        assert got[k].dtype == np.float64 and np.array_equal(got[k], old[k]), k
    # The trainer's torch code, bit for bit, in float32 as it runs (predictions cast by .float()).
    tp, tt, typ, tyt = (torch.as_tensor(x, dtype=torch.float32) for x in (pred, true, yp, yt))
    got_t = horizon_errors(position_errors(tp, tt), yaw_errors(typ, tyt), horizons)
    old_t = _old_trainer_errors(tp, tt, typ, tyt, horizons)
    assert set(old_t) == set(got_t)
    for k in old_t:
        assert got_t[k].dtype == torch.float32 and torch.equal(got_t[k], old_t[k]), k
    # The logged value is the mean over the windows, as the scalar functions give it.
    assert float(got["ade_pos_2"].mean()) == pytest.approx(float(ade(pred, true, horizon=2)))
    assert float(got["fde_yaw_3"].mean()) == pytest.approx(float(fde_yaw(yp, yt)))


def test_the_trainers_names_and_values_at_its_horizons():
    # Random 50-step predictions: the names of the validation logs (ade_pos_10 ... fde_yaw_50) and
    # values equal to the trainer's former code, on float32 and float64 tensors and on numpy.
    rng = np.random.default_rng(3)
    pred, true = rng.normal(size=(2, 16, 50, 3))
    yp, yt = rng.uniform(-4, 4, size=(2, 16, 50))
    names = {f"{k}_{f}_{h}" for k in ("ade", "fde") for f in ("pos", "yaw") for h in (10, 25, 50)}
    for dtype in (torch.float32, torch.float64):
        args = [torch.as_tensor(x, dtype=dtype) for x in (pred, true, yp, yt)]
        got = horizon_errors(position_errors(*args[:2]), yaw_errors(*args[2:]), (10, 25, 50))
        old = _old_trainer_errors(*args, (10, 25, 50))
        assert set(got) == set(old) == names
        for k in old:
            assert got[k].shape == (16,) and torch.equal(got[k], old[k]), (dtype, k)
    got = horizon_errors(position_errors(pred, true), yaw_errors(yp, yt), (10, 25, 50))
    old = _old_replay_errors(pred, true, yp, yt, (10, 25, 50))
    assert all(np.array_equal(got[k], old[k]) for k in old)


def test_per_step_errors_kinds_shapes_and_checks():
    pred, true = _example()
    e = position_errors(pred, true)
    assert e.shape == (2, 3)
    assert_allclose(e, [[5, 1, 10], [1, 2, 0]])
    # A numpy partner follows the tensor (dtype, kind); two tensors keep their dtypes.
    t = position_errors(torch.as_tensor(pred, dtype=torch.float32), true)
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
    assert_allclose(t.numpy(), e, rtol=1e-6)
    y = yaw_errors(np.array([math.pi, -math.pi, 7.0]), np.zeros(3))
    assert_allclose(y, [math.pi, math.pi, 7.0 - 2 * math.pi])
    assert float(yaw_errors(torch.tensor(0.25), torch.tensor(-0.25))) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="position_errors: pred shape"):
        position_errors(pred, true[:, :2])
    with pytest.raises(ValueError, match="yaw_errors"):
        yaw_errors(np.zeros(3), np.zeros(2))


def test_horizon_means_finals_and_fitting_horizons():
    err = np.array([[1.0, 2.0, 3.0, 6.0]])
    # Prefix means: h=1 -> 1, h=2 -> 1.5, h=4 -> 12/4 = 3; finals: 1, 2, 6.
    assert {k: v.tolist() for k, v in horizon_means(err, (1, 2, 4), name="mae_v").items()} == {
        "mae_v_1": [1.0], "mae_v_2": [1.5], "mae_v_4": [3.0]}
    assert {k: v.tolist() for k, v in horizon_finals(err, (1, 2, 4), name="fde_pos").items()} == {
        "fde_pos_1": [1.0], "fde_pos_2": [2.0], "fde_pos_4": [6.0]}
    with pytest.raises(ValueError, match="horizon must be in \\[1, 4\\], got 5"):
        horizon_means(err, (5,), name="x")
    with pytest.raises(ValueError, match="horizon must be in"):
        horizon_finals(err, (0,), name="x")
    with pytest.raises(ValueError, match="horizon axis"):
        horizon_means(np.float64(1.0), (1,), name="x")
    # Sorted and unique, those that fit; none fits -> the prediction's own length.
    assert fitting_horizons((50, 10, 25, 10, 80), 50) == (10, 25, 50)
    assert fitting_horizons((25, 10), 20) == (10,)
    assert fitting_horizons((60,), 50) == (50,)


def test_running_means_by_hand_numpy_and_torch():
    # Batches of 2 and 3 windows: per-window values [1, 2] and [3, 4, 5] -> 15/5 = 3; batch means
    # 0.5 (of 2 windows) and 2 (of 3 windows) -> (0.5*2 + 2*3)/5 = 7/5 = 1.4.
    for kind in (np.asarray, lambda x: torch.as_tensor(x, dtype=torch.float32)):
        r = RunningMeans()
        assert r.means() == {} and r.windows == 0
        r.add(2, {"e": kind([1.0, 2.0])}, batch_means={"loss": kind(0.5)})
        r.add(3, {"e": kind([3.0, 4.0, 5.0])}, batch_means={"loss": kind(2.0)})
        assert r.windows == 5
        names, totals = r.totals()
        assert names == ["e", "loss"]
        assert totals.dtype in (np.float64, torch.float64)
        assert_allclose(np.asarray(totals), [15.0, 7.0, 5.0])
        assert r.means() == pytest.approx({"e": 3.0, "loss": 1.4})
        # Two ranks' totals summed element-wise (what an all_reduce does) give the pooled means.
        assert RunningMeans.means_of(names, totals + totals) == pytest.approx({"e": 3.0, "loss": 1.4})
    with pytest.raises(ValueError, match="expected \\(2,\\)"):
        RunningMeans().add(2, {"e": np.zeros(3)})
    with pytest.raises(ValueError, match="batch mean"):
        RunningMeans().add(2, batch_means={"loss": np.zeros(2)})
    with pytest.raises(ValueError, match="nothing was added"):
        RunningMeans().totals()


def test_torch_path_needs_no_host_sync():
    # On the meta device every tensor has a shape but no data: anything that reads values on the
    # host (.item(), float(), .tolist(), data-dependent control flow) raises. The per-window errors
    # and the running sums go through; only reading the means needs the data.
    pred, true = torch.empty(8, 50, 3, device="meta"), torch.empty(8, 50, 3, device="meta")
    yp, yt = torch.empty(8, 50, device="meta"), torch.empty(8, 50, device="meta")
    r = RunningMeans()
    for _ in range(2):
        per = horizon_errors(position_errors(pred, true), yaw_errors(yp, yt), fitting_horizons((10, 25, 50), 50))
        r.add(8, per, batch_means={"val_loss": torch.empty((), device="meta")})
    names, totals = r.totals()  # 12 errors, the loss, then the window count
    assert totals.device.type == "meta" and totals.shape == (12 + 1 + 1,) and totals.dtype == torch.float64
    assert "ade_pos_10" in names and "fde_yaw_50" in names
    assert set(metrics.__all__) >= {"position_errors", "yaw_errors", "horizon_errors", "RunningMeans"}
