"""Spatial token retrieval: neighbour voxels of the visible ones, gathered into a fixed budget.

Shape letters: `L` layers, `H` heads, `V` voxel slots, `G` representatives and `E` buffered
tokens per voxel, `D` head dim, `M` query voxels, `R` retrieval budget.

Paper §3.2 "Token Retrieval": voxelize the decoded points of a step, expand the visible voxel set
to its neighbours within 2x the voxel size (a kNN over voxel centres), and attend to every
representative and buffered token of those voxels, with a count bias `log n` on representatives.
"""
from __future__ import annotations

import functools
from collections import Counter

import jax
import jax.numpy as jnp
import numpy as np

from stac_jax.cache.voxel import (
    VoxelStore,
    _check_array,
    _encode,
    check_store,
    lookup_slots,
    store_dims,
)

# Number of times each jitted core was traced (a Python side effect at trace time).
TRACE_COUNTS: Counter = Counter()

_F32_MAX = float(np.finfo(np.float32).max)


@functools.lru_cache(maxsize=None)
def ball_offsets(radius_voxels: int) -> np.ndarray:
    """[O, 3] int32 integer offsets o with |o|_2 <= radius (33 for radius 2), lexicographic."""
    r = int(radius_voxels)
    rng = np.arange(-r, r + 1)
    grid = np.stack(np.meshgrid(rng, rng, rng, indexing="ij"), axis=-1).reshape(-1, 3)
    keep = np.sum(grid * grid, axis=-1) <= r * r
    return grid[keep].astype(np.int32)


def _neighbor_voxels_impl(store: VoxelStore, query_ijk, query_valid, radius_voxels: int):
    TRACE_COUNTS["neighbor_voxels"] += 1
    V = store.codes.shape[0]
    offsets = jnp.asarray(ball_offsets(radius_voxels))  # [O, 3]
    ijk = query_ijk[:, None, :] + offsets[None, :, :]  # [M, O, 3]
    slot = lookup_slots(store, _encode(ijk))  # [M, O], -1 outside the table / the 10-bit range
    hit = query_valid[:, None] & (slot >= 0)
    return jnp.zeros((V,), jnp.bool_).at[jnp.where(hit, slot, V)].set(True, mode="drop")


_neighbor_voxels_jit = jax.jit(_neighbor_voxels_impl, static_argnames=("radius_voxels",))


def neighbor_voxels(
    store: VoxelStore, query_ijk: jax.Array, query_valid: jax.Array, radius_voxels: int = 2
) -> jax.Array:
    """Table slots within `radius_voxels` voxel sizes of any valid query voxel.

    A slot is selected when its voxel's integer coords differ from a valid query voxel's by an
    offset o with |o|_2 <= radius_voxels (centre-to-centre Euclidean distance in voxel units).
    Implemented as lookups of every query + ball offset in the table.

    Args:
      store: the VoxelStore.
      query_ijk: [M, 3] int32 integer voxel coords (from `voxelize`).
      query_valid: [M] bool.
      radius_voxels: static Python int >= 0.

    Returns:
      selected [V] bool, indexed by slot id.
    """
    check_store(store)
    _check_array("query_ijk", query_ijk, (None, 3), "int")
    _check_array("query_valid", query_valid, (query_ijk.shape[0],), "bool")
    if isinstance(radius_voxels, bool) or not isinstance(radius_voxels, (int, np.integer)):
        raise TypeError(f"radius_voxels must be a Python int, got {type(radius_voxels).__name__}")
    if radius_voxels < 0:
        raise ValueError(f"radius_voxels must be >= 0, got {radius_voxels}")
    return _neighbor_voxels_jit(
        store, query_ijk.astype(jnp.int32), query_valid, radius_voxels=int(radius_voxels)
    )


def _rank_key(x: jax.Array, ok: jax.Array) -> jax.Array:
    """Descending-rank key: valid entries finite-or-+inf, invalid entries -inf, -0.0 == 0.0."""
    x = jnp.where(jnp.isnan(x) | (x == -jnp.inf), -_F32_MAX, x)
    x = jnp.where(x == 0.0, 0.0, x)
    return jnp.where(ok, x, -jnp.inf)


