"""The full / window caches' head-major K, V layout (cache/frames.py): writes land where the token-major ones do.

A head-major cache [L, B, H, C, D] written with `write_frames` must hold, transposed, exactly what a token-major
cache [L, B, C, H, D] holds after the same writes (two streams at different slots, an invalid frame that writes
nothing), with the same bias; the full policy builds head-major caches and reports the capacity from the bias.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from stac_jax.cache import frames as fr
from stac_jax.context_attention import KVLayout

L, B, SLOTS, P, H, D = 2, 2, 4, 3, 2, 5


def written(layout: KVLayout):
    cache = fr.init_kv_slots(L, B, SLOTS, P, H, D, jnp.float32, layout)
    rng = np.random.default_rng(0)
    for step, slots in enumerate(([[0, 1], [2, 3]], [[2, 3], [0, 1]])):
        k = jnp.asarray(rng.standard_normal((L, B, 2 * P, H, D)), jnp.float32)
        v = jnp.asarray(rng.standard_normal((L, B, 2 * P, H, D)), jnp.float32)
        valid = jnp.asarray([[True, True], [True, step == 0]])  # stream 1's second frame of step 1: invalid
        cache = fr.write_frames(cache, k, v, jnp.asarray(slots, jnp.int32), P, valid, layout)
    return cache


def test_head_major_writes_equal_token_major_transposed():
    tm, hm = written(KVLayout.TOKEN_MAJOR), written(KVLayout.HEAD_MAJOR)
    assert tm.k.shape == (L, B, SLOTS * P, H, D) and hm.k.shape == (L, B, H, SLOTS * P, D)
    np.testing.assert_array_equal(np.swapaxes(np.asarray(hm.k), 2, 3), np.asarray(tm.k))
    np.testing.assert_array_equal(np.swapaxes(np.asarray(hm.v), 2, 3), np.asarray(tm.v))
    np.testing.assert_array_equal(np.asarray(hm.bias), np.asarray(tm.bias))
    # stream 1, slot 1 was only written by the invalid frame: still empty
    assert np.all(np.isneginf(np.asarray(hm.bias)[:, 1, :, P:2 * P]))
    assert np.all(np.asarray(hm.k)[:, 1, :, P:2 * P] == 0.0)


def test_a_bad_layout_is_refused():
    with pytest.raises(TypeError, match="KVLayout"):
        fr.init_kv_slots(L, B, SLOTS, P, H, D, jnp.float32, "head_major")
    cache = fr.init_kv_slots(L, B, SLOTS, P, H, D, jnp.float32)
    k = jnp.zeros((L, B, P, H, D))
    with pytest.raises(TypeError, match="KVLayout"):
        fr.write_frames(cache, k, k, jnp.zeros((B, 1), jnp.int32), P, None, "token_major")


def test_the_full_policy_builds_a_head_major_cache():
    from stac_jax.config import CacheConfig, CameraCacheMode, ModelConfig
    from stac_jax.step import StreamShape, make_policy

    cfg = ModelConfig.tiny()
    policy = make_policy(cfg, CacheConfig.full(3), CameraCacheMode.PER_ITERATION, jnp.float32)
    cache = policy.init(StreamShape(1, 1, 28, 28))
    c = cache.agg.bias.shape[-1]
    assert policy.kv_layout is KVLayout.HEAD_MAJOR
    assert cache.agg.k.shape == (cfg.depth, 1, cfg.num_heads, c, cfg.head_dim)
