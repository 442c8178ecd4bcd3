"""Cache attention whose cost follows the filled part of the cache (stac_jax/context_attention.py, issue 13).

Checked against the dense reference over the concatenation [cache | own keys] (float32, max abs error <= 1e-5),
for filled lengths that end inside a block, on a block edge, at capacity, with holes, with a cache that is not a
multiple of the block (the shifted last block), and with invalid own keys. That blocks past the filled length are
never read is shown by filling them with NaN: one read would turn the output into NaN.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pallas_kernels import biased_attention, biased_attention_reference
from stac_jax.attention import AttentionImpl, context_attention
from stac_jax.context_attention import CacheView, KVLayout, filled_length, key_block_size, xla_context_attention

B, T, H, D, C, L = 2, 6, 3, 16, 45, 2
TOL = 1e-5


def make(filled: int, seed: int = 0, own_valid: int = T, hole: int | None = None, poison_from: int | None = None):
    rng = np.random.default_rng(seed)
    q = jnp.asarray(rng.standard_normal((B, T, H, D)), jnp.float32)
    ko, vo = (jnp.asarray(rng.standard_normal((B, T, H, D)), jnp.float32) for _ in range(2))
    bo = jnp.broadcast_to(jnp.where(jnp.arange(T) < own_valid, 0.0, -jnp.inf), (B, H, T))
    kc, vc = (rng.standard_normal((L, B, C, H, D)).astype(np.float32) for _ in range(2))
    bc = np.where(np.arange(C) < filled, rng.standard_normal((L, B, H, C)), -np.inf).astype(np.float32)
    if hole is not None:
        bc[..., hole] = -np.inf
    if poison_from is not None:  # never-visited slots: NaN keys and values
        kc[:, :, poison_from:] = np.nan
        vc[:, :, poison_from:] = np.nan
    return q, (ko, vo, bo), CacheView(jnp.asarray(kc), jnp.asarray(vc), jnp.asarray(bc))


def reference(q, own, ctx, layer):
    ko, vo, bo = own
    kc, vc, bc = (np.nan_to_num(np.asarray(x[layer]), nan=0.0) for x in ctx[:3])
    return biased_attention_reference(q, jnp.concatenate([kc, ko], 1), jnp.concatenate([vc, vo], 1),
                                      jnp.concatenate([bc, bo], -1))[0]


@pytest.mark.parametrize("filled,block,hole", [(0, 8, None), (5, 8, None), (16, 8, None), (45, 8, None),
                                               (30, 16, 3), (45, 45, None), (44, 16, None), (20, None, 7)])
def test_xla_matches_dense_reference(filled, block, hole):
    q, own, ctx = make(filled, hole=hole)
    run = jax.jit(lambda layer: xla_context_attention(q, own, ctx._replace(layer=layer), key_block=block))
    for layer in range(L):
        err = float(jnp.abs(run(layer) - reference(q, own, ctx, layer)).max())
        assert err <= TOL, (layer, err)
    # one layer's arrays (no layer index) give the same result
    k, v, bias = ctx._replace(layer=1).layer_arrays()
    got = xla_context_attention(q, own, CacheView(k, v, bias), key_block=block)
    assert float(jnp.abs(got - reference(q, own, ctx, 1)).max()) <= TOL


def head_major(ctx: CacheView) -> CacheView:
    """The same cache with k, v stored [L, B, H, C, D]."""
    return ctx._replace(k=jnp.swapaxes(ctx.k, 2, 3), v=jnp.swapaxes(ctx.v, 2, 3), layout=KVLayout.HEAD_MAJOR)


@pytest.mark.parametrize("filled,block,hole", [(5, 8, None), (16, 8, None), (30, 16, 3), (44, 16, None),
                                               (45, 45, None), (20, None, 7)])
def test_head_major_cache_matches_dense_reference(filled, block, hole):
    q, own, ctx = make(filled, hole=hole)
    hm = head_major(ctx)
    run = jax.jit(lambda layer: xla_context_attention(q, own, hm._replace(layer=layer), key_block=block))
    for layer in range(L):
        err = float(jnp.abs(run(layer) - reference(q, own, ctx, layer)).max())
        assert err <= TOL, (layer, err)
    # one layer's arrays, and layer_arrays() hands back the token-major [B, C, H, D] arrays
    k, v, bias = hm._replace(layer=1).layer_arrays()
    np.testing.assert_array_equal(np.asarray(k), np.asarray(ctx.k[1]))
    np.testing.assert_array_equal(np.asarray(v), np.asarray(ctx.v[1]))
    one = CacheView(jnp.swapaxes(k, 1, 2), jnp.swapaxes(v, 1, 2), bias, layout=KVLayout.HEAD_MAJOR)
    got = xla_context_attention(q, own, one, key_block=block)
    assert float(jnp.abs(got - reference(q, own, ctx, 1)).max()) <= TOL


def test_head_major_blocks_past_the_filled_length_are_never_read():
    filled, block = 17, 8
    q, own, ctx = make(filled, poison_from=24)
    got = jax.jit(lambda: xla_context_attention(q, own, head_major(ctx)._replace(layer=0), key_block=block))()
    assert np.isfinite(np.asarray(got)).all()
    assert float(jnp.abs(got - reference(q, own, ctx, 0)).max()) <= TOL


def test_a_bad_layout_is_refused():
    q, own, ctx = make(5)
    with pytest.raises(TypeError, match="KVLayout"):
        xla_context_attention(q, own, ctx._replace(layout="head_major"))


@pytest.mark.parametrize("filled", [5, 17, 24])
def test_blocks_past_the_filled_length_are_never_read(filled):
    block = 8
    poison = -(-filled // block) * block  # first slot of the first block wholly past the filled length
    q, own, ctx = make(filled, poison_from=poison)
    got = jax.jit(lambda: xla_context_attention(q, own, ctx._replace(layer=0), key_block=block))()
    assert np.isfinite(np.asarray(got)).all()
    assert float(jnp.abs(got - reference(q, own, ctx, 0)).max()) <= TOL


def test_pallas_kernel_stops_at_kv_len():
    filled, block = 20, 16
    q, own, ctx = make(filled, poison_from=32)
    ko, vo, bo = own
    keys = jnp.concatenate([ko, ctx.k[0]], 1)  # own keys first, as context_attention lays them out
    vals = jnp.concatenate([vo, ctx.v[0]], 1)
    bias = jnp.concatenate([bo, ctx.bias[0]], -1)
    from pallas_kernels import BlockSizes

    out, _, _ = biased_attention(q, keys, vals, bias, return_colsum=False, kv_len=jnp.int32(T + filled),
                                 block_sizes=BlockSizes(block_q=16, block_k=block), interpret=True)
    assert np.isfinite(np.asarray(out)).all()
    assert float(jnp.abs(out - reference(q, own, ctx, 0)).max()) <= TOL
    # through the dispatcher, in interpret mode, with a clean cache
    q, own, ctx = make(filled)
    got = context_attention(q, own, ctx._replace(layer=0), impl=AttentionImpl.PALLAS_INTERPRET)
    assert float(jnp.abs(got - reference(q, own, ctx, 0)).max()) <= TOL


def test_invalid_own_keys_and_an_empty_cache_give_finite_zeros():
    q, own, ctx = make(0, own_valid=0)
    got = np.asarray(xla_context_attention(q, own, ctx._replace(layer=0), key_block=8))
    assert np.all(got == 0.0)
    q, own, ctx = make(12, own_valid=2)
    got = xla_context_attention(q, own, ctx._replace(layer=1), key_block=8)
    assert float(jnp.abs(got - reference(q, own, ctx, 1)).max()) <= TOL


def test_filled_length_and_block_size():
    bias = jnp.full((2, 3, 10), -jnp.inf).at[1, 2, 6].set(0.0).at[0, 0, 2].set(1.0)
    assert int(filled_length(bias)) == 7
    assert int(filled_length(jnp.full((1, 1, 4), -jnp.inf))) == 0
    assert key_block_size(1, 4, 197, 59100) == 2048  # the issue-13 benchmark: 6.4 MB of scores per block
    assert key_block_size(1, 1, 8, 59100) == 2048  # few queries: the largest block
    assert key_block_size(1, 16, 4 * 1041, 13 * 1041) == 128  # released chunk of 4: the score budget binds
    assert key_block_size(1, 1, 1, 50) == 50  # never more than the cache


def test_bfloat16_matches_the_reference_in_bfloat16():
    q, own, ctx = make(30)
    bf = lambda x: x.astype(jnp.bfloat16)  # noqa: E731
    q, own = bf(q), (bf(own[0]), bf(own[1]), own[2])
    ctx = CacheView(bf(ctx.k), bf(ctx.v), ctx.bias, 1)
    got = xla_context_attention(q, own, ctx, key_block=8).astype(jnp.float32)
    want = reference(q, own, ctx, 1).astype(jnp.float32)
    # bf16 inputs and p @ v in bf16 on both sides; float32 softmax statistics: bf16 rounding of the output only
    assert float(jnp.abs(got - want).max()) <= 2e-2


@pytest.mark.parametrize("key_block", [0, -4, 2.5, True])
def test_a_bad_key_block_is_refused_by_name(key_block):
    import jax.numpy as jnp

    from stac_jax.context_attention import CacheView, xla_context_attention

    q = jnp.zeros((1, 2, 1, 8))
    own = (jnp.zeros((1, 2, 1, 8)), jnp.zeros((1, 2, 1, 8)), jnp.zeros((1, 1, 2)))
    ctx = CacheView(jnp.zeros((1, 4, 1, 8)), jnp.zeros((1, 4, 1, 8)), jnp.zeros((1, 1, 4)))
    with pytest.raises(ValueError, match="key_block"):
        xla_context_attention(q, own, ctx, key_block=key_block)
