"""The Pallas kernel as a drop-in for the XLA attention inside the real streaming step (interpret mode on CPU).

A STAC stream long enough to evict and retrieve (so the count bias and the column sums that drive anchor
selection both matter) gives the same predictions and the same cache state with either implementation.
"""
from __future__ import annotations

import jax
import numpy as np

import stac_jax
from conftest import frames_of
from stac_jax import attention
from stac_jax.session import clear_step_cache


def test_pallas_interpret_kernel_is_a_drop_in_for_xla_in_stac(s3r_model, s3r_ref, monkeypatch):
    calls = []
    original = attention.pallas_biased_attention

    def counting(*args, **kwargs):  # runs at trace time: proves the kernel path is the one compiled
        calls.append(kwargs.get("return_colsum"))
        return original(*args, **kwargs)

    monkeypatch.setattr(attention, "pallas_biased_attention", counting)
    clear_step_cache()
    frames = [np.clip(f * 0.98, 0, 1) for f in frames_of(s3r_ref)] + list(frames_of(s3r_ref)[:4])  # 12 frames
    # a 64-voxel table fills on this stream; drop_new keeps the old voxels (with content) so retrieval stays active
    cache = stac_jax.CacheConfig.stac(max_voxels=64, conf_threshold=1.0, window_frames=2, chunk_size=2,
                                      when_full="drop_new")
    runs = {}
    for impl in ("xla", "pallas_interpret"):
        session = stac_jax.Session(s3r_model, cache=cache, attention=impl)
        out = []
        for f in frames:
            out += session.push(f)
        runs[impl] = (out, jax.tree.map(np.asarray, session.cache))
    (xla, xla_cache), (pal, pal_cache) = runs["xla"], runs["pallas_interpret"]
    # the global layer (with column sums; one scanned body serves every layer, traced once or twice by
    # flax's nn.scan) and every camera-trunk layer/iteration went through the kernel
    cfg = s3r_model.config
    assert 1 <= calls.count(True) <= 2
    assert calls.count(False) == cfg.cam_trunk_depth * cfg.cam_iterations
    assert xla[-1].stats["evicted_tokens"] > 0 and xla[-1].stats["retrieved_tokens"] > 0
    for a, b in zip(xla, pal):
        for field in ("depth", "world_points", "pose_enc"):
            x, y = getattr(a, field), getattr(b, field)
            # float32 kernel vs XLA: different summation order only (measured ~1e-6 relative)
            assert np.abs(x - y).max() <= 1e-4 * max(1.0, np.abs(x).max()), (field, a.index)
    # the scores (column sums) and the anchors they select agree too
    np.testing.assert_allclose(pal_cache.extra.scores, xla_cache.extra.scores, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(np.isfinite(pal_cache.agg.bias), np.isfinite(xla_cache.agg.bias))