def _retrieve_impl(store: VoxelStore, selected, R: int, count_bias: bool):
    TRACE_COUNTS["retrieve"] += 1
    L, H, V, G, E, D = store_dims(store)
    sel = selected[None, None, :, None]  # [1, 1, V, 1]
    g_ok = (store.g_valid & sel).reshape(L, H, V * G)
    e_ok = (store.e_valid & sel).reshape(L, H, V * E)
    # top_k puts equal keys in index order, i.e. by (slot, index within the voxel).
    _, g_top = jax.lax.top_k(_rank_key(store.g_z.reshape(L, H, V * G), g_ok), min(R, V * G))
    _, e_top = jax.lax.top_k(_rank_key(store.e_score.reshape(L, H, V * E), e_ok), min(R, V * E))
    g_top_ok = jnp.take_along_axis(g_ok, g_top, axis=2)  # valid prefix
    e_top_ok = jnp.take_along_axis(e_ok, e_top, axis=2)
    n_g = jnp.sum(g_top_ok, axis=2, dtype=jnp.int32)[..., None]  # [L, H, 1]
    n_e = jnp.sum(e_top_ok, axis=2, dtype=jnp.int32)[..., None]

    # Output position p holds representative p if p < n_g, else buffered token p - n_g.
    p = jnp.arange(R, dtype=jnp.int32)[None, None, :]  # [1, 1, R]
    from_g = p < n_g  # [L, H, R]
    from_e = ~from_g & (p - n_g < n_e)
    gi = jnp.take_along_axis(
        g_top, jnp.broadcast_to(jnp.minimum(p, g_top.shape[2] - 1), (L, H, R)), axis=2
    )
    ei = jnp.take_along_axis(e_top, jnp.clip(p - n_g, 0, e_top.shape[2] - 1), axis=2)

    def gather(x, i):  # x [L, H, V*K, D], i [L, H, R] -> [L, H, R, D]
        return jnp.take_along_axis(x, i[..., None], axis=2)

    gk = gather(store.g_k.reshape(L, H, V * G, D), gi)
    gv = gather(store.g_v.reshape(L, H, V * G, D), gi)
    ek = gather(store.e_k.reshape(L, H, V * E, D), ei)
    ev = gather(store.e_v.reshape(L, H, V * E, D), ei)
    zero = jnp.zeros((), store.g_k.dtype)
    k = jnp.where(from_g[..., None], gk, jnp.where(from_e[..., None], ek, zero))
    v = jnp.where(from_g[..., None], gv, jnp.where(from_e[..., None], ev, zero))
    if count_bias:
        n = jnp.take_along_axis(store.g_n.reshape(L, H, V * G), gi, axis=2)
        g_bias = jnp.log(jnp.maximum(n, 1.0))
    else:
        g_bias = jnp.zeros((L, H, R), jnp.float32)
    bias = jnp.where(from_g, g_bias, jnp.where(from_e, 0.0, -jnp.inf)).astype(jnp.float32)
    valid = from_g | from_e
    return k, v, bias, valid, jnp.sum(valid, dtype=jnp.int32)


_retrieve_jit = jax.jit(_retrieve_impl, static_argnames=("R", "count_bias"))


def retrieve(
    store: VoxelStore, selected: jax.Array, R: int, *, count_bias: bool = True
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
    """Gathers the G u E entries of the selected voxels into R slots per (layer, head).

    Ranking when over budget: representatives first, by Z descending, then buffered tokens by
    score descending; ties -> lower (slot, index within the voxel). Under budget the rest is padding.

    Args:
      store: the VoxelStore.
      selected: [V] bool slots to read (from `neighbor_voxels`).
      R: budget (static Python int >= 1).
      count_bias: add log(n) to representatives' logits (else 0).

    Returns:
      k, v [L, H, R, D] in the cache dtype (0 in padding), bias [L, H, R] f32 (log n for
      representatives, 0 for buffered tokens, -inf for padding), valid [L, H, R] bool (a prefix),
      n_retrieved [] int32 = valid entries summed over all (L, H).
    """
    check_store(store)
    V = store.codes.shape[0]
    _check_array("selected", selected, (V,), "bool")
    if isinstance(R, bool) or not isinstance(R, (int, np.integer)):
        raise TypeError(f"R must be a Python int, got {type(R).__name__}")
    if R < 1:
        raise ValueError(f"R must be >= 1, got {R}")
    if not isinstance(count_bias, bool):
        raise TypeError(f"count_bias must be a bool, got {type(count_bias).__name__}")
    return _retrieve_jit(store, selected, R=int(R), count_bias=count_bias)
