"""Temporal cache: decayed scores and anchor selection vs the plain reference."""
from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stac_jax.cache import temporal as tp
from stac_jax.cache.temporal import SelectionMode
from tests.stac_reference import decay_scores_ref, select_anchors_ref

L, H, M = 2, 3, 20


@pytest.fixture(autouse=True)
def _strict_jax():
    with jax.numpy_dtype_promotion("strict"), jax.numpy_rank_promotion("raise"):
        yield


def _candidates(rng, density, odd=np.nan):
    scores = rng.integers(0, 4, (L, H, M)).astype(np.float32)  # integer scores: many ties
    scores[0, 0, :4] = [0.0, -0.0, 0.0, -0.0]
    if odd is not None:
        scores[1, 2, 3] = odd
    valid = rng.random((L, H, M)) < density
    return scores, valid


def test_decay_scores_matches_reference():
    rng = np.random.default_rng(0)
    s = rng.random((L, H, M)).astype(np.float32)
    c = rng.random((L, H, M)).astype(np.float32)
    for gamma in (0.9, 0.0, 1.0):
        got = tp.decay_scores(jnp.asarray(s), jnp.asarray(c), gamma)
        assert got.dtype == jnp.float32
        np.testing.assert_allclose(got, decay_scores_ref(s, c, gamma), rtol=1e-6)
    # New tokens start at their own column sum.
    np.testing.assert_allclose(tp.decay_scores(jnp.zeros((L, H, M)), jnp.asarray(c), 0.9), c)


def test_decay_scores_rejects_bad_input():
    x = jnp.zeros((L, H, M))
    with pytest.raises(ValueError, match="differ"):
        tp.decay_scores(x, jnp.zeros((L, H, M + 1)), 0.9)
    with pytest.raises(TypeError, match="colsum"):
        tp.decay_scores(x, jnp.zeros((L, H, M), jnp.int32), 0.9)
    with pytest.raises(ValueError, match="gamma"):
        tp.decay_scores(x, x, 1.5)
    with pytest.raises(ValueError, match="rank"):
        tp.decay_scores(jnp.zeros((H, M)), jnp.zeros((H, M)), 0.9)


# No odd score and >= k valid candidates per row take the float32 top_k; NaN / -inf scores or fewer than k valid
# ones take the int32-key path (temporal._top_k_keep): both must equal the reference
@pytest.mark.parametrize("odd", [np.nan, -np.inf, None], ids=["nan", "-inf", "finite"])
@pytest.mark.parametrize("k", [0, 7, M])
@pytest.mark.parametrize("seed", range(4))
def test_top_k_matches_reference(k, seed, odd):
    rng = np.random.default_rng(seed)
    for density in (0.15, 0.6, 1.0):  # fewer than k valid, more, all
        scores, valid = _candidates(rng, density, odd)
        keep, keep_valid, evict, evict_valid = tp.select_anchors(
            jnp.asarray(scores), jnp.asarray(valid), k)
        keep_r, evict_r = select_anchors_ref(scores, valid, k)
        np.testing.assert_array_equal(keep, keep_r)
        np.testing.assert_array_equal(evict, evict_r)
        np.testing.assert_array_equal(keep_valid, np.take_along_axis(valid, keep_r, 2))
        np.testing.assert_array_equal(evict_valid, np.take_along_axis(valid, evict_r, 2))
        both = np.sort(np.concatenate([np.asarray(keep), np.asarray(evict)], axis=2), axis=2)
        np.testing.assert_array_equal(both, np.broadcast_to(np.arange(M), (L, H, M)))
        n_valid = valid.sum(-1)
        np.testing.assert_array_equal(np.asarray(keep_valid).sum(-1), np.minimum(n_valid, k))


def test_top_k_by_hand():
    scores = jnp.array([[[1.0, 3.0, 3.0, 2.0, 9.0, 0.5]]])
    valid = jnp.array([[[True, True, True, True, False, True]]])
    keep, keep_valid, evict, evict_valid = tp.select_anchors(scores, valid, 3)
    np.testing.assert_array_equal(keep[0, 0], [1, 2, 3])  # ties -> lower index; 4 is invalid
    np.testing.assert_array_equal(evict[0, 0], [0, 5, 4])  # valid first, by index
    np.testing.assert_array_equal(evict_valid[0, 0], [True, True, False])
    assert bool(keep_valid.all())


def test_random_selection_properties():
    rng = np.random.default_rng(1)
    scores, valid = _candidates(rng, 0.5)
    k = 7
    seen = set()
    for i, key in enumerate([jax.random.key(0), jax.random.key(1), jax.random.PRNGKey(2)]):
        keep, keep_valid, evict, evict_valid = tp.select_anchors(
            jnp.asarray(scores), jnp.asarray(valid), k, mode=SelectionMode.RANDOM, rng=key)
        keep, keep_valid = np.asarray(keep), np.asarray(keep_valid)
        np.testing.assert_array_equal(keep_valid, np.take_along_axis(valid, keep, 2))
        np.testing.assert_array_equal(keep_valid.sum(-1), np.minimum(valid.sum(-1), k))
        for l, h in itertools.product(range(L), range(H)):
            kept = keep[l, h][keep_valid[l, h]]
            assert len(set(kept.tolist())) == len(kept) and valid[l, h, kept].all()
        both = np.sort(np.concatenate([keep, np.asarray(evict)], axis=2), axis=2)
        np.testing.assert_array_equal(both, np.broadcast_to(np.arange(M), (L, H, M)))
        seen.add(keep.tobytes())
        again = tp.select_anchors(jnp.asarray(scores), jnp.asarray(valid), k,
                                  mode=SelectionMode.RANDOM, rng=key)[0]
        np.testing.assert_array_equal(again, keep)  # deterministic for a key
    assert len(seen) == 3  # different keys, different picks


