"""The pure API (init_cache / step) against the host Session: lax.scan over chunks, B streams in one step with
ragged ends, and a partial last chunk masked inside the one compiled step.

Tiny fixture model at 56×70, chunk 4 (the Session shapes of test_session_errors and test_stac_stream).
Tolerance 1e-5 relative to the field's max: the same computation, compiled as one scan or as separate calls.
"""
from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

import stac_jax
from conftest import frames_of
from stac_jax import CacheConfig, Session
from stac_jax.session import _jitted_step, clear_step_cache

H, W, T = 56, 70, 4
FIELDS = ("depth", "world_points", "world_points_conf", "pose_enc", "extrinsic")
CACHES = {"full": CacheConfig.full(12), "window": CacheConfig.window(4), "stac": CacheConfig.stac(max_voxels=256)}


@pytest.fixture(scope="module")
def videos(s3r_ref):
    """Three different 9-frame videos: the fixture, reversed, and shifted."""
    base = frames_of(s3r_ref)
    one = np.concatenate([base, base[:1] * 0.99])
    return [one, one[::-1].copy(), np.roll(one, 7, axis=2)]


def session_run(model, frames, cache):
    session = Session(model, cache=cache, chunk_size=T)
    results = []
    for f in frames:
        results += session.push(f)
    return results + session.flush(), session


def close(got, want, tol=1e-5):
    err = np.abs(np.asarray(got) - np.asarray(want)).max() / max(1.0, np.abs(want).max())
    assert err <= tol, err


@pytest.mark.parametrize("name", list(CACHES))
def test_scan_over_step_equals_session(s3r_model, videos, name):
    frames = videos[0][:8]
    want, _ = session_run(s3r_model, frames, CACHES[name])
    cache = stac_jax.init_cache(s3r_model, CACHES[name], batch=1, chunk=T, height=H, width=W)

    def body(cache, chunk):
        out, cache = stac_jax.step(s3r_model.params, cache, chunk)
        return cache, out

    chunks = frames.reshape(2, 1, T, H, W, 3)  # [K, B, T, H, W, 3]
    cache, outs = jax.jit(lambda c, x: jax.lax.scan(body, c, x))(cache, chunks)
    assert np.asarray(cache.frames_seen).tolist() == [8]
    assert np.asarray(outs.frame_idx).reshape(-1).tolist() == list(range(8))
    for field in FIELDS:
        got = np.asarray(getattr(outs, field)).reshape((8,) + getattr(want[0], field).shape)
        close(got, np.stack([getattr(r, field) for r in want]))
    key = "cached_tokens" if name != "stac" else "cached_temporal"
    assert np.asarray(outs.stats[key]).reshape(-1).tolist() == [want[i].stats[key] for i in (0, T)]  # [K, B] per chunk


@pytest.mark.parametrize("name", ["full"])
def test_three_streams_in_one_step_equal_three_sessions(s3r_model, videos, name):
    """Streams of 9, 6 and 4 frames: stream 1 ends inside chunk 1 (padding masked), stream 2 is finished for the
    last two steps (fully masked), so each stream's cache must stop exactly where its own session's stopped."""
    sources = [v[:n] for v, n in zip(videos, (9, 6, 4))]
    clear_step_cache()
    got = {0: [], 1: [], 2: []}
    it = stac_jax.stream_many([iter(s) for s in sources], s3r_model, cache=CACHES[name], chunk_size=T)
    for stream, r in it:
        got[stream].append(r)
    for i, src in enumerate(sources):
        want, session = session_run(s3r_model, src, CACHES[name])
        assert [r.index for r in got[i]] == list(range(len(src)))
        for a, b in zip(got[i], want):
            for field in FIELDS:
                close(getattr(a, field), getattr(b, field))
            assert a.stats["kv_bytes_total"] == b.stats["kv_bytes_total"]  # per-stream counts
            assert a.stats["frames_seen"] == b.stats["frames_seen"]


@pytest.mark.parametrize("name", ["full", "window", "stac"])
def test_partial_last_chunk_compiles_once_and_equals_unpadded(s3r_model, videos, name):
    """9 = 4·2 + 1 frames with chunk 4: the last chunk runs 1 frame and 3 masked ones in the same compiled step
    (traces == 1), and equals a 1-frame step on the same cache (the unpadded chunk), cache included."""
    frames = videos[0]
    clear_step_cache()
    got, session = session_run(s3r_model, frames, CACHES[name])
    assert session.traces == 1 and [r.index for r in got] == list(range(9))
    # unpadded reference: two full 4-frame chunks (through the session's own compiled step: the same program, so
    # no second compile), then the 9th frame as a chunk of 1 (a second spec, so a step of its own)
    cache = stac_jax.init_cache(s3r_model, CACHES[name], batch=1, chunk=T, height=H, width=W)
    step = _jitted_step(cache)
    for k in range(2):
        _, cache = step(s3r_model.params, cache, np.float32(frames[None, 4 * k:4 * k + 4]), np.ones((1, T), bool))
    spec = cache.spec
    cache = cache._replace(spec=dataclasses.replace(spec, shape=dataclasses.replace(spec.shape, chunk=1)))
    out, cache = step(s3r_model.params, cache, np.float32(frames[None, 8:9]), np.ones((1, 1), bool))
    for field in FIELDS:
        close(getattr(got[8], field), np.asarray(getattr(out, field))[0, 0])
    for a, b in zip(jax.tree.leaves(session.cache), jax.tree.leaves(cache)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-5)  # masked frames: no change


def test_step_refuses_unpreprocessed_frames_and_per_layer_params(s3r_model):
    from stac_jax.model.stacking import unstack_layers

    cache = stac_jax.init_cache(s3r_model, CacheConfig.window(size=4), batch=1, chunk=4, height=56, width=70)
    with pytest.raises(TypeError, match="frames must be float"):
        stac_jax.step(s3r_model.params, cache, np.zeros((1, 4, 56, 70, 3), np.uint8))
    with pytest.raises(ValueError, match="per-layer layout"):
        stac_jax.step(unstack_layers(s3r_model.params), cache, np.zeros((1, 4, 56, 70, 3), np.float32))
