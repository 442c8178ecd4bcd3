"""Streaming behaviour: one compilation per stream shape (partial chunks masked), cache memory growth, bfloat16, chunking."""
from __future__ import annotations

import numpy as np
import pytest

import stac_jax
from conftest import frames_of
from stac_jax.session import clear_step_cache


def long_stream(ref, n):
    """n frames cycling through the 8 fixture frames (with a small per-frame change)."""
    base = frames_of(ref)
    return [np.clip(base[i % len(base)] * (1.0 - 0.01 * (i // len(base))), 0.0, 1.0) for i in range(n)]


@pytest.mark.parametrize("cache", [stac_jax.CacheConfig.full(12), stac_jax.CacheConfig.window(3)])
def test_step_compiles_once_over_12_frames(s3r_model, s3r_ref, cache):
    clear_step_cache()
    session = stac_jax.Session(s3r_model, cache=cache)
    results = []
    for frame in long_stream(s3r_ref, 12):
        results += session.push(frame)
    assert len(results) == 12
    assert session.traces == 1, f"step traced {session.traces} times over 12 frames"
    kv = [r.stats["kv_bytes"] for r in results]
    per_frame = kv[0]
    assert per_frame > 0
    if cache.policy is stac_jax.config.CachePolicy.FULL:
        assert kv == [per_frame * (i + 1) for i in range(12)]  # grows linearly
    else:
        assert kv[3:] == [per_frame * 4] * 9  # frame 0 + 3 frames: flat once the window is full
    assert len({r.stats["kv_bytes_allocated"] for r in results}) == 1


def test_chunked_stream_and_its_partial_tail_compile_once(s3r_model, s3r_ref):
    clear_step_cache()
    session = stac_jax.Session(s3r_model, cache=stac_jax.CacheConfig.full(12), chunk_size=4)
    results = []
    for frame in long_stream(s3r_ref, 10):
        results += session.push(frame)
    assert len(results) == 8 and session.traces == 1
    results += session.flush()
    assert [r.index for r in results] == list(range(10))
    assert session.traces == 1  # the partial last chunk (2 frames) runs in the same step, 2 frames masked
    assert [r.stats["frames_in_step"] for r in results] == [4] * 8 + [2] * 2
    assert results[-1].stats["frames_seen"] == 10
    # a second stream of the same shape and configuration reuses the compiled step
    again = stac_jax.Session(s3r_model, cache=stac_jax.CacheConfig.full(12), chunk_size=4)
    more = []
    for frame in long_stream(s3r_ref, 10):
        more += again.push(frame)
    more += again.flush()
    assert again.traces == 0 and len(more) == 10
    for a, b in zip(results, more):
        np.testing.assert_array_equal(a.world_points, b.world_points)


def test_chunk_of_one_frame_each_equals_plain_causal(s3r_model, s3r_ref):
    """chunk_size=1 is plain causal streaming; a chunk of 4 differs (bidirectional inside the chunk)."""
    frames = frames_of(s3r_ref)
    one = list(stac_jax.stream(iter(frames), s3r_model, cache=stac_jax.CacheConfig.full(8), chunk_size=1))
    four = list(stac_jax.stream(iter(frames), s3r_model, cache=stac_jax.CacheConfig.full(8), chunk_size=4))
    ref = s3r_ref["causal_world_points"]
    assert max(np.abs(r.world_points - ref[r.index]).max() for r in one) <= 1e-4
    # frame 0 of a chunk of 4 sees frames 1..3 too: it must differ from the causal output
    assert np.abs(four[0].world_points - ref[0]).max() > 1e-3
    assert all(np.all(np.isfinite(r.world_points)) for r in four)


def test_bfloat16_stays_close_to_float32(s3r_model, s3r_ref):
    frames = frames_of(s3r_ref)
    f32 = list(stac_jax.stream(iter(frames), s3r_model, cache=stac_jax.CacheConfig.full(8)))
    bf16 = list(stac_jax.stream(iter(frames), s3r_model, cache=stac_jax.CacheConfig.full(8), dtype="bfloat16"))
    assert bf16[0].stats["kv_bytes"] * 2 == f32[0].stats["kv_bytes"]  # cache held in bf16
    for a, b in zip(f32, bf16):
        for field in ("depth", "world_points", "pose_enc"):
            x, y = getattr(a, field), getattr(b, field)
            assert np.all(np.isfinite(y))
            rel = np.abs(x - y).max() / (np.abs(x).max() + 1e-6)
            # measured on the tiny fixture (relative to the field max): depth 0.007, points 0.012, pose 0.034;
            # bound 0.08 (bf16 keeps 8 mantissa bits; the heads run in float32)
            assert rel <= 0.08, (field, a.index, rel)
        assert np.abs(a.depth - b.depth).max() > 0  # it really ran in bf16
