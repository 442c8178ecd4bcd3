"""bench/train_depth_diagnosis.py, bench/train_pose_probe.py, bench/train_log_summary.py and
bench/train_oracle_pilot.py: the probe recovers what is there and nothing else; the depth diagnosis runs on the
shipped model and its numbers are in range; the log summary reads a run's steps, times and loss medians; the
oracle reaches the patch tokens and nothing else."""
from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest

import stac_jax
from stac_jax.cli import DEMO_CHECKPOINT

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "bench"))
import train_depth_diagnosis as tdd  # noqa: E402
import train_oracle_pilot as top  # noqa: E402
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


def test_train_log_summary_reads_a_run(tmp_path):
    import train_log_summary as tls

    entries = [{"step": i + 1, "time_s": 60.0 if i == 0 else 1.0 + 0.1 * (i % 2), "objective": 10.0 - i,
                "depth_reg": float(i * i), "point_reg": 2.0 * i, "skipped": float(i == 3)} for i in range(10)]
    run = tmp_path / "run"
    run.mkdir()
    (run / "log.json").write_text(json.dumps({"config": {"size": "tiny"}, "entries": entries}))
    out = tls.main([f"a={run}", "--last", "3", "--out", str(tmp_path / "s.json")])
    row = out["a"]
    assert row["steps"] == 10 and row["size"] == "tiny" and row["skipped"] == 1
    assert row["first_step_s"] == 60.0 and row["step_seconds"] == pytest.approx(9 * 1.0 + 0.5)  # steps 2-10, 5 of them odd
    # medians of the last 3 steps (7, 8, 9): depth 49, 64, 81 has median 64 and mean 64.67
    assert row["depth_reg"] == 64.0 and row["point_reg"] == 16.0 and row["objective"] == 2.0
    assert json.loads((tmp_path / "s.json").read_text())["a"]["steps"] == 10
    with pytest.raises(FileNotFoundError, match="no log.json"):
        tls.main([f"b={tmp_path}", "--out", str(tmp_path / "t.json")])
    with pytest.raises(SystemExit):
        tls.main([str(run)])


def test_the_oracle_is_added_to_the_encoders_patch_tokens_only():
    import flax.linen as nn
    import jax.numpy as jnp

    from stac_jax.model.encoder import DinoEncoder
    from stac_jax.train.data import DataConfig, make_batch, to_device
    from stac_jax.train.loop import init_params
    from stac_jax.train.sizes import ModelSize, model_config

    cfg = model_config(ModelSize.MICRO, img_size=56)
    data = DataConfig(frames=3, height=56, width=56, matches=True)
    batch = to_device(make_batch(data, 1))
    params = init_params(cfg, 0)["aggregator"]["patch_embed"]
    encoder = DinoEncoder(cfg.embed_dim, cfg.enc_depth, cfg.enc_heads, cfg.num_register_tokens, cfg.img_size,
                          cfg.patch_size, cfg.mlp_ratio)
    images = batch.images.reshape(-1, 56, 56, 3)
    plain = encoder.apply({"params": params}, images)
    mean, std = jnp.zeros(9), jnp.ones(9)
    for oracle, k in (("pose", 9), ("flow", 3)):
        extra = top.oracle_channels(oracle, batch, mean, std, 16)
        assert extra.shape == (3, 16, k)
        with nn.intercept_methods(top.injecting(extra)):
            got = encoder.apply({"params": params}, images)
        np.testing.assert_allclose(np.asarray(got[..., :k] - plain[..., :k]), np.asarray(extra), atol=1e-5)
        np.testing.assert_array_equal(np.asarray(got[..., k:]), np.asarray(plain[..., k:]))
    flow = top.oracle_channels("flow", batch, mean, std, 16).reshape(-1, 3)
    np.testing.assert_array_equal(np.asarray(flow[:, 2]), np.asarray(batch.flow_valid[0], np.float32))
    np.testing.assert_array_equal(np.asarray(flow[:, :2]), np.asarray(batch.flow[0]))
    pose = top.oracle_channels("pose", batch, mean, std, 16)
    np.testing.assert_array_equal(np.asarray(pose[:, 5]), np.asarray(batch.pose_enc[0]))
