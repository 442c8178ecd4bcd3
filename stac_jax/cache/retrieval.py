"""Spatial token retrieval: neighbour voxels of the visible ones, gathered into a fixed budget.

Shape letters: `B` streams, `L` layers, `H` heads, `V` voxel slots, `G` representatives and `E`
buffered tokens per voxel, `D` head dim, `M` query voxels, `S` listed candidate voxels, `R`
retrieval budget.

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
    KV_BITS,
    VoxelStore,
    _add_batch,
    _check_array,
    _encode,
    _is_batched,
    _lookup_b,
    check_store,
    decode_kv,
    kv_value_dtype,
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


def _neighbor_slots_impl(store: VoxelStore, query_ijk, query_valid, radius_voxels: int, S: int):
    """Batched: query_ijk [B, M, 3], query_valid [B, M] -> (slots [B, S] ascending, V = padding;
    ok [B, S]; overflow [B] int32 distinct neighbour slots beyond S)."""
    TRACE_COUNTS["neighbor_slots"] += 1
    B, V = store.codes.shape
    offsets = jnp.asarray(ball_offsets(radius_voxels))  # [O, 3]
    ijk = query_ijk[:, :, None, :] + offsets[None, None, :, :]  # [B, M, O, 3]
    slot = _lookup_b(store, _encode(ijk)).reshape(B, -1)  # [B, M*O], -1 outside the table / the 10-bit range
    hit = jnp.repeat(query_valid, offsets.shape[0], axis=1) & (slot >= 0)
    s = jnp.sort(jnp.where(hit, slot, V), axis=1)  # M*O ints per stream, not the store
    prev = jnp.concatenate([jnp.full((B, 1), -1, jnp.int32), s[:, :-1]], axis=1)
    first = (s < V) & (s != prev)
    rank = jnp.cumsum(first, axis=1, dtype=jnp.int32) - 1
    bi = jnp.arange(B, dtype=jnp.int32)[:, None]
    out = jnp.full((B, S), V, jnp.int32).at[bi, jnp.where(first & (rank < S), rank, S)].set(s, mode="drop")
    overflow = jnp.maximum(jnp.sum(first, axis=1, dtype=jnp.int32) - S, 0)
    return out, out < V, overflow


_neighbor_slots_jit = jax.jit(_neighbor_slots_impl, static_argnames=("radius_voxels", "S"))


def _check_radius(radius_voxels):
    if isinstance(radius_voxels, bool) or not isinstance(radius_voxels, (int, np.integer)):
        raise TypeError(f"radius_voxels must be a Python int, got {type(radius_voxels).__name__}")
    if radius_voxels < 0:
        raise ValueError(f"radius_voxels must be >= 0, got {radius_voxels}")
    return int(radius_voxels)


def neighbor_slots(store: VoxelStore, query_ijk: jax.Array, query_valid: jax.Array, radius_voxels: int,
                   max_slots: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Batched store: the distinct table slots within `radius_voxels` of a valid query voxel, as a list.

    Args:
      store: a VoxelStore with the leading B axis.
      query_ijk: [B, M, 3] int32 integer voxel coords (from `voxelize`); query_valid: [B, M] bool.
      radius_voxels: static Python int >= 0; max_slots: static S, the list length.

    Returns:
      slots [B, S] int32 in ascending order (V where unused), ok [B, S] bool, overflow [B] int32 (neighbour
      slots left out because more than S were found: the S lowest slots are kept). Cost follows M (the
      query) and S, not the capacity V.
    """
    check_store(store)
    B = store.codes.shape[0]
    _check_array("query_ijk", query_ijk, (B, None, 3), "int")
    _check_array("query_valid", query_valid, (B, query_ijk.shape[1]), "bool")
    return _neighbor_slots_jit(store, query_ijk.astype(jnp.int32), query_valid,
                               radius_voxels=_check_radius(radius_voxels), S=int(max_slots))


def neighbor_voxels(
    store: VoxelStore, query_ijk: jax.Array, query_valid: jax.Array, radius_voxels: int = 2
) -> jax.Array:
    """Table slots within `radius_voxels` voxel sizes of any valid query voxel, as a mask.

    A slot is selected when its voxel's integer coords differ from a valid query voxel's by an
    offset o with |o|_2 <= radius_voxels (centre-to-centre Euclidean distance in voxel units).
    Implemented as lookups of every query + ball offset in the table (`neighbor_slots`).

    Args:
      store: the VoxelStore (one stream, or with the B axis: then the queries have it too).
      query_ijk: [(B,) M, 3] int32 integer voxel coords (from `voxelize`).
      query_valid: [(B,) M] bool.
      radius_voxels: static Python int >= 0.

    Returns:
      selected [(B,) V] bool, indexed by slot id.
    """
    check_store(store)
    batched = _is_batched(store)
    bshape = tuple(store.n_used.shape)
    _check_array("query_ijk", query_ijk, bshape + (None, 3), "int")
    _check_array("query_valid", query_valid, bshape + (query_ijk.shape[-2],), "bool")
    radius_voxels = _check_radius(radius_voxels)
    b = store if batched else _add_batch(store)
    q, qv = (query_ijk, query_valid) if batched else (query_ijk[None], query_valid[None])
    B, V = b.codes.shape
    S = min(V, q.shape[1] * len(ball_offsets(radius_voxels)))
    slots, _, _ = neighbor_slots(b, q, qv, radius_voxels, S)
    sel = jnp.zeros((B, V), jnp.bool_).at[jnp.arange(B)[:, None], slots].set(True, mode="drop")
    return sel if batched else sel[0]


