"""STAC end to end on the tiny fixture model: equality with `full` on short streams, bounded memory over a
200-frame stream for the default and every ablation switch, and the documented edge cases."""
from __future__ import annotations

import numpy as np
import pytest

import stac_jax
from conftest import frames_of
from stac_jax.session import clear_step_cache

SMALL = dict(max_voxels=256)  # keeps the voxel store small for CPU tests; capacity is a config field


def synthetic_stream(ref, n):
    """n frames: the 8 fixture frames cycled, shifted and dimmed a little each lap (a camera that revisits)."""
    base = frames_of(ref)
    out = []
    for i in range(n):
        lap = i // len(base)
        f = np.roll(base[i % len(base)], shift=(lap % 5) - 2, axis=1)
        out.append(np.clip(f * (1.0 - 0.002 * lap), 0.0, 1.0).astype(np.float32))
    return out


def run(model, frames, cache, chunk=4, fresh=False):
    if fresh:
        clear_step_cache()  # count this stream's own compilations
    session = stac_jax.Session(model, cache=cache, chunk_size=chunk)
    results = []
    for f in frames:
        results += session.push(f)
    results += session.flush()
    return results, session


def rel_err(a, b):
    return np.abs(a - b).max() / max(1.0, np.abs(b).max())


@pytest.mark.parametrize("chunk", [1, 4])
def test_short_stream_equals_full_cache(s3r_model, s3r_ref, chunk):
    """Five frames fit reference + window (s=4): nothing is evicted, STAC attends to exactly the full cache."""
    frames = frames_of(s3r_ref)[:5] if chunk == 1 else frames_of(s3r_ref)[:4]
    full, _ = run(s3r_model, frames, stac_jax.CacheConfig.full(8), chunk)
    stac, _ = run(s3r_model, frames, stac_jax.CacheConfig.stac(**SMALL), chunk)
    for a, b in zip(stac, full):
        for field in ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"):
            # measured: <= 1.4e-6 relative (summation order over a differently sized key set)
            assert rel_err(getattr(a, field), getattr(b, field)) <= 1e-5, (field, a.index)
    assert stac[-1].stats["evicted_tokens"] == 0


ABLATIONS = {
    "stac": dict(),
    "no_anchors_AC": dict(use_anchors=False),
    "no_spatial_SC": dict(use_spatial=False),
    "no_count_bias_CB": dict(count_bias=False),
    "random_selection": dict(selection="random"),
    "uniform_merging": dict(weighting="uniform"),
    "chunk_one_CO": dict(),
}


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_200_frame_stream_has_bounded_memory(s3r_model, s3r_ref, name):
    opts = dict(SMALL, **ABLATIONS[name])
    chunk = 1 if name == "chunk_one_CO" else 4
    results, session = run(s3r_model, synthetic_stream(s3r_ref, 200), stac_jax.CacheConfig.stac(**opts), chunk,
                           fresh=True)
    assert [r.index for r in results] == list(range(200))
    assert session.traces == 1, f"{session.traces} compilations over 200 frames"
    for r in results:
        for field in ("depth", "world_points", "pose_enc", "extrinsic"):
            assert np.all(np.isfinite(getattr(r, field))), (field, r.index)
    warm = [r for r in results if r.index >= 8]
    runtime = {r.stats["kv_bytes_runtime"] for r in warm}
    assert len(runtime) == 1  # the attended arrays never grow
    assert len({r.stats["device_bytes"] for r in results}) == 1  # nothing allocated grows either
    for r in results:
        assert r.stats["kv_bytes_total"] <= r.stats["kv_bytes_runtime"] + r.stats["voxel_bytes_allocated"]
    last = results[-1].stats
    if opts.get("use_spatial", True):
        assert last["active_voxels"] > 0 and last["voxel_bytes"] > 0
        assert max(r.stats["retrieved_tokens"] for r in warm) > 0
    else:
        assert last["kv_bytes_total"] == last["kv_bytes_runtime"]
    if opts.get("use_anchors", True):
        assert last["anchors"] == int(round(2.0 * 25))
    else:
        assert last["anchors"] == 0


