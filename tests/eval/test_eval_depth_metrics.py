"""Video-depth metrics (eval-protocol §3.2): zero on GT, a known scale before/after fitting, masks and
caps, and the valid-pixel-weighted dataset mean, checked against plain reference computations."""
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from stac_jax.eval.depth_metrics import (BONN, KITTI, SINTEL, DepthAlign, DepthEvalConfig,
                                         DepthMetrics, aggregate_depth, depth_metrics,
                                         fit_scale_l1)


def gt_video(rng, shape=(3, 20, 30), low=0.5, high=20.0):
    return rng.uniform(low, high, size=shape)


def reference_metrics(pred, gt):
    """Per-pixel loop over the masked pixels (already aligned)."""
    rel, sq, se, le, d = [], [], [], [], []
    for p, g in zip(pred, gt):
        rel.append(abs(p - g) / g)
        sq.append((p - g) ** 2 / g)
        se.append((p - g) ** 2)
        le.append((np.log(max(p, 1e-5)) - np.log(g)) ** 2)
        d.append(max(p / g, g / p) < 1.25)
    return dict(abs_rel=np.mean(rel), sq_rel=np.mean(sq), rmse=np.sqrt(np.mean(se)),
                log_rmse=np.sqrt(np.mean(le)), delta_125=np.mean(d))


def test_gt_as_prediction_gives_zero():
    gt = gt_video(np.random.default_rng(0))
    for config in (SINTEL, BONN, KITTI):
        m = depth_metrics(gt, gt, config)
        assert m.abs_rel == pytest.approx(0.0, abs=1e-12)
        assert m.rmse == pytest.approx(0.0, abs=1e-12)
        assert m.delta_125 == 1.0
        assert m.scale == pytest.approx(1.0, abs=1e-9)


def test_known_scale_error_before_and_after_fitting():
    gt = gt_video(np.random.default_rng(1))
    pred = 2.0 * gt
    metric = depth_metrics(pred, gt, DepthEvalConfig(max_depth=None, align=DepthAlign.METRIC))
    assert metric.abs_rel == pytest.approx(1.0, rel=1e-12)  # |2g − g| / g
    assert metric.delta_125 == 0.0
    for align in (DepthAlign.SCALE, DepthAlign.MEDIAN):
        m = depth_metrics(pred, gt, DepthEvalConfig(max_depth=None, align=align))
        assert m.abs_rel == pytest.approx(0.0, abs=1e-9)
        assert m.scale == pytest.approx(0.5, rel=1e-9)


def test_scale_fit_is_the_l1_optimum():
    rng = np.random.default_rng(2)
    g = rng.uniform(1, 10, size=2000)
    p = 0.3 * g * np.exp(rng.normal(scale=0.1, size=g.shape))
    ref = minimize_scalar(lambda s: np.sum(np.abs(s * p - g)), bounds=(0.1, 10), method="bounded",
                          options={"xatol": 1e-10}).x
    ours = fit_scale_l1(p, g)
    # 10 IRLS steps (the upstream count) land within 0.5% of the optimum, with near-optimal cost
    assert ours == pytest.approx(ref, rel=5e-3)
    cost = lambda s: np.sum(np.abs(s * p - g))  # noqa: E731
    assert cost(ours) <= cost(ref) * (1 + 1e-3)
    s0 = g.mean() / p.mean()
    assert cost(ours) < cost(s0)
    # and exactly the upstream recurrence, written out
    s = np.nanmean(g) / np.nanmean(p)
    for _ in range(10):
        w = [1.0 / (abs(s * pi - gi) + 1e-8) for pi, gi in zip(p, g)]
        s = sum(wi * pi * gi for wi, pi, gi in zip(w, p, g)) / sum(wi * pi * pi for wi, pi in zip(w, p))
    assert ours == pytest.approx(max(s, 1e-3), rel=1e-10)


def test_noisy_prediction_matches_reference_loop():
    rng = np.random.default_rng(3)
    gt = gt_video(rng, (2, 8, 9))
    pred = 1.7 * gt * np.exp(rng.normal(scale=0.2, size=gt.shape))
    m = depth_metrics(pred, gt, BONN)
    ref = reference_metrics((m.scale * pred).ravel(), gt.ravel())
    for key, value in ref.items():
        assert getattr(m, key) == pytest.approx(value, rel=1e-9), key
    assert 0.05 < m.abs_rel < 0.3


def test_masks_caps_and_post_clip():
    gt = np.array([[5.0, 80.0, 0.0, 30.0]])
    pred = np.array([[5.0, 1.0, 3.0, 100.0]])
    bonn = depth_metrics(pred, gt, DepthEvalConfig(max_depth=70.0, align=DepthAlign.METRIC))
    assert bonn.valid_pixels == 2  # 80 (>= 70) and 0 are masked
    assert bonn.abs_rel == pytest.approx((0 + 70 / 30) / 2)
    sintel = depth_metrics(pred, gt, DepthEvalConfig(max_depth=70.0, post_clip_max=70.0,
                                                     align=DepthAlign.METRIC))
    assert sintel.abs_rel == pytest.approx((0 + 40 / 30) / 2)  # 100 clipped to 70
    kitti = depth_metrics(pred, gt, DepthEvalConfig(max_depth=None, align=DepthAlign.METRIC))
    assert kitti.valid_pixels == 3  # no cap: 80 counts
    assert KITTI.max_depth is None and SINTEL.post_clip_max == 70.0 and BONN.post_clip_max is None


def test_weighted_aggregate():
    a = DepthMetrics(0.1, 0, 0, 0, 0, 0.9, 1, 1, valid_pixels=100, scale=1)
    b = DepthMetrics(0.4, 0, 0, 0, 0, 0.6, 1, 1, valid_pixels=300, scale=1)
    agg = aggregate_depth([a, b])
    assert agg["abs_rel"] == pytest.approx((0.1 * 100 + 0.4 * 300) / 400)
    assert agg["delta_125"] == pytest.approx((0.9 * 100 + 0.6 * 300) / 400)
    assert agg["valid_pixels"] == 400
    with pytest.raises(ValueError):
        aggregate_depth([])


def test_bad_input_errors():
    with pytest.raises(ValueError, match="same shape"):
        depth_metrics(np.ones((2, 3)), np.ones((3, 2)))
    with pytest.raises(TypeError, match="DepthEvalConfig"):
        depth_metrics(np.ones((2, 3)), np.ones((2, 3)), "sintel")
    empty = depth_metrics(np.ones((2, 3)), np.zeros((2, 3)))
    assert empty.valid_pixels == 0
