"""`CausalVGGT(..., frame_valid=...)`: padding frames change nothing for the valid frames (COMMON interface 3).

A chunk of 4 frames whose last 2 are invalid must give, for its first 2 frames, the outputs, keys and column sums
of a chunk made of those 2 frames alone, against a non-empty cache. Tolerance: float32 max abs error <= 1e-5,
times the field's largest magnitude where that exceeds 1 (only the summation order of masked-out zeros differs;
measured ~1e-6 relative; the random model's world points reach magnitudes above 1, where 1e-5 absolute is a few
float32 ulps: on the 2026-12-18 machine they differed by 1.14e-5).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import frames_of
from stac_jax.cache import frames as fr
from stac_jax.config import CacheConfig, CameraCacheMode
from stac_jax.model.aggregator import GlobalContext
from stac_jax.model.camera_head import CameraContext
from stac_jax.model.vggt import CausalVGGT
from stac_jax.step import StreamShape, make_policy

TOL = 1e-5


@pytest.mark.parametrize("camera", [CameraCacheMode.PER_ITERATION, CameraCacheMode.SHARED])
def test_invalid_frames_are_masked_out(s3r_model, s3r_ref, camera):
    cfg = s3r_model.config
    frames = jnp.asarray(frames_of(s3r_ref))  # [S, H, W, 3]
    hh, ww = frames.shape[1:3]
    p = cfg.tokens_per_frame(hh, ww)
    shared = camera is CameraCacheMode.SHARED
    policy = make_policy(cfg, CacheConfig.full(8), camera, jnp.float32)
    model = CausalVGGT(cfg, jnp.float32, shared, kv_layout=policy.kv_layout)  # the full cache is head-major
    cache = policy.init(StreamShape(1, 1, hh, ww))

    @functools.partial(jax.jit, static_argnames=("valid_n",))
    def run(cache, imgs, valid_n=None):
        t = imgs.shape[1]
        is_first = jnp.zeros((1, t), bool)
        valid = None if valid_n is None else (jnp.arange(t) < valid_n)[None]
        return model.apply({"params": s3r_model.params}, imgs, is_first,
                           GlobalContext(*cache.agg), CameraContext(*cache.cam), need_colsum=True,
                           frame_valid=valid)

    # cache frame 0 so that the chunk attends to a non-empty cache as well as to itself
    first = model.apply({"params": s3r_model.params}, frames[None, :1], jnp.ones((1, 1), bool),
                        GlobalContext(*cache.agg), CameraContext(*cache.cam))
    slots = jnp.zeros((1,), jnp.int32)
    cache = cache._replace(agg=fr.write_frames(cache.agg, first.agg_k, first.agg_v, slots, p,
                                               layout=policy.kv_layout),
                           cam=fr.write_camera(cache.cam, first.cam_k, first.cam_v, slots, shared))

    short = jax.tree.map(np.asarray, run(cache, frames[None, 1:3]))
    # the padding frames are real, different images: masking, not their content, must make them irrelevant
    padded = jax.tree.map(np.asarray, run(cache, frames[None, jnp.array([1, 2, 5, 6])], valid_n=2))

    for field in ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"):
        got, want = getattr(padded, field)[:, :2], getattr(short, field)
        assert np.isfinite(getattr(padded, field)).all(), field
        tol = TOL * max(1.0, float(np.abs(want).max()))  # 1e-5 relative to the field's largest magnitude
        assert np.abs(got - want).max() <= tol, (field, np.abs(got - want).max(), np.abs(want).max())
    for field in ("agg_k", "agg_v"):
        got, want = getattr(padded, field)[:, :, : 2 * p], getattr(short, field)
        assert np.abs(got - want).max() <= TOL, field
    got, want = padded.cam_k[:, :, :, :2], short.cam_k
    assert np.abs(got - want).max() <= TOL
    c = cache.agg.bias.shape[-1]
    cs_pad, cs_short = padded.agg_colsum, short.agg_colsum  # [L, B, H, C + S*P]
    np.testing.assert_allclose(cs_pad[..., : c + 2 * p], cs_short, atol=TOL * 10, rtol=0)
    assert np.all(cs_pad[..., c + 2 * p:] == 0.0)  # invalid keys get no attention
    # the column sums still total the valid queries only: each valid query row sums to 1 over the keys
    np.testing.assert_allclose(cs_pad.sum(-1), 2 * p, rtol=1e-5)