@pytest.mark.parametrize("when_full", ["evict_lru", "drop_new"])
def test_full_table_evicts_or_drops_and_keeps_running(s3r_model, s3r_ref, when_full):
    """A 4-voxel table on an 80-frame stream (the short version of bench/stac_long_stream.py): the default evicts
    the least recently used voxels (counted) and keeps remembering new places; the DROP_NEW ablation drops the new
    places' tokens. Either way one compilation, constant device bytes, finite outputs."""
    cache = stac_jax.CacheConfig.stac(max_voxels=4, conf_threshold=1.0, when_full=when_full)
    results, session = run(s3r_model, synthetic_stream(s3r_ref, 80), cache, fresh=True)
    last = results[-1].stats
    assert session.traces == 1
    assert last["active_voxels"] == 4
    assert len({r.stats["device_bytes"] for r in results}) == 1
    assert all(np.all(np.isfinite(r.world_points)) and np.all(np.isfinite(r.pose_enc)) for r in results)
    if when_full == "evict_lru":
        assert last["evicted_voxels"] > results[40].stats["evicted_voxels"] > 0  # still evicting: new places kept
    else:
        assert last["evicted_voxels"] == 0 and last["dropped_tokens"] > 0


def test_no_confident_points_reduces_to_temporal_cache(s3r_model, s3r_ref):
    """With no confident point no token gets a voxel: nothing is stored or retrieved, and the outputs equal the
    no-spatial-cache ablation."""
    frames = synthetic_stream(s3r_ref, 24)
    none, _ = run(s3r_model, frames, stac_jax.CacheConfig.stac(conf_threshold=1e9, **SMALL))
    nosc, _ = run(s3r_model, frames, stac_jax.CacheConfig.stac(use_spatial=False, **SMALL))
    assert none[-1].stats["active_voxels"] == 0 and none[-1].stats["voxel_bytes"] == 0
    assert max(r.stats["retrieved_tokens"] for r in none) == 0
    for a, b in zip(none, nosc):
        assert rel_err(a.world_points, b.world_points) <= 1e-5
        assert rel_err(a.pose_enc, b.pose_enc) <= 1e-5


def test_zero_motion_stream_stays_bounded(s3r_model, s3r_ref):
    """The same frame over and over (a static camera). The predictions still drift a little as the cache changes,
    so a few new voxels can appear, but memory stays bounded and nothing breaks. (The exact algorithmic case,
    identical points and keys every step, is tested in test_stac_policy.py.)"""
    frame = frames_of(s3r_ref)[3]
    results, session = run(s3r_model, [frame] * 48, stac_jax.CacheConfig.stac(conf_threshold=1.0, **SMALL),
                           fresh=True)
    assert session.traces == 1
    assert all(np.all(np.isfinite(r.depth)) and np.all(np.isfinite(r.world_points)) for r in results)
    for r in results:
        assert r.stats["kv_bytes_total"] <= r.stats["kv_bytes_runtime"] + r.stats["voxel_bytes_allocated"]
    assert results[-1].stats["active_voxels"] > 0


def test_per_frame_score_decay_is_gamma_to_the_chunk_per_step(s3r_model, s3r_ref):
    """ScoreDecay.PER_FRAME at chunk 4 decays the anchor scores by gamma**4 a step: the same stream as PER_STEP with
    gamma 0.9**4, and different scores from PER_STEP with gamma 0.9 (so the option reaches the step)."""
    frames = synthetic_stream(s3r_ref, 16)
    per_frame = run(s3r_model, frames, stac_jax.CacheConfig.stac(score_decay="per_frame", gamma=0.9, **SMALL))
    as_step = run(s3r_model, frames, stac_jax.CacheConfig.stac(score_decay="per_step", gamma=0.9 ** 4, **SMALL))
    per_step = run(s3r_model, frames, stac_jax.CacheConfig.stac(score_decay="per_step", gamma=0.9, **SMALL))
    default = run(s3r_model, frames, stac_jax.CacheConfig.stac(gamma=0.9, **SMALL))  # PER_FRAME, the default
    scores = [np.asarray(session.cache.extra.scores) for _, session in (per_frame, as_step, per_step, default)]
    np.testing.assert_allclose(scores[0], scores[1], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(scores[0], scores[3])
    assert np.abs(scores[0] - scores[2]).max() > 1e-2
    for a, b in zip(per_frame[0], as_step[0]):
        assert rel_err(a.world_points, b.world_points) <= 1e-5, a.index