def test_random_selection_is_uniform():
    scores = jnp.arange(10, dtype=jnp.float32)[None, None]  # scores must not matter
    valid_np = np.array([1, 0, 1, 1, 0, 1, 1, 0, 1, 0], bool)  # 6 valid
    valid = jnp.asarray(valid_np)[None, None]
    keys = jax.random.split(jax.random.key(42), 3000)
    pick = jax.vmap(lambda r: tp.select_anchors(scores, valid, 3, mode=SelectionMode.RANDOM,
                                                rng=r)[0])(keys)
    pick = np.asarray(pick)[:, 0, 0]  # [3000, 3]
    assert valid_np[pick].all()
    counts = np.bincount(pick.ravel(), minlength=10)
    # Each valid candidate is kept with probability 1/2: 1500 +- 27 (sd); allow ~5 sd.
    assert np.all(np.abs(counts[valid_np] - 1500) < 140), counts
    subsets = {}
    for row in pick:
        subsets[tuple(sorted(row.tolist()))] = subsets.get(tuple(sorted(row.tolist())), 0) + 1
    assert len(subsets) == 20  # C(6, 3)
    assert min(subsets.values()) > 90 and max(subsets.values()) < 220  # 150 +- 12 (sd)


def test_select_anchors_rejects_bad_input():
    s = jnp.zeros((L, H, M))
    v = jnp.ones((L, H, M), bool)
    with pytest.raises(ValueError, match="k must be in"):
        tp.select_anchors(s, v, M + 1)
    with pytest.raises(ValueError, match="k must be in"):
        tp.select_anchors(s, v, -1)
    with pytest.raises(TypeError, match="k must be a Python int"):
        tp.select_anchors(s, v, 2.0)
    with pytest.raises(TypeError, match="mode"):
        tp.select_anchors(s, v, 2, mode="top_k")
    with pytest.raises(ValueError, match="rng"):
        tp.select_anchors(s, v, 2, mode=SelectionMode.RANDOM)
    with pytest.raises(TypeError, match="rng"):
        tp.select_anchors(s, v, 2, mode=SelectionMode.RANDOM, rng=jnp.zeros((2,), jnp.float32))
    with pytest.raises(ValueError, match="valid"):
        tp.select_anchors(s, jnp.ones((L, H, M - 1), bool), 2)
    with pytest.raises(TypeError, match="valid"):
        tp.select_anchors(s, jnp.ones((L, H, M), jnp.int32), 2)


def test_select_anchors_compiles_once():
    rng = np.random.default_rng(3)
    before = tp.TRACE_COUNTS["select_anchors"]
    scores, valid = _candidates(rng, 0.5)
    tp.select_anchors(jnp.asarray(scores), jnp.asarray(valid), 5)
    first = tp.TRACE_COUNTS["select_anchors"]
    assert first - before <= 1
    for _ in range(3):
        scores, valid = _candidates(rng, 0.5)
        tp.select_anchors(jnp.asarray(scores), jnp.asarray(valid), 5)
    assert tp.TRACE_COUNTS["select_anchors"] == first


@pytest.mark.parametrize("mode", [SelectionMode.TOP_K, SelectionMode.RANDOM])
def test_batched_selection_equals_per_stream_selection(mode):
    """The STAC update selects anchors for B streams at once (no vmap); each stream's selection equals
    `select_anchors` on that stream alone (RANDOM: drawn with that stream's key)."""
    rng = np.random.default_rng(9)
    scores = jnp.asarray(rng.normal(size=(3, 2, 4, 30)).astype(np.float32))
    scores = scores.at[:, :, :, :5].set(1.0)  # ties
    valid = jnp.asarray(rng.random((3, 2, 4, 30)) < np.array([0.1, 0.6, 1.0])[:, None, None, None])
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    got = jax.jit(lambda s, v, r: tp.select_anchors_batched(s, v, 7, mode=mode, rngs=r))(scores, valid, keys)
    for b in range(3):
        want = tp.select_anchors(scores[b], valid[b], 7, mode=mode, rng=keys[b])
        for x, y in zip(got, want):
            np.testing.assert_array_equal(x[b], y)


def test_step_decay_per_step_and_per_valid_frame():
    valid = jnp.asarray([[True] * 4, [True, True, False, False], [False] * 4])
    np.testing.assert_allclose(tp.step_decay(0.9, tp.ScoreDecay.PER_STEP, valid), [0.9, 0.9, 0.9], rtol=1e-7)
    np.testing.assert_allclose(tp.step_decay(0.9, "per_frame", valid), [0.9 ** 4, 0.9 ** 2, 1.0], rtol=1e-6)
    with pytest.raises(ValueError):
        tp.step_decay(0.9, "per_chunk", valid)


def test_score_decay_option_is_parsed_and_checked():
    from stac_jax.config import CacheConfig, StacOptions

    assert CacheConfig.stac(score_decay="per_frame").stac_options.score_decay is tp.ScoreDecay.PER_FRAME
    assert StacOptions().score_decay is tp.ScoreDecay.PER_FRAME  # the paper's formula (the registered rule, session 26)
    assert CacheConfig.stac(score_decay="per_step").stac_options.score_decay is tp.ScoreDecay.PER_STEP
    with pytest.raises(ValueError, match="per_step"):
        CacheConfig.stac(score_decay="per_chunk")
    with pytest.raises(TypeError, match="ScoreDecay"):
        StacOptions(score_decay="per_frame")