def _rank_key(x: jax.Array, ok: jax.Array) -> jax.Array:
    """Descending-rank key: valid entries finite-or-+inf, invalid entries -inf, -0.0 == 0.0."""
    x = jnp.where(jnp.isnan(x) | (x == -jnp.inf), -_F32_MAX, x)
    x = jnp.where(x == 0.0, 0.0, x)
    return jnp.where(ok, x, -jnp.inf)


def _gather_slots(x, slots):
    """x [B, L, H, V, K, ...], slots [B, S] -> [B, L, H, S, K, ...] (slots clipped; mask separately)."""
    V = x.shape[3]
    idx = jnp.clip(slots, 0, V - 1).reshape(slots.shape[:1] + (1, 1) + slots.shape[1:] + (1,) * (x.ndim - 4))
    return jnp.take_along_axis(x, idx, axis=3)


def _retrieve_impl(store: VoxelStore, slots, slots_ok, R: int, count_bias: bool, with_source: bool = False,
                   value_dtype=None):
    TRACE_COUNTS["retrieve"] += 1
    L, H, V, G, E, D = store_dims(store)
    B, S = slots.shape
    sel = slots_ok[:, None, None, :, None]  # [B, 1, 1, S, 1]
    g_ok = (_gather_slots(store.g_valid, slots) & sel).reshape(B, L, H, S * G)
    e_ok = (_gather_slots(store.e_valid, slots) & sel).reshape(B, L, H, S * E)
    g_z = _gather_slots(store.g_z, slots).reshape(B, L, H, S * G)
    e_s = _gather_slots(store.e_score, slots).reshape(B, L, H, S * E)
    # top_k puts equal keys in index order, i.e. by (slot, index within the voxel): slots ascend.
    _, g_top = jax.lax.top_k(_rank_key(g_z, g_ok), min(R, S * G))  # [B, L, H, <=R] candidate entries
    _, e_top = jax.lax.top_k(_rank_key(e_s, e_ok), min(R, S * E))
    n_g = jnp.sum(jnp.take_along_axis(g_ok, g_top, axis=3), axis=3, dtype=jnp.int32)[..., None]  # [B, L, H, 1]
    n_e = jnp.sum(jnp.take_along_axis(e_ok, e_top, axis=3), axis=3, dtype=jnp.int32)[..., None]

    # Output position p holds representative p if p < n_g, else buffered token p - n_g.
    p = jnp.arange(R, dtype=jnp.int32)[None, None, None, :]  # [1, 1, 1, R]
    from_g = p < n_g  # [B, L, H, R]
    from_e = ~from_g & (p - n_g < n_e)
    gi = jnp.take_along_axis(g_top, jnp.broadcast_to(jnp.minimum(p, g_top.shape[3] - 1), (B, L, H, R)), axis=3)
    ei = jnp.take_along_axis(e_top, jnp.clip(p - n_g, 0, e_top.shape[3] - 1), axis=3)

    def to_store(i, K):  # candidate entry index -> flat store entry index slot*K + j
        slot = jnp.take_along_axis(jnp.broadcast_to(slots[:, None, None, :], (B, L, H, S)), i // K, axis=3)
        return jnp.clip(slot, 0, V - 1) * K + i % K

    def gather(x, i):  # x [B, L, H, V*K, D] (K/V storage), i [B, L, H, R] -> values [B, L, H, R, D]
        return decode_kv(jnp.take_along_axis(x, i[..., None], axis=3), value_dtype)

    gs, es = to_store(gi, G), to_store(ei, E)
    gk = gather(store.g_k.reshape(B, L, H, V * G, D), gs)
    gv = gather(store.g_v.reshape(B, L, H, V * G, D), gs)
    ek = gather(store.e_k.reshape(B, L, H, V * E, D), es)
    ev = gather(store.e_v.reshape(B, L, H, V * E, D), es)
    zero = jnp.zeros((), gk.dtype)
    k = jnp.where(from_g[..., None], gk, jnp.where(from_e[..., None], ek, zero))
    v = jnp.where(from_g[..., None], gv, jnp.where(from_e[..., None], ev, zero))
    if count_bias:
        n = jnp.take_along_axis(store.g_n.reshape(B, L, H, V * G), gs, axis=3)
        g_bias = jnp.log(jnp.maximum(n, 1.0))
    else:
        g_bias = jnp.zeros((B, L, H, R), jnp.float32)
    bias = jnp.where(from_g, g_bias, jnp.where(from_e, 0.0, -jnp.inf)).astype(jnp.float32)
    valid = from_g | from_e
    out = (k, v, bias, valid, jnp.sum(valid, axis=(1, 2, 3), dtype=jnp.int32))
    if with_source:  # the store slot each output entry came from (-1: padding)
        out += (jnp.where(from_g, gs // G, jnp.where(from_e, es // E, -1)),)
    return out


_retrieve_jit = jax.jit(_retrieve_impl, static_argnames=("R", "count_bias", "with_source", "value_dtype"))


def _value_dtype(store: VoxelStore, value_dtype):
    """The dtype retrieval returns k, v in: a float store's own, or `value_dtype` for a store of 16-bit bits."""
    if value_dtype is None:
        if store.g_k.dtype == KV_BITS:
            raise TypeError("this store holds 16-bit keys/values as uint16 bits: pass value_dtype (the cache's "
                            "float16 or bfloat16)")
        return store.g_k.dtype
    return kv_value_dtype(store.g_k.dtype, value_dtype)


def _check_budget(R, count_bias):
    if isinstance(R, bool) or not isinstance(R, (int, np.integer)):
        raise TypeError(f"R must be a Python int, got {type(R).__name__}")
    if R < 1:
        raise ValueError(f"R must be >= 1, got {R}")
    if not isinstance(count_bias, bool):
        raise TypeError(f"count_bias must be a bool, got {type(count_bias).__name__}")


def retrieve_slots(store: VoxelStore, slots: jax.Array, slots_ok: jax.Array, R: int, *, count_bias: bool = True,
                   with_source: bool = False, value_dtype=None):
    """Batched store: gathers the G u E entries of the listed slots (`neighbor_slots`) into R slots per
    (layer, head). Only the listed voxels are read: the cost follows S, not the capacity V.

    slots [B, S] int32 (ascending; ties in the ranking go to the earlier list position), slots_ok [B, S].
    Returns k, v [B, L, H, R, D], bias [B, L, H, R], valid [B, L, H, R], n_retrieved [B] (see `retrieve`), and
    with `with_source=True` also source [B, L, H, R] int32: the store slot of each entry (-1: padding).
    value_dtype: the dtype of the returned k, v; needed for a store of 16-bit K/V (`voxel.kv_storage_dtype`),
    which holds their bits; a float store returns its own dtype.
    """
    check_store(store)
    B = store.codes.shape[0]
    value_dtype = _value_dtype(store, value_dtype)
    _check_array("slots", slots, (B, None), "int")
    _check_array("slots_ok", slots_ok, (B, slots.shape[1]), "bool")
    _check_budget(R, count_bias)
    return _retrieve_jit(store, slots.astype(jnp.int32), slots_ok, R=int(R), count_bias=count_bias,
                         with_source=bool(with_source), value_dtype=jnp.dtype(value_dtype))


def retrieve(
    store: VoxelStore, selected: jax.Array, R: int, *, count_bias: bool = True, value_dtype=None
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
    """Gathers the G u E entries of the selected voxels into R slots per (layer, head).

    Ranking when over budget: representatives first, by Z descending, then buffered tokens by
    score descending; ties -> lower (slot, index within the voxel). Under budget the rest is padding.

    Args:
      store: the VoxelStore (one stream, or with the B axis: then `selected` has it too).
      selected: [(B,) V] bool slots to read (from `neighbor_voxels`).
      R: budget (static Python int >= 1).
      count_bias: add log(n) to representatives' logits (else 0).
      value_dtype: dtype of the returned k, v (needed for a store of 16-bit K/V; see `retrieve_slots`).

    Returns:
      k, v [(B,) L, H, R, D] in the cache dtype (0 in padding), bias [(B,) L, H, R] f32 (log n for
      representatives, 0 for buffered tokens, -inf for padding), valid [(B,) L, H, R] bool (a prefix),
      n_retrieved [(B,)] int32 = valid entries summed over all (L, H).
    """
    check_store(store)
    batched = _is_batched(store)
    V = store.codes.shape[-1]
    _check_array("selected", selected, tuple(store.n_used.shape) + (V,), "bool")
    _check_budget(R, count_bias)
    value_dtype = _value_dtype(store, value_dtype)
    b, sel = (store, selected) if batched else (_add_batch(store), selected[None])
    slots = jax.vmap(lambda m: jnp.nonzero(m, size=V, fill_value=V)[0])(sel).astype(jnp.int32)
    out = _retrieve_jit(b, slots, slots < V, R=int(R), count_bias=count_bias, value_dtype=jnp.dtype(value_dtype))
    return out if batched else tuple(x[0] for x in out)
