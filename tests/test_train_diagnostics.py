"""bench/train_depth_diagnosis.py and bench/train_pose_probe.py: the probe recovers what is there and nothing
else; the depth diagnosis runs on the shipped model and its numbers are in range."""
from __future__ import annotations

import os
import sys

import numpy as np

import stac_jax
from stac_jax.cli import DEMO_CHECKPOINT

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "bench"))
import train_depth_diagnosis as tdd  # noqa: E402
import train_pose_probe as tpp  # noqa: E402


def test_ridge_probe_reads_a_linear_target_and_not_noise():
    rng = np.random.default_rng(0)
    x, x_test = rng.normal(size=(300, 24)), rng.normal(size=(100, 24))
    w = rng.normal(size=(24, 2))
    y = np.concatenate([x @ w, rng.normal(size=(300, 1))], axis=1)  # two linear targets and one of pure noise
    y_test = np.concatenate([x_test @ w, rng.normal(size=(100, 1))], axis=1)
    _, r2 = tpp.ridge_r2(x, y + 0.01 * rng.normal(size=y.shape), x_test, y_test)
    assert r2[0] > 0.95 and r2[1] > 0.95
    assert r2[2] < 0.1


def test_depth_diagnosis_runs_on_the_shipped_model():
    model = stac_jax.load(DEMO_CHECKPOINT)
    size = model.config.img_size
    constant = tdd.constant_depth_map(size, sequences=4)
    assert constant.shape == (size, size) and np.all(np.isfinite(constant)) and np.all(constant > 0)
    r = tdd.diagnose(model, [tdd.FIRST_SEED], frames=3, size=size, constant=constant)
    assert len(r["abs_rel_by_frame_sequence_scale"]) == 3 and len(r["abs_rel_by_frame_own_scale"]) == 3
    for key in ("abs_rel_sequence_scale", "abs_rel_own_scale", "abs_rel_own_scale_at_edges",
                "abs_rel_own_scale_off_edges", "abs_rel_constant_map_own_scale"):
        assert 0.0 < r[key] < 1.0, key
    assert 0.0 < r["edge_pixel_fraction"] < 1.0
    assert 40.0 < r["fov_true_deg"][0] < 90.0 and 0.0 < r["fov_pred_deg"][0] < 180.0
