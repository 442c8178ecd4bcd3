"""The compiled STAC update allocates no copy of the voxel store or of the K/V cache (issue 12: memory that
follows use).

XLA's own accounting of the compiled step (`memory_analysis().temp_size_in_bytes`, compile only, no data) must
not grow with the store's capacity V: a select, sort or copy of the whole store per step would add about its
size. The cache is donated, as in every stream step. Before the store kept 16-bit K/V as uint16 bits, the
bfloat16 step's temporaries were twice the store (bench/RESULTS.md, session 5).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import pytest

import stac_jax
from stac_jax.cache.stac import StacPolicy
from stac_jax.config import CameraCacheMode, ModelConfig
from stac_jax.step import StreamShape

CFG = ModelConfig.tiny()
HH, WW, T = 56, 70, 4


class FakeOut(NamedTuple):
    """The ModelOut fields the policy update reads."""

    agg_k: jax.ShapeDtypeStruct
    agg_v: jax.ShapeDtypeStruct
    agg_colsum: jax.ShapeDtypeStruct
    world_points: jax.ShapeDtypeStruct
    world_points_conf: jax.ShapeDtypeStruct
    cam_k: jax.ShapeDtypeStruct
    cam_v: jax.ShapeDtypeStruct


def _fake_out(cfg, cache, dtype) -> FakeOut:
    """ShapeDtypeStructs of the model outputs of one chunk (compile only)."""
    p = cfg.tokens_per_frame(HH, WW)
    n, c = T * p, cache.agg.k.shape[2]
    sds = jax.ShapeDtypeStruct
    kv = sds((cfg.depth, 1, n, cfg.num_heads, cfg.head_dim), dtype)
    hc, dc = cfg.cam_heads, 2 * cfg.embed_dim // cfg.cam_heads
    cam = sds((cfg.cam_iterations, cfg.cam_trunk_depth, 1, T, hc, dc), dtype)
    return FakeOut(kv, kv, sds((cfg.depth, 1, cfg.num_heads, c + n), jnp.float32), sds((1, T, HH, WW, 3), jnp.float32),
                   sds((1, T, HH, WW), jnp.float32), cam, cam)


def _nbytes(arrays) -> int:
    return sum(x.size * jnp.dtype(x.dtype).itemsize for x in jax.tree.leaves(arrays))


def _compiled_update(dtype, **options):
    """(temporaries in bytes of the compiled, cache-donated update, the abstract cache) for these StacOptions."""
    policy = StacPolicy(CFG, stac_jax.CacheConfig.stac(**options), CameraCacheMode.PER_ITERATION, dtype)
    shape = StreamShape(1, T, HH, WW)
    cache = jax.eval_shape(lambda: policy.init(shape))
    out = _fake_out(CFG, cache, dtype)
    fi = jax.ShapeDtypeStruct((1, T), jnp.int32)

    def update(c, o, f):
        return policy.update(c, o, f, jnp.ones(f.shape, bool), shape)

    compiled = jax.jit(update, donate_argnums=(0,)).lower(cache, out, fi).compile()
    return compiled.memory_analysis().temp_size_in_bytes, cache


def _temp_and_store_bytes(voxels: int, dtype) -> tuple[int, int]:
    temp, cache = _compiled_update(dtype, max_voxels=voxels, store_budget_bytes=1 << 50)
    return temp, _nbytes(cache.extra.store)


def _growth(dtype) -> tuple[int, int]:
    temp_small, store_small = _temp_and_store_bytes(256, dtype)
    temp_big, store_big = _temp_and_store_bytes(1024, dtype)
    return temp_big - temp_small, store_big - store_small


def test_update_temporaries_do_not_grow_with_the_store_float32():
    temp, store = _growth(jnp.float32)
    assert store > 0
    assert temp <= 0.05 * store, f"temporaries grew by {temp} B for {store} B more store"


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float16], ids=["bfloat16", "float16"])
def test_update_temporaries_do_not_grow_with_the_store_16_bit(dtype):
    # XLA's CPU backend scatters 16-bit floats in float32 (a copy of the whole operand there and back): the store
    # keeps 16-bit K/V as uint16 bits (voxel.kv_storage_dtype), whose scatter is in place
    temp, store = _growth(dtype)
    assert temp <= 0.05 * store, f"temporaries grew by {temp} B for {store} B more store"


def _temp_and_cache_bytes(window_frames: int, dtype) -> tuple[int, int]:
    temp, cache = _compiled_update(dtype, window_frames=window_frames, max_voxels=64)
    return temp, _nbytes((cache.agg.k, cache.agg.v))


def test_update_writes_the_kv_cache_in_place():
    # A longer window adds cache slots the chunk does not touch (chunk 4 < window 16): the step's temporaries must
    # not follow them. Before the writes were ordered after the merge's reads (stac.write_temporal), XLA kept a
    # copy of the whole donated K/V cache: its temporaries grew by about the cache's growth.
    # float32 only: on the CPU a 16-bit cache is still copied once, as float32, by the merge's row gathers inside
    # its loops (XLA's CPU backend gathers 16-bit floats in float32: bench/RESULTS.md, session 6); GPUs gather
    # them natively
    temp_small, kv_small = _temp_and_cache_bytes(4, jnp.float32)
    temp_big, kv_big = _temp_and_cache_bytes(16, jnp.float32)
    assert kv_big - kv_small > 0
    assert temp_big - temp_small <= 0.1 * (kv_big - kv_small), (
        f"temporaries grew by {temp_big - temp_small} B for {kv_big - kv_small} B more K/V cache")


def _step_temp_and_cache_bytes(window_frames: int) -> tuple[int, int]:
    from stac_jax.checkpoint import param_shapes
    from stac_jax.step import make_policy, make_step

    mode = CameraCacheMode.PER_ITERATION
    policy = make_policy(CFG, stac_jax.CacheConfig.stac(window_frames=window_frames, max_voxels=64), mode,
                         jnp.float32)
    shape = StreamShape(1, T, HH, WW)
    step = make_step(CFG, policy, shape, jnp.float32, mode)
    cache = jax.eval_shape(lambda: policy.init(shape))
    frames = jax.ShapeDtypeStruct((1, T, HH, WW, 3), jnp.float32)
    compiled = step.lower(param_shapes(CFG, stacked=True), cache, frames).compile()
    return compiled.memory_analysis().temp_size_in_bytes, _nbytes((cache.agg.k, cache.agg.v))


def test_stream_step_writes_the_kv_cache_in_place():
    # The same in the whole jitted step (forward + update, cache donated): the forward's attention reads the cache
    # too, and the update's writes must come after those reads without a copy (measured before the change: the
    # step's temporaries grew by 0.64 MB for 0.62 MB more cache; after: by 0.02 MB).
    temp_small, kv_small = _step_temp_and_cache_bytes(4)
    temp_big, kv_big = _step_temp_and_cache_bytes(16)
    assert temp_big - temp_small <= 0.1 * (kv_big - kv_small), (
        f"step temporaries grew by {temp_big - temp_small} B for {kv_big - kv_small} B more K/V cache")
