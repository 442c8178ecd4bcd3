"""The STAC policy's cache update, driven by synthetic model outputs, against a plain reference.

Each token carries its global id in key channel 0, so the test can read back which token sits in which region of
the cache. Column sums are a deterministic function of (token id, step), so the reference can apply the same
attention mass to its own bookkeeping without knowing the cache layout.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stac_jax
from stac_jax.cache.stac import StacPolicy, patch_points
from stac_jax.config import CameraCacheMode, ModelConfig
from stac_jax.step import StreamShape

CFG = ModelConfig.tiny()
L, H, D = CFG.depth, CFG.num_heads, CFG.head_dim
HH, WW = 56, 70
P = CFG.tokens_per_frame(HH, WW)  # 25
NS = CFG.patch_start_idx


class FakeOut(NamedTuple):
    """The ModelOut fields the policy update reads."""

    agg_k: jnp.ndarray
    agg_v: jnp.ndarray
    agg_colsum: jnp.ndarray
    world_points: jnp.ndarray
    world_points_conf: jnp.ndarray
    cam_k: jnp.ndarray
    cam_v: jnp.ndarray


def colsum_of(ids, step, l, h):
    """Deterministic pseudo-random attention mass in [0, 1) for token ids (numpy, any shape)."""
    ids = np.asarray(ids, np.float64)
    x = np.sin(ids * 12.9898 + step * 78.233 + l * 3.7 + h * 1.3) * 43758.5453
    return (x - np.floor(x)).astype(np.float32)


def make_out(policy_cache, frame0, t, step, rng, fixed_point=None, fixed_keys=False):
    """Synthetic ModelOut for a chunk of t frames starting at frame0 (optionally every point at `fixed_point`,
    and the same keys/values every step)."""
    n = t * P
    ids = frame0 * P + np.arange(n)  # global token ids
    krng = np.random.default_rng(123) if fixed_keys else rng
    k = krng.normal(size=(L, 1, n, H, D)).astype(np.float32)
    k[..., 0] = ids[None, None, :, None] if not fixed_keys else 1.0
    v = krng.normal(size=(L, 1, n, H, D)).astype(np.float32)
    ck = np.asarray(policy_cache.agg.k)  # [L, 1, C, H, D]
    cb = np.asarray(policy_cache.agg.bias)  # [L, 1, H, C]
    c = ck.shape[2]
    colsum = np.zeros((L, 1, H, c + n), np.float32)
    for l in range(L):
        for h in range(H):
            cache_ids = ck[l, 0, :, h, 0]
            colsum[l, 0, h, :c] = np.where(np.isfinite(cb[l, 0, h]), colsum_of(cache_ids, step, l, h), 0.0)
            colsum[l, 0, h, c:] = colsum_of(ids, step, l, h)
    pts = rng.uniform(-1.0, 1.0, size=(1, t, HH, WW, 3)).astype(np.float32)
    if fixed_point is not None:
        pts[...] = np.asarray(fixed_point, np.float32)
    conf = np.full((1, t, HH, WW), 5.0, np.float32)
    it, lc = CFG.cam_iterations, CFG.cam_trunk_depth
    hc, dc = CFG.cam_heads, 2 * CFG.embed_dim // CFG.cam_heads
    cam = np.zeros((it, lc, 1, t, hc, dc), np.float32)
    return FakeOut(agg_k=jnp.asarray(k), agg_v=jnp.asarray(v), agg_colsum=jnp.asarray(colsum),
                           world_points=jnp.asarray(pts), world_points_conf=jnp.asarray(conf),
                           cam_k=jnp.asarray(cam), cam_v=jnp.asarray(cam))


def stream0(result):
    """(cache, stats) of a B = 1 update -> (cache, stats of stream 0); every stat is a [B] array."""
    cache, stats = result
    assert all(v.shape == (1,) for v in stats.values()), {k: v.shape for k, v in stats.items()}
    return cache, {k: v[0] for k, v in stats.items()}


class TemporalReference:
    """Plain bookkeeping of reference + window + Top-K anchors, per (layer, head), by token id."""

    def __init__(self, s, k, gamma, per_frame):
        self.s, self.k, self.gamma, self.per_frame = s, k, gamma, per_frame
        self.scores = [[{} for _ in range(H)] for _ in range(L)]  # id -> score, temporal tokens only
        self.anchors = [[set() for _ in range(H)] for _ in range(L)]
        self.window_frames: list[int] = []

    def step(self, frame0, t, step):
        new_ids = frame0 * P + np.arange(t * P)
        leaving = []
        for f in range(frame0, frame0 + t):
            if f == 0:
                continue
            self.window_frames.append(f)
            if len(self.window_frames) > self.s:
                leaving.append(self.window_frames.pop(0))
        leaving_ids = [f * P + i for f in leaving for i in range(P)]
        for l in range(L):
            for h in range(H):
                sc = self.scores[l][h]
                factor = self.gamma ** t if self.per_frame else self.gamma  # the paper's per frame / the code's per chunk
                for i in list(sc):
                    sc[i] = factor * sc[i] + float(colsum_of(np.asarray(i), step, l, h))
                cand = list(self.anchors[l][h]) + leaving_ids
                ranked = sorted(cand, key=lambda i: -sc[i])
                keep = set(ranked[: self.k])
                for i in cand:
                    if i not in keep:
                        del sc[i]
                self.anchors[l][h] = keep
                for i in new_ids:
                    sc[int(i)] = float(colsum_of(np.asarray(i), step, l, h))


def regions(cache, s, k):
    ck = np.asarray(cache.agg.k)[:, 0, :, :, 0]  # [L, C, H] ids
    ok = np.isfinite(np.asarray(cache.agg.bias)[:, 0])  # [L, H, C]
    ids = np.round(ck).astype(np.int64).transpose(0, 2, 1)  # [L, H, C]
    a0 = P + s * P
    return ids, ok, (slice(0, P), slice(P, a0), slice(a0, a0 + k))


@pytest.mark.parametrize("decay", ["per_frame", "per_step"])
@pytest.mark.parametrize("chunk", [1, 4])
def test_temporal_cache_matches_reference_without_spatial_cache(chunk, decay):
    opts = dict(use_spatial=False, window_frames=4, anchor_frames=1.6, gamma=0.9, score_decay=decay)
    policy = StacPolicy(CFG, stac_jax.CacheConfig.stac(**opts), CameraCacheMode.PER_ITERATION, jnp.float32)
    shape = StreamShape(1, chunk, HH, WW)
    cache = policy.init(shape)
    s, k = 4, int(round(1.6 * P))
    ref = TemporalReference(s, k, 0.9, per_frame=decay == "per_frame")
    update = jax.jit(lambda c, o, fi: stream0(policy.update(c, o, fi[None], jnp.ones((1,) + fi.shape, bool), shape)))
    rng = np.random.default_rng(0)
    for step, frame0 in enumerate(range(0, 24, chunk)):
        out = make_out(cache, frame0, chunk, step, rng)
        frame_idx = jnp.arange(frame0, frame0 + chunk, dtype=jnp.int32)
        cache, stats = update(cache, out, frame_idx)
        cache = cache._replace(frames_seen=cache.frames_seen + chunk)
        ref.step(frame0, chunk, step)
        ids, ok, (r_ref, r_win, r_anc) = regions(cache, s, k)
        scores = np.asarray(cache.extra.scores)[0]
        for l in range(L):
            for h in range(H):
                assert set(ids[l, h, r_ref][ok[l, h, r_ref]]) == set(range(P))
                want_win = {f * P + i for f in ref.window_frames for i in range(P)}
                assert set(ids[l, h, r_win][ok[l, h, r_win]]) == want_win
                got_anc = ids[l, h, r_anc][ok[l, h, r_anc]]
                assert len(got_anc) == len(set(got_anc))
                assert set(got_anc) == ref.anchors[l][h], (step, l, h)
                # decayed scores of the cached temporal tokens
                for slot in np.flatnonzero(ok[l, h, : P + s * P + k]):
                    want = ref.scores[l][h][int(ids[l, h, slot])]
                    assert abs(scores[l, h, slot] - want) <= 1e-5 * max(1.0, abs(want))
        assert int(stats["anchors"]) == len(ref.anchors[0][0])


def test_evicted_tokens_are_conserved_in_the_voxel_store():
    """Every evicted patch token with a voxel is either merged (counted in n) or buffered."""
    opts = dict(window_frames=2, anchor_frames=0.4, voxel_size=0.5, max_voxels=512, conf_threshold=2.0)
    policy = StacPolicy(CFG, stac_jax.CacheConfig.stac(**opts), CameraCacheMode.PER_ITERATION, jnp.float32)
    shape = StreamShape(1, 2, HH, WW)
    cache = policy.init(shape)
    update = jax.jit(lambda c, o, fi: stream0(policy.update(c, o, fi[None], jnp.ones((1,) + fi.shape, bool), shape)))
    rng = np.random.default_rng(1)
    k = int(round(0.4 * P))
    evicted_patch_tokens = np.zeros((L, H))
    for step, frame0 in enumerate(range(0, 20, 2)):
        out = make_out(cache, frame0, 2, step, rng)
        prev_ids, prev_ok, (_, r_win, r_anc) = regions(cache, 2, k)
        cache, stats = update(cache, out, jnp.arange(frame0, frame0 + 2, dtype=jnp.int32))
        cache = cache._replace(frames_seen=cache.frames_seen + 2)
        ids, ok, _ = regions(cache, 2, k)
        for l in range(L):
            for h in range(H):
                before = set(prev_ids[l, h, r_win][prev_ok[l, h, r_win]]) | set(prev_ids[l, h, r_anc][prev_ok[l, h, r_anc]])
                ct = P + 2 * P + k
                after = set(ids[l, h, :ct][ok[l, h, :ct]])
                gone = before - after
                evicted_patch_tokens[l, h] += sum(1 for i in gone if i % P >= NS)
        store = jax.tree.map(lambda x: np.asarray(x[0]), cache.extra.store)
        held = (store.g_n * store.g_valid).sum(axis=(2, 3)) + store.e_valid.sum(axis=(2, 3))
        np.testing.assert_allclose(held, evicted_patch_tokens, rtol=0, atol=1e-3)
        assert int(store.dropped) == 0
        # retrieved slots hold only voxel entries with bias log n >= 0, within the budget
        rb = np.asarray(cache.agg.bias)[:, 0, :, P + 2 * P + k:]
        assert np.all(rb[np.isfinite(rb)] >= -1e-6)
    assert evicted_patch_tokens.min() > 0
    assert int(stats["retrieved_tokens"]) > 0


def test_patch_points_sample_patch_centres():
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(2, 28, 42, 3)).astype(np.float32)
    conf = rng.uniform(1, 3, size=(2, 28, 42)).astype(np.float32)
    got_p, got_c = patch_points(jnp.asarray(pts), jnp.asarray(conf), 14)
    assert got_p.shape == (2, 6, 3) and got_c.shape == (2, 6)
    for t in range(2):
        for i in range(2):
            for j in range(3):
                want = pts[t, 14 * i + 6:14 * i + 8, 14 * j + 6:14 * j + 8].mean(axis=(0, 1))
                np.testing.assert_allclose(np.asarray(got_p[t, i * 3 + j]), want, rtol=1e-6, atol=1e-6)
                assert abs(float(got_c[t, i * 3 + j]) - conf[t, 14 * i + 6:14 * i + 8, 14 * j + 6:14 * j + 8].mean()) < 1e-5


def _run_policy(opts, steps, chunk, **make_kw):
    policy = StacPolicy(CFG, stac_jax.CacheConfig.stac(**opts), CameraCacheMode.PER_ITERATION, jnp.float32)
    shape = StreamShape(1, chunk, HH, WW)
    cache = policy.init(shape)
    update = jax.jit(lambda c, o, fi: stream0(policy.update(c, o, fi[None], jnp.ones((1,) + fi.shape, bool), shape)))
    rng = np.random.default_rng(3)
    history = []
    for step in range(steps):
        frame0 = step * chunk
        out = make_out(cache, frame0, chunk, step, rng, **make_kw)
        cache, stats = update(cache, out, jnp.arange(frame0, frame0 + chunk, dtype=jnp.int32))
        cache = cache._replace(frames_seen=cache.frames_seen + chunk)
        history.append(jax.tree.map(np.asarray, stats))
    return cache, history


def test_all_tokens_in_one_voxel():
    """Every point in one voxel: one slot, G fills to |G| and re-merges, the buffer never exceeds |E|, and every
    evicted patch token is still accounted for (merged n + buffered). λ = 2 disables one-to-one merging so that
    every token goes through the buffer and aggregation (ids in key channel 0 make all keys nearly parallel)."""
    opts = dict(window_frames=2, anchor_frames=0.4, max_voxels=16, merge_threshold=2.0)
    cache, hist = _run_policy(opts, steps=10, chunk=2, fixed_point=(0.01, 0.02, 0.03))
    store = jax.tree.map(lambda x: np.asarray(x[0]), cache.extra.store)
    assert int(hist[-1]["active_voxels"]) == 1
    assert store.g_valid[:, :, 0].sum(axis=-1).min() == 4  # |G| full in every (layer, head)
    assert store.e_valid.sum(axis=-1).max() <= 8
    assert not store.g_valid[:, :, 1:].any() and not store.e_valid[:, :, 1:].any()
    held = (store.g_n * store.g_valid).sum(axis=(2, 3)) + store.e_valid.sum(axis=(2, 3))
    k = int(round(0.4 * P))
    # evicted so far: every frame except frame 0 and the last window (2 frames), minus the K anchors;
    # patch tokens only (special tokens have no voxel). Anchors may be special tokens, so bound it.
    frames_out = 10 * 2 - 1 - 2
    assert held.min() >= frames_out * (P - NS) - k and held.max() <= frames_out * (P - NS)
    assert int(hist[-1]["retrieved_tokens"]) > 0


def test_zero_motion_exact_points_and_keys():
    """A static scene with identical points and keys every step: the voxel set is fixed after the first step and
    repeated keys merge (cos = 1 >= λ) into representatives instead of piling up in buffers."""
    opts = dict(window_frames=2, anchor_frames=0.4, voxel_size=0.5, max_voxels=64)
    rng_pts = np.random.default_rng(9).uniform(-1, 1, size=(HH, WW, 3))
    cache, hist = _run_policy(opts, steps=12, chunk=2, fixed_point=rng_pts, fixed_keys=True)
    voxels = [int(h["active_voxels"]) for h in hist]
    assert voxels[0] > 0 and len(set(voxels)) == 1
    assert int(hist[-1]["merged_entries"]) > 0
    store = jax.tree.map(lambda x: np.asarray(x[0]), cache.extra.store)
    assert (store.g_n * store.g_valid).sum() > store.e_valid.sum()  # most repeated tokens merged


def test_chunk_larger_than_the_window_is_refused(s3r_model):
    with pytest.raises(ValueError, match=r"chunk_size 4 is larger than the STAC window \(2 frames\)"):
        stac_jax.Session(s3r_model, cache=stac_jax.CacheConfig.stac(window_frames=2))  # default chunk 4
    session = stac_jax.Session(s3r_model, cache=stac_jax.CacheConfig.stac(window_frames=2), chunk_size=2)
    assert session.chunk_size == 2
    assert stac_jax.Session(s3r_model, cache=stac_jax.CacheConfig.stac()).chunk_size == 4  # the paper's chunk
    assert stac_jax.Session(s3r_model, cache=stac_jax.CacheConfig.window(5)).chunk_size == 1


def test_spatial_cache_without_retrieval_slots_is_refused():
    policy = StacPolicy(CFG, stac_jax.CacheConfig.stac(retrieval_frames=0.0), CameraCacheMode.PER_ITERATION,
                        jnp.float32)
    with pytest.raises(ValueError, match="retrieval_frames=0.0 leaves no retrieval slot.*use_spatial=False"):
        policy.init(StreamShape(1, 4, HH, WW))
    # without the spatial cache a zero retrieval budget is what the ablation means
    off = StacPolicy(CFG, stac_jax.CacheConfig.stac(retrieval_frames=0.0, use_spatial=False),
                     CameraCacheMode.PER_ITERATION, jnp.float32)
    assert off.init(StreamShape(1, 4, HH, WW)).extra.store is None


def test_cache_must_be_a_cache_config(s3r_model):
    with pytest.raises(TypeError, match="cache must be a stac_jax.CacheConfig"):
        stac_jax.Session(s3r_model, cache="stac")
    assert stac_jax.CacheConfig.parse("window:8") == stac_jax.CacheConfig.window(8)
    with pytest.raises(ValueError, match="unknown cache spec"):
        stac_jax.CacheConfig.parse("lru")


def test_stac_cache_spec_with_options():
    spec = stac_jax.CacheConfig.parse("stac:score_decay=per_frame,voxel_size=0.1,use_anchors=false,chunk_size=1")
    assert spec == stac_jax.CacheConfig.stac(score_decay="per_frame", voxel_size=0.1, use_anchors=False, chunk_size=1)
    assert stac_jax.CacheConfig.parse("stac:") == stac_jax.CacheConfig.stac()
    for bad, problem in [("stac:voxel=0.1", "StacOptions field"), ("stac:voxel_size=big", "expected float"),
                         ("stac:use_spatial=maybe", "true or false"), ("stac:score_decay=per_chunk", "per_frame"),
                         ("stac:gamma=1.5", "gamma must be"), ("stac:voxel_size", "NAME=VALUE")]:
        with pytest.raises(ValueError, match=problem):
            stac_jax.CacheConfig.parse(bad)


class _CacheView(NamedTuple):
    agg: object


def _stream_view(cache, b):
    """What `make_out` reads (agg k / bias) for stream b of a batched cache."""
    agg = cache.agg
    return _CacheView(type(agg)(agg.k[:, b:b + 1], agg.v[:, b:b + 1], agg.bias[:, b:b + 1]))


def _cat_outs(outs):
    axis = {"agg_k": 1, "agg_v": 1, "agg_colsum": 1, "world_points": 0, "world_points_conf": 0, "cam_k": 2,
            "cam_v": 2}
    return FakeOut(**{f: jnp.concatenate([getattr(o, f) for o in outs], axis=axis[f]) for f in FakeOut._fields})


def _masked_tail(out, t_valid):
    """A chunk whose frames >= t_valid are padding: their outputs are garbage (finite) and their column sums 0."""
    n = t_valid * P
    k = out.agg_k.at[:, :, n:].set(7.0)
    v = out.agg_v.at[:, :, n:].set(-7.0)
    colsum = out.agg_colsum.at[..., out.agg_colsum.shape[-1] - (out.agg_k.shape[2] - n):].set(0.0)
    pts = out.world_points.at[:, t_valid:].set(0.3)
    return out._replace(agg_k=k, agg_v=v, agg_colsum=colsum, world_points=pts)


def _assert_same_cache(a, b, msg=""):
    """Integer / bool leaves exactly; float leaves to 1e-5 (batched and single-stream programs are compiled for
    different shapes, so XLA may fuse the float arithmetic differently)."""
    assert jax.tree.structure(a) == jax.tree.structure(b), f"{msg}: the caches have different structures"
    for path, x, y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(a), jax.tree.leaves(b)):
        x, y, name = np.asarray(x), np.asarray(y), f"{msg} {jax.tree_util.keystr(path[0])}"
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)


MASK_OPTS = dict(window_frames=4, anchor_frames=0.4, voxel_size=0.5, max_voxels=64, conf_threshold=2.0)


def _policy(batch, chunk):
    policy = StacPolicy(CFG, stac_jax.CacheConfig.stac(**MASK_OPTS), CameraCacheMode.PER_ITERATION, jnp.float32)
    shape = StreamShape(batch, chunk, HH, WW)
    return policy, shape, jax.jit(lambda c, o, fi, fv: policy.update(c, o, fi, fv, shape))


def test_masked_frames_equal_a_shorter_chunk_and_batch_equals_single_streams():
    """(1) A chunk of 4 whose last 2 frames are masked updates the cache exactly as a chunk of the 2 valid frames.
    (2) B = 2 streams with different data in one update equal two B = 1 updates; a stream whose frames are all
    masked (finished) is left exactly as it was, counters included."""
    pol4, shape4, up4 = _policy(1, 4)
    pol2, _, up2 = _policy(1, 2)
    polb, shapeb, upb = _policy(2, 4)
    one = lambda: jax.tree.map(lambda x: jnp.array(x, copy=True), pol4.init(shape4))  # noqa: E731
    batch = jax.tree.map(lambda x: jnp.array(x, copy=True), polb.init(shapeb))
    singles = [one(), one()]
    singles = [c._replace(extra=c.extra._replace(rng=batch.extra.rng[b:b + 1])) for b, c in enumerate(singles)]
    rngs = [np.random.default_rng(40), np.random.default_rng(41)]
    all_valid = jnp.ones((1, 4), bool)
    for step in range(3):  # warm: window full, evictions and merges happen
        fi = jnp.arange(4 * step, 4 * step + 4, dtype=jnp.int32)[None]
        outs = [make_out(_stream_view(batch, b), 4 * step, 4, step, rngs[b]) for b in range(2)]
        batch, stats = upb(batch, _cat_outs(outs), jnp.concatenate([fi, fi]), jnp.ones((2, 4), bool))
        for b in range(2):
            singles[b], one_stats = up4(singles[b], outs[b], fi, all_valid)
            for name in stats:
                assert int(stats[name][b]) == int(one_stats[name][0]), (step, name)
        for b in range(2):
            _assert_same_cache(_split_stream(batch, b), singles[b], f"step {step} stream {b}")
    assert int(stats["merged_entries"][0] + stats["buffered_entries"][0]) > 0 and int(stats["evicted_tokens"][0]) > 0
    # (1) masked tail vs a shorter chunk
    fi = jnp.arange(12, 16, dtype=jnp.int32)[None]
    out = make_out(_stream_view(batch, 0), 12, 4, 3, np.random.default_rng(7))
    short = FakeOut(agg_k=out.agg_k[:, :, :2 * P], agg_v=out.agg_v[:, :, :2 * P],
                    agg_colsum=jnp.concatenate([out.agg_colsum[..., :out.agg_colsum.shape[-1] - 4 * P],
                                                out.agg_colsum[..., out.agg_colsum.shape[-1] - 4 * P:][..., :2 * P]],
                                               axis=-1),
                    world_points=out.world_points[:, :2], world_points_conf=out.world_points_conf[:, :2],
                    cam_k=out.cam_k[:, :, :, :2], cam_v=out.cam_v[:, :, :, :2])
    masked, _ = up4(singles[0], _masked_tail(out, 2), fi, jnp.array([[True, True, False, False]]))
    want, _ = up2(jax.tree.map(lambda x: jnp.array(x, copy=True), singles[0]), short, fi[:, :2],
                  jnp.ones((1, 2), bool))
    _assert_same_cache(masked, want, "masked tail")
    # (2b) stream 1 finished (every frame masked): unchanged; stream 0 goes on
    before = jax.tree.map(np.asarray, _split_stream(batch, 1))
    outs = [make_out(_stream_view(batch, b), 12, 4, 3, rngs[b]) for b in range(2)]
    batch, stats = upb(batch, _cat_outs(outs), jnp.concatenate([fi, fi]), jnp.array([[True] * 4, [False] * 4]))
    _assert_same_cache(_split_stream(batch, 1), before, "finished stream")
    single0, _ = up4(singles[0], outs[0], fi, all_valid)
    _assert_same_cache(_split_stream(batch, 0), single0, "stream 0 beside a finished stream")


def _split_stream(cache, b):
    """Stream b of a batched STAC cache as a B = 1 cache (test helper: a host-side copy)."""
    agg = type(cache.agg)(*(x[:, b:b + 1] for x in cache.agg))
    cam = type(cache.cam)(cache.cam.k[:, :, b:b + 1], cache.cam.v[:, :, b:b + 1], cache.cam.bias[:, b:b + 1])
    extra = jax.tree.map(lambda x: x[b:b + 1], cache.extra)
    return cache._replace(agg=agg, cam=cam, frames_seen=cache.frames_seen[b:b + 1], extra=extra)
