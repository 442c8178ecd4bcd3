"""Acc / Comp / NC (eval-protocol §1.4–1.7) on synthetic views: zero on GT, pre-alignment removes a
known scale and z-shift, a shifted cloud gives the brute-force NN distances before ICP and ~0 after."""
import numpy as np
import pytest

from eval_testlib import brute_nn, small_views, to_frame
from stac_jax.eval.geometry import lower_nanmedian
from stac_jax.eval.recon_metrics import (ReconEvalConfig, ReconMetrics, accuracy_completion,
                                         aggregate_recon, central_window_mask, cloud_metrics,
                                         prealign, recon_metrics)

NO_ICP = ReconEvalConfig(window=32, icp=None)
WITH_ICP = ReconEvalConfig(window=32)


def test_central_window_at_paper_size():
    mask = central_window_mask(392, 518)
    rows, cols = np.nonzero(mask)
    assert (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) == (84, 308, 147, 371)
    assert mask.sum() == 224 * 224
    with pytest.raises(ValueError, match="does not fit"):
        central_window_mask(100, 300, 224)


def test_lower_median_is_torch_nanmedian():
    assert lower_nanmedian(np.array([4.0, 1.0, 3.0, 2.0])) == 2.0  # torch: lower middle value
    assert lower_nanmedian(np.array([5.0, np.nan, 1.0, 3.0])) == 3.0
    assert np.isnan(lower_nanmedian(np.array([np.nan])))


def test_gt_as_prediction_gives_perfect_scores():
    pts, valid, c2w, _, _ = small_views()
    pred = to_frame(c2w[0], pts)  # the model predicts in the first camera's frame
    for config in (NO_ICP, WITH_ICP):
        m = recon_metrics(pts, valid, c2w[0], pred, config)
        assert m.acc == pytest.approx(0.0, abs=1e-9) and m.comp == pytest.approx(0.0, abs=1e-9)
        assert m.acc_med == pytest.approx(0.0, abs=1e-9)
        # identical clouds up to round-off; a few box-edge neighbourhoods are near-degenerate
        assert m.nc == pytest.approx(1.0, abs=1e-5) and m.nc_med == pytest.approx(1.0, abs=1e-9)
        assert m.num_points == int((valid & central_window_mask(48, 64, 32)[None]).sum())


def test_known_scale_and_depth_shift_are_prealigned_away():
    pts, valid, c2w, _, _ = small_views()
    pred = 3.0 * to_frame(c2w[0], pts) + [0.0, 0.0, 0.7]
    pred[~valid] = np.nan  # invalid pixels may hold anything
    gt_cam0 = to_frame(c2w[0], pts)
    _, pred_al, info = prealign(gt_cam0, pred, valid)
    assert info.factor == pytest.approx(1 / 3.0, rel=1e-9)
    assert info.shift_pred == pytest.approx(3.0 * info.shift_gt + 0.7, rel=1e-9)
    m = recon_metrics(pts, valid, c2w[0], pred, NO_ICP)
    assert m.acc == pytest.approx(0.0, abs=1e-9) and m.comp == pytest.approx(0.0, abs=1e-9)


def test_shifted_cloud_gives_bruteforce_distances_before_icp_and_zero_after():
    pts, valid, c2w, _, _ = small_views()
    shift = np.array([0.03, -0.02, 0.0])  # x/y: neither the z-shift nor the scale step touches it
    pred = to_frame(c2w[0], pts) + shift
    keep = valid & central_window_mask(48, 64, 32)[None]
    gt_cloud = to_frame(c2w[0], pts)[keep]
    d_acc, _ = brute_nn(gt_cloud + shift, gt_cloud)
    d_comp, _ = brute_nn(gt_cloud, gt_cloud + shift)
    m = recon_metrics(pts, valid, c2w[0], pred, NO_ICP)
    assert m.acc == pytest.approx(d_acc.mean(), rel=1e-9)
    assert m.acc_med == pytest.approx(np.median(d_acc), rel=1e-9)
    assert m.comp == pytest.approx(d_comp.mean(), rel=1e-9)
    assert m.acc > 0.005  # a real error, not a trivially zero metric
    fixed = recon_metrics(pts, valid, c2w[0], pred, WITH_ICP)
    assert fixed.acc < 1e-4 and fixed.comp < 1e-4
    assert fixed.nc > 0.999


def test_accuracy_completion_equal_bruteforce_reference():
    rng = np.random.default_rng(0)
    gt, pred = rng.uniform(size=(300, 3)), rng.uniform(size=(250, 3))
    gn = rng.normal(size=(300, 3))
    pn = rng.normal(size=(250, 3))
    gn /= np.linalg.norm(gn, axis=1, keepdims=True)
    pn /= np.linalg.norm(pn, axis=1, keepdims=True)
    out = accuracy_completion(gt, pred, gn, pn)
    d1, j1 = brute_nn(pred, gt)
    d2, j2 = brute_nn(gt, pred)
    nc1 = np.abs([gn[j] @ p for j, p in zip(j1, pn)])
    nc2 = np.abs([g @ pn[j] for g, j in zip(gn, j2)])
    expected = dict(acc=d1.mean(), acc_med=np.median(d1), comp=d2.mean(), comp_med=np.median(d2),
                    nc1=nc1.mean(), nc1_med=np.median(nc1), nc2=nc2.mean(), nc2_med=np.median(nc2))
    for key, value in expected.items():
        assert out[key] == pytest.approx(value, rel=1e-12), key


def test_noise_raises_acc_and_lowers_normal_consistency():
    pts, valid, c2w, _, _ = small_views()
    gt_cam0 = to_frame(c2w[0], pts)
    keep = valid & central_window_mask(48, 64, 32)[None]
    rng = np.random.default_rng(1)
    clean = cloud_metrics(gt_cam0[keep], gt_cam0[keep], NO_ICP)
    noisy = gt_cam0[keep] + rng.normal(scale=0.04, size=gt_cam0[keep].shape)
    m = cloud_metrics(gt_cam0[keep], noisy, NO_ICP)
    assert m.nc < clean.nc - 0.01  # noise tilts the PCA normals
    assert 0.02 < m.acc < 0.08 and 0.02 < m.comp < 0.08


def test_aggregate_is_unweighted_mean():
    a = ReconMetrics(0.1, 0.05, 0.2, 0.1, 0.6, 0.7, 0.8, 0.9, num_points=10)
    b = ReconMetrics(0.3, 0.15, 0.4, 0.3, 0.8, 0.9, 0.6, 0.7, num_points=1000)
    agg = aggregate_recon([a, b])
    assert agg["acc"] == pytest.approx(0.2)
    assert agg["nc"] == pytest.approx(((0.6 + 0.8) / 2 + (0.8 + 0.6) / 2) / 2)
    assert "num_points" not in agg


def test_bad_input_errors():
    pts, valid, c2w, _, _ = small_views(num=2)
    with pytest.raises(ValueError, match="pred_points"):
        recon_metrics(pts, valid, c2w[0], pts[:1], NO_ICP)
    with pytest.raises(ValueError, match="no valid GT"):
        recon_metrics(pts, np.zeros_like(valid), c2w[0], pts, NO_ICP)
    pred = to_frame(c2w[0], pts)
    pred[:, 24, 32] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        recon_metrics(pts, np.ones_like(valid), c2w[0], pred, NO_ICP)
    with pytest.raises(ValueError, match="empty"):
        cloud_metrics(np.zeros((0, 3)), np.zeros((4, 3)))
