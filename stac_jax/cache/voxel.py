"""Long-term spatial token cache: Morton codes, the voxel table, and online token merging.

Implements the "Long-term Spatial Token Caching" of STAC (paper §3.2 and Supplementary B,
Algorithm 1) for B streams, all global-attention layers and heads at once.

Shape letters: `B` streams, `L` layers, `H` heads, `V` voxel slots, `G` merged representatives
per voxel, `E` buffered evicted tokens per voxel, `D` head dim, `N` tokens of one call,
`R` rows (= B·L·H).

Design, all fixed-shape and jittable:

* Voxels. `ijk = floor(xyz / voxel_size)`, each coordinate in [-512, 511] (10 bits signed),
  packed into a 30-bit Morton code (bits of i+512, j+512, k+512 interleaved, x in bit 0).
  Points that are invalid, non-finite or outside that range have no voxel.
* Store. Every leaf has a leading stream axis B (the public functions also take a store without
  it: they add and remove the axis). A voxel slot is one page of G + E entries in every
  (layer, head); V = the number of pages the byte budget buys (`pages_for_budget`).
* Table. A map from code to slot per stream: `codes [B, V]` sorted ascending with an int32-max
  sentinel for empty entries and a parallel `slot_of`; lookup is `jnp.searchsorted`;
  `slot_code [B, V]` is the code each slot holds (-1 = free), so a token that remembers
  (slot, code) can tell whether its voxel is still there. New codes of a call take the lowest
  free slots in order of their first appearance in the call (lowest token index first).
* Full table (`FullPolicy`). EVICT_LRU (the default of the STAC policy): the voxels least
  recently used (observed or retrieved, `last_used`; ties -> lowest slot) that this call does not
  touch are evicted, their slots freed and reused, and counted in `evicted`. DROP_NEW (ablation):
  tokens whose voxel is not yet in the table get slot -1 and are counted in `dropped`.
* Merging. Per (layer, head, voxel) the dual cache of Algorithm 1: `G` merged representatives
  with cumulative weight `Z` and token count `n`, and a buffer `E` of evicted tokens that have
  not been merged. Tokens of one call are processed in index order within each voxel; voxels
  are independent. The batch is folded into the row axis (no vmap of the loops); the state of a
  block of voxel groups (all but the buffer's keys and values, written in place) is gathered once,
  looped over on that small block, and scattered once (see `merge_tokens`), so the cost follows the
  tokens merged, not the capacity.

Counting rule for `dropped`: it counts tokens, once each, at `assign_slots` time (one voxel
assignment serves every layer and head): tokens refused because the table was full (DROP_NEW),
plus, when the caller passes `valid`, valid tokens without a voxel. `merge_tokens` skips slot -1
entries without counting them again (it cannot tell padding from dropped tokens).
"""
from __future__ import annotations

import enum
import math
from collections import Counter
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# Number of times each jitted core was traced (a Python side effect at trace time); the tests
# use it to check that repeated calls with the same shapes compile once.
TRACE_COUNTS: Counter = Counter()

MORTON_BITS = 10                      # bits per coordinate
COORD_MIN = -(1 << (MORTON_BITS - 1))  # -512
COORD_MAX = (1 << (MORTON_BITS - 1)) - 1  # 511
CODE_LIMIT = 1 << (3 * MORTON_BITS)   # codes lie in [0, 2**30)
EMPTY_CODE = np.iinfo(np.int32).max   # sentinel of an empty table entry
NO_VOXEL = -1                         # code / slot of a token without a voxel
COS_EPS = 1e-6                        # norms are clamped to this in cosine similarities


class MergeWeighting(enum.Enum):
    """Weights of merging, aggregation and re-merging."""

    COSINE_EXP = "cosine_exp"  # w = exp(cos_k), as in the paper (following D2O)
    UNIFORM = "uniform"        # every token weighs 1 (w = omega = 1, w_hat = Z_l): the "uniform merging" ablation


class VoxelStore(NamedTuple):
    """Spatial cache of B streams (every leaf has a leading B axis; the public functions also take a
    store without it). V voxel slots (pages), each with G + E entries per (layer, head)."""

    codes: jax.Array      # [B, V] int32 sorted Morton codes, EMPTY_CODE for empty entries
    slot_of: jax.Array    # [B, V] int32 slot id of codes[i] (-1 for empty entries)
    slot_code: jax.Array  # [B, V] int32 code held by each slot (-1: free slot)
    slot_ijk: jax.Array   # [B, V, 3] int32 integer voxel coords of each slot
    last_used: jax.Array  # [B, V] int32 frame index of the last observation / retrieval of each slot
    n_used: jax.Array     # [B] int32 slots in use
    g_k: jax.Array        # [B, L, H, V, G, D] kv storage dtype (`kv_storage_dtype`), merged representatives (keys)
    g_v: jax.Array        # [B, L, H, V, G, D] kv storage dtype, merged representatives (values)
    g_z: jax.Array        # [B, L, H, V, G] f32 cumulative weight Z
    g_n: jax.Array        # [B, L, H, V, G] f32 token count n (for the log n bias)
    g_score: jax.Array    # [B, L, H, V, G] f32 pivot score (max over everything merged in)
    g_valid: jax.Array    # [B, L, H, V, G] bool
    e_k: jax.Array        # [B, L, H, V, E, D] kv storage dtype, buffered evicted tokens (keys)
    e_v: jax.Array        # [B, L, H, V, E, D] kv storage dtype, buffered evicted tokens (values)
    e_score: jax.Array    # [B, L, H, V, E] f32
    e_valid: jax.Array    # [B, L, H, V, E] bool, always a prefix (the buffer fills in order)
    n_g: jax.Array        # [B] int32 valid representatives over all (L, H, V) (running count)
    n_e: jax.Array        # [B] int32 buffered tokens over all (L, H, V) (running count)
    dropped: jax.Array    # [B] int32 tokens dropped so far (table full / no voxel), see module doc
    evicted: jax.Array    # [B] int32 voxels evicted so far (EVICT_LRU)


def _check_pos_int(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be a Python int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _check_array(name: str, x, shape: tuple, kind: str) -> None:
    """Checks rank/shape (None = any size) and dtype kind ('int', 'float', 'bool', 'kv': float or uint16 bits)."""
    if not hasattr(x, "shape") or not hasattr(x, "dtype"):
        raise TypeError(f"{name} must be an array, got {type(x).__name__}")
    if len(x.shape) != len(shape) or any(
        want is not None and got != want for got, want in zip(x.shape, shape)
    ):
        want_s = "[" + ", ".join("?" if w is None else str(w) for w in shape) + "]"
        raise ValueError(f"{name} must have shape {want_s}, got {tuple(x.shape)}")
    ok = {
        "int": jnp.issubdtype(x.dtype, jnp.integer),
        "float": jnp.issubdtype(x.dtype, jnp.floating),
        "bool": x.dtype == jnp.bool_,
        "kv": jnp.issubdtype(x.dtype, jnp.floating) or x.dtype == jnp.uint16,
    }[kind]
    if not ok:
        raise TypeError(f"{name} must have a {kind} dtype, got {x.dtype}")


# ----------------------------------------------------------------------------------------------
# Morton codes and voxelization
# ----------------------------------------------------------------------------------------------


def _spread_bits(x: jax.Array) -> jax.Array:
    """uint32 with 10 low bits -> the same bits at positions 0, 3, 6, ..., 27."""
    x = x & 0x3FF
    x = (x | (x << 16)) & 0x030000FF
    x = (x | (x << 8)) & 0x0300F00F
    x = (x | (x << 4)) & 0x030C30C3
    x = (x | (x << 2)) & 0x09249249
    return x


def _compact_bits(x: jax.Array) -> jax.Array:
    """Inverse of `_spread_bits`: bits 0, 3, 6, ..., 27 -> the 10 low bits."""
    x = x & 0x09249249
    x = (x | (x >> 2)) & 0x030C30C3
    x = (x | (x >> 4)) & 0x0300F00F
    x = (x | (x >> 8)) & 0x030000FF
    x = (x | (x >> 16)) & 0x3FF
    return x


def _in_range(ijk: jax.Array) -> jax.Array:
    """[..., 3] int -> [...] bool: every coordinate in [-512, 511]."""
    return jnp.all((ijk >= COORD_MIN) & (ijk <= COORD_MAX), axis=-1)


def _encode(ijk: jax.Array) -> jax.Array:
    """[..., 3] int32 -> [...] int32 Morton code, NO_VOXEL where a coordinate is out of range."""
    u = (ijk.astype(jnp.int32) - COORD_MIN).astype(jnp.uint32)  # [..., 3] in [0, 1024)
    code = (
        _spread_bits(u[..., 0])
        | (_spread_bits(u[..., 1]) << 1)
        | (_spread_bits(u[..., 2]) << 2)
    )
    return jnp.where(_in_range(ijk), code.astype(jnp.int32), NO_VOXEL)


def _decode(code: jax.Array) -> jax.Array:
    """[...] int32 code in [0, 2**30) -> [..., 3] int32 voxel coords."""
    u = code.astype(jnp.uint32)
    ijk = jnp.stack(
        [_compact_bits(u), _compact_bits(u >> 1), _compact_bits(u >> 2)], axis=-1
    )
    return ijk.astype(jnp.int32) + COORD_MIN


_encode_jit = jax.jit(_encode)
_decode_jit = jax.jit(_decode)


def morton_encode(ijk: jax.Array) -> jax.Array:
    """Integer voxel coords [N, 3] int32 -> Morton codes [N] int32.

    Bits of (i+512, j+512, k+512) are interleaved, x in bit 0, y in bit 1, z in bit 2. Rows with a
    coordinate outside [-512, 511] get NO_VOXEL (-1) instead of a wrapped code.
    """
    _check_array("ijk", ijk, (None, 3), "int")
    return _encode_jit(ijk)


def morton_decode(code: jax.Array) -> jax.Array:
    """Morton codes [N] int32 in [0, 2**30) -> integer voxel coords [N, 3] int32."""
    _check_array("code", code, (None,), "int")
    return _decode_jit(code)


@jax.jit
def _voxelize(xyz, valid, voxel_size):
    TRACE_COUNTS["voxelize"] += 1
    f = jnp.floor(xyz.astype(jnp.float32) / voxel_size)  # [N, 3]
    ok = valid & jnp.all(
        jnp.isfinite(f) & (f >= COORD_MIN) & (f <= COORD_MAX), axis=-1
    )  # [N]
    ijk = jnp.where(ok[:, None], f, 0.0).astype(jnp.int32)  # [N, 3]
    code = jnp.where(ok, _encode(ijk), NO_VOXEL)
    return ijk, code, ok


def voxelize(xyz: jax.Array, valid: jax.Array, voxel_size) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Assigns points to voxels.

    Args:
      xyz: [N, 3] float world points (the model's pointmap units).
      valid: [N] bool, points to voxelize (e.g. confident, non-special tokens).
      voxel_size: edge length of a voxel (> 0; a Python number is checked).

    Returns:
      ijk [N, 3] int32 (0 where no voxel), code [N] int32 (NO_VOXEL = -1 where no voxel),
      has_voxel [N] bool = valid & finite & every coordinate of floor(xyz / voxel_size) in
      [-512, 511]. `count_no_voxel(valid, has_voxel)` counts the valid points left out.
    """
    _check_array("xyz", xyz, (None, 3), "float")
    _check_array("valid", valid, (xyz.shape[0],), "bool")
    if isinstance(voxel_size, (int, float, np.number)) and not (
        math.isfinite(voxel_size) and voxel_size > 0
    ):
        raise ValueError(f"voxel_size must be finite and > 0, got {voxel_size}")
    return _voxelize(xyz, valid, jnp.asarray(voxel_size, jnp.float32))


def count_no_voxel(valid: jax.Array, has_voxel: jax.Array) -> jax.Array:
    """[] int32: valid points that got no voxel (non-finite or outside the 10-bit range)."""
    return jnp.sum(valid & ~has_voxel, dtype=jnp.int32)


# ----------------------------------------------------------------------------------------------
# The store and its table
# ----------------------------------------------------------------------------------------------

_ENTRY_FIELDS = ("g_k", "g_v", "g_z", "g_n", "g_score", "g_valid", "e_k", "e_v", "e_score", "e_valid")
KV_BITS = jnp.dtype(jnp.uint16)  # how the store holds 16-bit float keys and values


def kv_storage_dtype(dtype) -> jnp.dtype:
    """The dtype of the store's K/V arrays for keys and values of `dtype`: 16-bit floats are kept as their bit
    patterns (uint16). XLA's CPU backend has no 16-bit float scatter: it converts the whole operand to float32,
    scatters and converts back, i.e. a float32 copy of the K/V store per merge write; an integer scatter is in
    place (bench/RESULTS.md, session 5). Other dtypes are kept as they are."""
    dtype = jnp.dtype(dtype)
    return KV_BITS if dtype.itemsize == 2 else dtype


def kv_value_dtype(store_kv_dtype, value_dtype) -> jnp.dtype:
    """The value dtype of K/V held as `store_kv_dtype`, given the caller's `value_dtype` (its cache's dtype):
    a bits store needs a 16-bit float (which one the bits are); a float store keeps its own dtype."""
    store_kv_dtype, value_dtype = jnp.dtype(store_kv_dtype), jnp.dtype(value_dtype)
    if store_kv_dtype == KV_BITS:
        if not (jnp.issubdtype(value_dtype, jnp.floating) and value_dtype.itemsize == 2):
            raise TypeError(f"the store holds 16-bit float keys/values as uint16 bits; the tokens must be a 16-bit "
                            f"float (float16 or bfloat16, the store's dtype), got {value_dtype}")
        return value_dtype
    return store_kv_dtype


def encode_kv(x: jax.Array, value_dtype, store_kv_dtype) -> jax.Array:
    """Values (any float dtype) -> the store's K/V storage (rounded to `value_dtype`)."""
    x = x.astype(value_dtype)
    return jax.lax.bitcast_convert_type(x, KV_BITS) if jnp.dtype(store_kv_dtype) == KV_BITS else x


def decode_kv(x: jax.Array, value_dtype) -> jax.Array:
    """The store's K/V storage -> values of `value_dtype` (a bitcast for 16-bit floats; no copy of the store
    when applied to gathered rows)."""
    return jax.lax.bitcast_convert_type(x, value_dtype) if x.dtype == KV_BITS else x


def _is_batched(store: VoxelStore) -> bool:
    return store.n_used.ndim == 1


def _add_batch(store: VoxelStore) -> VoxelStore:
    return jax.tree.map(lambda x: x[None], store)


def _drop_batch(store: VoxelStore) -> VoxelStore:
    return jax.tree.map(lambda x: x[0], store)


def page_bytes(L: int, H: int, G: int, E: int, D: int, dtype) -> int:
    """Bytes of one voxel page (G + E entries in every (layer, head), with their table row)."""
    item = jnp.dtype(dtype).itemsize
    entries = L * H * ((G + E) * 2 * D * item + G * 3 * 4 + E * 4 + (G + E))
    return entries + 4 * 4 + 3 * 4 + 4  # codes, slot_of, slot_code, last_used, slot_ijk, ...


def pages_for_budget(budget_bytes: int, L: int, H: int, G: int, E: int, D: int, dtype) -> int:
    """Voxel pages V that fit in `budget_bytes` (at least 1)."""
    return max(1, int(budget_bytes) // page_bytes(L, H, G, E, D, dtype))


def init_voxel_store(L: int, H: int, V: int, G: int, E: int, D: int, dtype=jnp.float16,
                     batch: int | None = None) -> VoxelStore:
    """An empty store: V voxel slots, each with G representatives and an E-token buffer per (L, H).

    G must be >= 2 (re-merging folds one representative into another one) and E >= 1.
    `batch=None` gives one stream without the B axis; an int gives a leading B axis on every leaf.
    """
    L = _check_pos_int("L", L)
    H = _check_pos_int("H", H)
    V = _check_pos_int("V", V)
    G = _check_pos_int("G", G, minimum=2)
    E = _check_pos_int("E", E)
    D = _check_pos_int("D", D)
    b = () if batch is None else (_check_pos_int("batch", batch),)
    dtype = jnp.dtype(dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        raise TypeError(f"dtype must be a floating dtype, got {dtype}")
    f32, i32 = jnp.float32, jnp.int32
    kv = kv_storage_dtype(dtype)
    return VoxelStore(
        codes=jnp.full(b + (V,), EMPTY_CODE, i32),
        slot_of=jnp.full(b + (V,), NO_VOXEL, i32),
        slot_code=jnp.full(b + (V,), NO_VOXEL, i32),
        slot_ijk=jnp.zeros(b + (V, 3), i32),
        last_used=jnp.zeros(b + (V,), i32),
        n_used=jnp.zeros(b, i32),
        g_k=jnp.zeros(b + (L, H, V, G, D), kv),
        g_v=jnp.zeros(b + (L, H, V, G, D), kv),
        g_z=jnp.zeros(b + (L, H, V, G), f32),
        g_n=jnp.zeros(b + (L, H, V, G), f32),
        g_score=jnp.zeros(b + (L, H, V, G), f32),
        g_valid=jnp.zeros(b + (L, H, V, G), jnp.bool_),
        e_k=jnp.zeros(b + (L, H, V, E, D), kv),
        e_v=jnp.zeros(b + (L, H, V, E, D), kv),
        e_score=jnp.zeros(b + (L, H, V, E), f32),
        e_valid=jnp.zeros(b + (L, H, V, E), jnp.bool_),
        n_g=jnp.zeros(b, i32),
        n_e=jnp.zeros(b, i32),
        dropped=jnp.zeros(b, i32),
        evicted=jnp.zeros(b, i32),
    )


def store_dims(store: VoxelStore) -> tuple[int, int, int, int, int, int]:
    """(L, H, V, G, E, D) of a store (batched or not), read from its shapes."""
    L, H, V, G, D = store.g_k.shape[-5:]
    E = store.e_k.shape[-2]
    return L, H, V, G, E, D


def check_store(store: VoxelStore) -> None:
    """Raises if `store` is not a consistent VoxelStore (with or without the leading B axis)."""
    if not isinstance(store, VoxelStore):
        raise TypeError(f"store must be a VoxelStore, got {type(store).__name__}")
    b = tuple(store.n_used.shape)
    if len(b) > 1 or len(store.g_k.shape) != 5 + len(b) or len(store.e_k.shape) != 5 + len(b):
        raise ValueError("store.g_k / store.e_k must be [(B,) L, H, V, G|E, D] and n_used [] or [B]")
    L, H, V, G, E, D = store_dims(store)
    want = {
        "codes": ((V,), "int"), "slot_of": ((V,), "int"), "slot_code": ((V,), "int"),
        "slot_ijk": ((V, 3), "int"), "last_used": ((V,), "int"), "g_k": ((L, H, V, G, D), "kv"),
        "g_v": ((L, H, V, G, D), "kv"), "g_z": ((L, H, V, G), "float"),
        "g_n": ((L, H, V, G), "float"), "g_score": ((L, H, V, G), "float"),
        "g_valid": ((L, H, V, G), "bool"), "e_k": ((L, H, V, E, D), "kv"),
        "e_v": ((L, H, V, E, D), "kv"), "e_score": ((L, H, V, E), "float"),
        "e_valid": ((L, H, V, E), "bool"),
        "n_g": ((), "int"), "n_e": ((), "int"), "dropped": ((), "int"), "evicted": ((), "int"),
    }
    for name, (shape, kind) in want.items():
        _check_array(f"store.{name}", getattr(store, name), b + shape, kind)
    if G < 2:
        raise ValueError(f"store G (representatives per voxel) must be >= 2, got {G}")


def _lookup_b(store: VoxelStore, code: jax.Array) -> jax.Array:
    """Batched store, code [B, ...] -> slots [B, ...] of those already in the table, -1 otherwise."""
    V = store.codes.shape[-1]
    q = jnp.where((code >= 0) & (code < CODE_LIMIT), code, EMPTY_CODE).astype(jnp.int32)
    flat = q.reshape(q.shape[0], -1)
    pos = jnp.clip(jax.vmap(jnp.searchsorted)(store.codes, flat), 0, V - 1)  # [B, M]
    found = (jnp.take_along_axis(store.codes, pos, axis=1) == flat) & (flat != EMPTY_CODE)
    slot = jnp.where(found, jnp.take_along_axis(store.slot_of, pos, axis=1), NO_VOXEL)
    return slot.reshape(q.shape)


def lookup_slots(store: VoxelStore, code: jax.Array) -> jax.Array:
    """[(B,) ...] int32 codes -> slots of those already in the table, -1 otherwise."""
    if _is_batched(store):
        return _lookup_b(store, code)
    return _lookup_b(_add_batch(store), code[None])[0]


def _evict_lru(store: VoxelStore, hit, deficit, n_cand: int) -> VoxelStore:
    """Evicts up to `deficit [B]` in-use voxels not in `hit [B, V]`, least recently used first
    (ties -> lowest slot): frees their slots, clears their entries, drops their codes."""
    B, V = store.codes.shape
    bi = jnp.arange(B, dtype=jnp.int32)[:, None]
    int_max = jnp.int32(np.iinfo(np.int32).max)
    lru_key = jnp.where((store.slot_code >= 0) & ~hit, store.last_used, int_max)  # [B, V]
    iota = jnp.broadcast_to(jnp.arange(V, dtype=jnp.int32), (B, V))
    key_sorted, order = jax.lax.sort((lru_key, iota), dimension=1, num_keys=2)  # V ints per stream
    rank = jnp.arange(n_cand, dtype=jnp.int32)[None, :]
    ev = (rank < deficit[:, None]) & (key_sorted[:, :n_cand] < int_max)  # [B, n_cand]
    ev_slot = jnp.where(ev, order[:, :n_cand], V)
    gone_g = jnp.sum(store.g_valid.at[bi, :, :, ev_slot].get(mode="fill", fill_value=False),
                     axis=(1, 2, 3, 4), dtype=jnp.int32)
    gone_e = jnp.sum(store.e_valid.at[bi, :, :, ev_slot].get(mode="fill", fill_value=False),
                     axis=(1, 2, 3, 4), dtype=jnp.int32)
    is_ev = jnp.zeros((B, V), jnp.bool_).at[bi, ev_slot].set(True, mode="drop")
    removed = jnp.take_along_axis(is_ev, jnp.clip(store.slot_of, 0, V - 1), axis=1) & (store.slot_of >= 0)
    n_ev = jnp.sum(ev, axis=1, dtype=jnp.int32)
    return store._replace(
        codes=jnp.where(removed, EMPTY_CODE, store.codes),
        slot_of=jnp.where(removed, NO_VOXEL, store.slot_of),
        slot_code=store.slot_code.at[bi, ev_slot].set(NO_VOXEL, mode="drop"),
        g_valid=store.g_valid.at[bi, :, :, ev_slot].set(False, mode="drop"),
        e_valid=store.e_valid.at[bi, :, :, ev_slot].set(False, mode="drop"),
        n_used=store.n_used - n_ev, n_g=store.n_g - gone_g, n_e=store.n_e - gone_e,
        evicted=store.evicted + n_ev,
    )


def _assign_slots_impl(store: VoxelStore, code, has_voxel, valid, now, evict: bool):
    TRACE_COUNTS["assign_slots"] += 1
    B, V = store.codes.shape
    N = code.shape[1]
    bi = jnp.arange(B, dtype=jnp.int32)[:, None]
    has = has_voxel & (code >= 0) & (code < CODE_LIMIT)  # [B, N]
    known = jnp.where(has, _lookup_b(store, code), NO_VOXEL)  # [B, N]
    is_new = has & (known < 0)

    # Sort the new tokens by (code, index): each run of equal codes is one new voxel, and its
    # first element is the token where that voxel first appears in this call.
    idx = jnp.broadcast_to(jnp.arange(N, dtype=jnp.int32), (B, N))
    key = jnp.where(is_new, code, EMPTY_CODE).astype(jnp.int32)
    s_code, s_idx = jax.lax.sort((key, idx), dimension=1, num_keys=2)  # [B, N]
    prev = jnp.concatenate([jnp.full((B, 1), EMPTY_CODE, jnp.int32), s_code[:, :-1]], axis=1)
    s_first = (s_code != EMPTY_CODE) & (s_code != prev)  # [B, N] run starts
    # Token n is the first appearance of a new voxel -> mark; rank new voxels by that token.
    first_mark = jnp.zeros((B, N), jnp.int32).at[bi, s_idx].set(s_first.astype(jnp.int32))
    rank_at_token = jnp.cumsum(first_mark, axis=1) - 1  # [B, N]
    # Each sorted position inherits the rank of its run's first token.
    run_start = jax.lax.cummax(jnp.where(s_first, idx, -1), axis=1)
    run_rank = jnp.take_along_axis(rank_at_token, jnp.take_along_axis(s_idx, jnp.maximum(run_start, 0), 1), 1)
    if evict:
        n_new = jnp.sum(s_first, axis=1, dtype=jnp.int32)
        hit = jnp.zeros((B, V), jnp.bool_).at[bi, jnp.where(known >= 0, known, V)].set(True, mode="drop")
        store = _evict_lru(store, hit, jnp.maximum(n_new - (V - store.n_used), 0), min(N, V))

    # New voxel of rank r takes the r-th lowest free slot.
    free = store.slot_code < 0  # [B, V]
    free_rank = jnp.cumsum(free, axis=1, dtype=jnp.int32) - 1
    free_ids = jnp.full((B, N), V, jnp.int32).at[bi, jnp.where(free & (free_rank < N), free_rank, N)].set(
        jnp.broadcast_to(jnp.arange(V, dtype=jnp.int32), (B, V)), mode="drop")
    accepted = (s_code != EMPTY_CODE) & (run_rank < (V - store.n_used)[:, None])  # [B, N] sorted order
    new_slot_sorted = jnp.where(accepted, jnp.take_along_axis(free_ids, jnp.clip(run_rank, 0, N - 1), 1),
                                NO_VOXEL)
    new_slot = jnp.full((B, N), NO_VOXEL, jnp.int32).at[bi, s_idx].set(new_slot_sorted)  # [B, N]
    slot = jnp.where(known >= 0, known, new_slot)  # [B, N]

    # Insert the accepted new codes, one entry per new voxel, and re-sort the table (V + N ints).
    ins = s_first & accepted  # [B, N] sorted order
    ins_dst = jnp.where(ins, new_slot_sorted, V)
    all_codes = jnp.concatenate([store.codes, jnp.where(ins, s_code, EMPTY_CODE)], axis=1)  # [B, V + N]
    all_slots = jnp.concatenate([store.slot_of, jnp.where(ins, new_slot_sorted, NO_VOXEL)], axis=1)
    all_codes, all_slots = jax.lax.sort((all_codes, all_slots), dimension=1, num_keys=1)
    n_new = jnp.sum(ins, axis=1, dtype=jnp.int32)
    refused = jnp.sum(is_new & (slot < 0), axis=1, dtype=jnp.int32)
    no_voxel = jnp.sum(valid & ~has, axis=1, dtype=jnp.int32)
    store = store._replace(
        codes=all_codes[:, :V],
        slot_of=all_slots[:, :V],
        slot_code=store.slot_code.at[bi, ins_dst].set(s_code, mode="drop"),
        slot_ijk=store.slot_ijk.at[bi, ins_dst].set(_decode(s_code), mode="drop"),
        last_used=store.last_used.at[bi, jnp.where(slot >= 0, slot, V)].set(
            jnp.broadcast_to(now[:, None], (B, N)), mode="drop"),
        n_used=store.n_used + n_new,
        dropped=store.dropped + refused + no_voxel,
    )
    return store, slot


_assign_slots_jit = jax.jit(_assign_slots_impl, static_argnames=("evict",))


class FullPolicy(enum.Enum):
    """What happens to a token whose voxel is new when every voxel slot is in use."""

    EVICT_LRU = "evict_lru"  # evict the least recently used voxels (observed or retrieved), reuse their slots
    DROP_NEW = "drop_new"    # ablation: drop the token (counted in `dropped`); slots are never freed


def assign_slots(
    store: VoxelStore, code: jax.Array, has_voxel: jax.Array, *, valid: jax.Array | None = None,
    now: jax.Array | None = None, when_full: FullPolicy = FullPolicy.DROP_NEW,
) -> tuple[VoxelStore, jax.Array]:
    """Looks up / inserts the voxels of N tokens (per stream).

    Args:
      store: the VoxelStore (with or without the B axis; the arrays below follow it).
      code: [(B,) N] int32 Morton codes (from `voxelize`).
      has_voxel: [(B,) N] bool; entries without a voxel (or with a code outside [0, 2**30)) get -1.
      valid: optional [(B,) N] bool; if given, valid tokens without a voxel are added to `dropped`.
      now: optional [(B,)] int32 time stamp (frame index) written to `last_used` of every slot the
        call touches (default 0).
      when_full: FullPolicy (static).

    Returns:
      (store, slot [(B,) N] int32). The same code always gets the same slot. New voxels take the
      lowest free slots in order of first appearance. When the table is full: EVICT_LRU first
      evicts the least recently used voxels this call does not touch (as many as needed, counted
      in `store.evicted`); DROP_NEW gives -1 to tokens of voxels not in the table and adds them
      to `store.dropped`. Call once per token (it counts).
    """
    check_store(store)
    batched = _is_batched(store)
    bshape = tuple(store.n_used.shape)
    _check_array("code", code, bshape + (None,), "int")
    N = code.shape[-1]
    _check_array("has_voxel", has_voxel, bshape + (N,), "bool")
    if valid is None:
        valid = jnp.zeros(bshape + (N,), jnp.bool_)
    else:
        _check_array("valid", valid, bshape + (N,), "bool")
    now = jnp.zeros(bshape, jnp.int32) if now is None else jnp.broadcast_to(jnp.asarray(now, jnp.int32), bshape)
    if not isinstance(when_full, FullPolicy):
        raise TypeError(f"when_full must be a FullPolicy, got {when_full!r}")
    evict = when_full is FullPolicy.EVICT_LRU
    if batched:
        return _assign_slots_jit(store, code.astype(jnp.int32), has_voxel, valid, now, evict=evict)
    out, slot = _assign_slots_jit(_add_batch(store), code.astype(jnp.int32)[None], has_voxel[None], valid[None],
                                  now[None], evict=evict)
    return _drop_batch(out), slot[0]


def touch(store: VoxelStore, slot: jax.Array, ok: jax.Array, now: jax.Array) -> VoxelStore:
    """Batched store: `last_used[b, slot[b, i]] = now[b]` where ok (slot [B, M], ok [B, M], now [B])."""
    B, V = store.codes.shape
    bi = jnp.arange(B, dtype=jnp.int32)[:, None]
    dst = jnp.where(ok & (slot >= 0) & (slot < V), slot, V)
    return store._replace(last_used=store.last_used.at[bi, dst].set(
        jnp.broadcast_to(now[:, None], dst.shape), mode="drop"))


# ----------------------------------------------------------------------------------------------
# Online token merging (Algorithm 1)
# ----------------------------------------------------------------------------------------------


def _first_argmax(x: jax.Array) -> jax.Array:
    """[..., K] -> [...] int32 index of the first maximum (0 if all are -inf)."""
    iota = jax.lax.broadcasted_iota(jnp.int32, x.shape, x.ndim - 1)
    best = jnp.max(x, axis=-1, keepdims=True)
    return jnp.min(jnp.where(x == best, iota, x.shape[-1]), axis=-1) % x.shape[-1]


def _weight(cos: jax.Array, weighting: MergeWeighting) -> jax.Array:
    if weighting is MergeWeighting.UNIFORM:
        return jnp.ones_like(cos)
    return jnp.exp(cos)


def _norm(x: jax.Array) -> jax.Array:
    """[..., D] -> [...] L2 norm clamped to COS_EPS (the norms of every cosine of Algorithm 1)."""
    return jnp.maximum(jnp.sqrt(jnp.sum(x * x, axis=-1)), COS_EPS)


def _cos(dot: jax.Array, na: jax.Array, nb: jax.Array) -> jax.Array:
    """Cosine from a dot product and clamped norms (`_norm`), clipped to [-1, 1]."""
    return jnp.clip(dot / (na * nb), -1.0, 1.0)


def _dots(x: jax.Array, y: jax.Array) -> jax.Array:
    """x [..., K, D], y [..., D] -> [..., K] dot products."""
    return jnp.sum(x * y[..., None, :], axis=-1)


def _pick(x: jax.Array, onehot: jax.Array) -> jax.Array:
    """x [..., K, *rest], onehot [..., K] bool (at most one True) -> x at the True position (0 if none).
    Exact: the other K - 1 terms are exact zeros."""
    mask = onehot.reshape(onehot.shape + (1,) * (x.ndim - onehot.ndim))
    return jnp.sum(jnp.where(mask, x, jnp.zeros((), x.dtype)), axis=onehot.ndim - 1)


def _mix(za: jax.Array, a: jax.Array, wb: jax.Array, b: jax.Array) -> jax.Array:
    """(za a + wb b) / (za + wb) with za, wb [...] and a, b [..., D] (the merge of Algorithm 1)."""
    return (za[..., None] * a + wb[..., None] * b) / (za + wb)[..., None]


def _wsum(w: jax.Array, x: jax.Array) -> jax.Array:
    """w [A, K], x [A, K, D] -> [A, D]: sum_k w x, as a batched matrix product (float32 accumulation)."""
    return jnp.einsum("ak,akd->ad", w, x, precision=jax.lax.Precision.HIGHEST)


def _bdots(x: jax.Array, y: jax.Array) -> jax.Array:
    """x [A, K, D], y [A, D] -> [A, K] dot products, as a batched matrix product."""
    return jnp.einsum("akd,ad->ak", x, y, precision=jax.lax.Precision.HIGHEST)


def _aggregate(Ek, Ev, Es, Gk, Gv, Gz, Gn, Gs, Gnrm, Gval, weighting: MergeWeighting):
    """Steps 3)-5) of Algorithm 1 for groups whose buffer is full ("..." = [A] groups, every one aggregating):
    aggregate the buffer around its pivot, re-merge if G is full, insert the aggregate. Returns the new
    (Gk, Gv, Gz, Gn, Gs, Gnrm, Gval)."""
    G, E = Gval.shape[-1], Es.shape[-1]
    neg_inf = jnp.float32(-jnp.inf)
    iota_g = jax.lax.broadcasted_iota(jnp.int32, Gval.shape, Gval.ndim - 1)
    iota_e = jax.lax.broadcasted_iota(jnp.int32, Es.shape, Es.ndim - 1)
    # 3) the buffer (all E entries valid here) around its highest-scored pivot (first on ties)
    oh_q = iota_e == _first_argmax(Es)[..., None]
    f_q = oh_q.astype(jnp.float32)
    kq = _wsum(f_q, Ek)
    Enrm = _norm(Ek)
    om = _weight(_cos(_bdots(Ek, kq), Enrm, _pick(Enrm, oh_q)[..., None]), weighting)  # [..., E]
    z_new = jnp.sum(om, axis=-1)
    k_new = _wsum(om, Ek) / z_new[..., None]
    v_new = _wsum(om, Ev) / z_new[..., None]
    s_new = _pick(Es, oh_q)
    # 4) full G: fold the lowest-Z representative l into its most similar other one p2
    remerge = jnp.all(Gval, axis=-1)
    oh_l = iota_g == _first_argmax(jnp.where(Gval, -Gz, neg_inf))[..., None]
    f_l = oh_l.astype(jnp.float32)
    kl, zl = _wsum(f_l, Gk), _pick(Gz, oh_l)
    cos_l = jnp.where(Gval & ~oh_l, _cos(_bdots(Gk, kl), Gnrm, _pick(Gnrm, oh_l)[..., None]), neg_inf)
    cos_2 = jnp.max(cos_l, axis=-1)
    oh_2 = iota_g == jnp.min(jnp.where(cos_l == cos_2[..., None], iota_g, G), axis=-1)[..., None]
    f_2 = oh_2.astype(jnp.float32)
    w_hat = zl if weighting is MergeWeighting.UNIFORM else zl * jnp.exp(cos_2 - 1.0)
    z2 = _pick(Gz, oh_2)
    rk = _mix(z2, _wsum(f_2, Gk), w_hat, kl)
    rv = _mix(z2, _wsum(f_2, Gv), w_hat, _wsum(f_l, Gv))
    at_2 = oh_2 & remerge[..., None]
    Gval = Gval & ~(oh_l & remerge[..., None])  # pop l
    # 5) the aggregate goes into the lowest free slot
    at_new = iota_g == _first_argmax((~Gval).astype(jnp.int32))[..., None]
    up_k = jnp.where(at_2[..., None], rk[..., None, :], k_new[..., None, :])
    up_v = jnp.where(at_2[..., None], rv[..., None, :], v_new[..., None, :])
    at_up = at_2 | at_new
    Gk = jnp.where(at_up[..., None], up_k, Gk)
    Gv = jnp.where(at_up[..., None], up_v, Gv)
    Gz = jnp.where(at_2, (z2 + w_hat)[..., None], jnp.where(at_new, z_new[..., None], Gz))
    Gn = jnp.where(at_2, Gn + _pick(Gn, oh_l)[..., None], jnp.where(at_new, jnp.float32(E), Gn))
    Gs = jnp.where(at_2, jnp.maximum(Gs, _pick(Gs, oh_l)[..., None]), jnp.where(at_new, s_new[..., None], Gs))
    Gnrm = jnp.where(at_2, _norm(rk)[..., None], jnp.where(at_new, _norm(k_new)[..., None], Gnrm))
    return Gk, Gv, Gz, Gn, Gs, Gnrm, Gval | at_new


def _merge_step(st: dict, e_kv, e_row, km, vm, kn, sm, active, lam, weighting: MergeWeighting, value_dtype,
                agg_parts: int = 8):
    """Algorithm 1 for ONE incoming token per voxel group, vectorized over groups ("..." = the block's [S, R]).

    st: the gathered block state, float32 / bool / int32: g_k, g_v [..., G, D], g_z, g_n, g_score, g_nrm
    (clamped key norms), g_valid [..., G]; e_score [..., E], e_len [...] (the buffer is a prefix of that
    length). e_kv: the store's buffer keys / values (e_k, e_v) [R*V, E, D] in its storage dtype, and e_row
    [...] each group's row in them: the buffer's D-wide entries are never gathered into the block state but
    written in place (an appended token) and read only by the aggregation. km, vm [..., D] the incoming token,
    kn [...] its clamped key norm, sm [...] its score, active [...] bool (a token is there).
    Returns (st, e_kv).

    The work per group and step follows what the step does, not the G + E entries a group holds: the
    D-wide entries are read and written one row at a time (a gather of the best representative, scatters of
    the merged representative and of the appended buffer entry); only the cosines read all G keys. The
    aggregation (steps 3-5, D-wide over E and G) runs only for the groups whose buffer fills on this step:
    they are listed and processed ceil(groups / agg_parts) at a time (as many passes as needed: the cost follows
    the groups that aggregate), each pass gathering their buffer and state, aggregating, and scattering the
    state back. An appended entry is stored rounded to the store's dtype at once; it is a token of that dtype
    already (`kv_value_dtype`), so nothing is lost.
    """
    Gk, Gv, Gz, Gn, Gs, Gnrm, Gval = (st[x] for x in ("g_k", "g_v", "g_z", "g_n", "g_score", "g_nrm", "g_valid"))
    Es, e_len = st["e_score"], st["e_len"]
    Ek_all, Ev_all = e_kv  # [R*V, E, D] the store's buffers (storage dtype), written in place
    G, E = Gval.shape[-1], Es.shape[-1]
    grp = Gval.shape[:-1]  # [R, S]
    Q = math.prod(grp)
    RV = Ek_all.shape[0]
    neg_inf = jnp.float32(-jnp.inf)
    iota_g = jax.lax.broadcasted_iota(jnp.int32, Gval.shape, Gval.ndim - 1)
    iota_e = jax.lax.broadcasted_iota(jnp.int32, Es.shape, Es.ndim - 1)
    qi = jnp.arange(Q, dtype=jnp.int32)
    flat = lambda x: x.reshape((Q,) + x.shape[len(grp):])  # noqa: E731  [R, S, ...] -> [Q, ...]

    # 1) One-to-one merge into the most similar representative (cos >= lam; first max on ties).
    cos_g = jnp.where(Gval, _cos(_dots(Gk, km), Gnrm, kn[..., None]), neg_inf)  # [..., G]
    cos_p = jnp.max(cos_g, axis=-1)
    p = jnp.min(jnp.where(cos_g == cos_p[..., None], iota_g, G), axis=-1) % G  # [...]
    oh_p = iota_g == p[..., None]
    do_merge = active & (cos_p >= lam)  # cos_p = -inf when G is empty
    at_p = oh_p & do_merge[..., None]
    w = _weight(cos_p, weighting)
    zp = _pick(Gz, oh_p)
    fp = flat(p)
    mk = _mix(zp, flat(Gk)[qi, fp].reshape(km.shape), w, km)
    mv = _mix(zp, flat(Gv)[qi, fp].reshape(vm.shape), w, vm)
    dst_p = jnp.where(flat(do_merge), fp, G)  # out of range: no write
    Gk = flat(Gk).at[qi, dst_p].set(flat(mk), mode="drop").reshape(Gk.shape)
    Gv = flat(Gv).at[qi, dst_p].set(flat(mv), mode="drop").reshape(Gv.shape)
    Gz = jnp.where(at_p, (zp + w)[..., None], Gz)
    Gn = jnp.where(at_p, Gn + 1.0, Gn)
    Gs = jnp.where(at_p, jnp.maximum(Gs, sm[..., None]), Gs)
    Gnrm = jnp.where(at_p, _norm(mk)[..., None], Gnrm)

    # 2) Otherwise append to the buffer at position e_len.
    append = active & ~do_merge
    at_e = (iota_e == e_len[..., None]) & append[..., None]  # [..., E]
    dst_row = jnp.where(flat(append), flat(e_row), RV)  # out of range: no write
    Ek_all = Ek_all.at[dst_row, flat(e_len)].set(encode_kv(flat(km), value_dtype, Ek_all.dtype), mode="drop")
    Ev_all = Ev_all.at[dst_row, flat(e_len)].set(encode_kv(flat(vm), value_dtype, Ev_all.dtype), mode="drop")
    Es = jnp.where(at_e, sm[..., None], Es)
    do_agg = append & (e_len + 1 == E)
    e_len = jnp.where(do_agg, 0, e_len + append.astype(jnp.int32))

    # 3)-5) for the groups whose buffer is full, A at a time
    A = -(-Q // agg_parts)
    n_agg = jnp.sum(do_agg, dtype=jnp.int32)
    todo = jnp.nonzero(flat(do_agg), size=Q, fill_value=Q)[0].astype(jnp.int32)  # aggregating groups first
    todo = jnp.concatenate([todo, jnp.full((A,), Q, jnp.int32)])
    Es_flat, e_row_flat = flat(Es), flat(e_row)

    def agg_pass(carry):
        i, g = carry
        idx = jax.lax.dynamic_slice_in_dim(todo, i * A, A)  # [A], Q = padding
        src = jnp.minimum(idx, Q - 1)
        rows = e_row_flat[src]
        Ek, Ev = (decode_kv(x[rows], value_dtype).astype(jnp.float32) for x in (Ek_all, Ev_all))
        out = _aggregate(Ek, Ev, Es_flat[src], *(x[src] for x in g), weighting=weighting)
        return i + 1, tuple(x.at[idx].set(y, mode="drop") for x, y in zip(g, out))

    g_flat = tuple(flat(x) for x in (Gk, Gv, Gz, Gn, Gs, Gnrm, Gval))
    _, g_flat = jax.lax.while_loop(lambda c: c[0] * A < n_agg, agg_pass, (jnp.zeros((), jnp.int32), g_flat))
    Gk, Gv, Gz, Gn, Gs, Gnrm, Gval = (x.reshape(grp + x.shape[1:]) for x in g_flat)
    return dict(g_k=Gk, g_v=Gv, g_z=Gz, g_n=Gn, g_score=Gs, g_nrm=Gnrm, g_valid=Gval,
                e_score=Es, e_len=e_len), (Ek_all, Ev_all)


_MERGE_FIELDS = _ENTRY_FIELDS
_FLOAT_FIELDS = ("g_k", "g_v", "e_k", "e_v")
_BUFFER_KV = ("e_k", "e_v")  # written in place by the rank loop, never gathered into a block's state


def _group_tokens(slot: jax.Array, V: int, n_groups: int):
    """Groups the tokens of each row by voxel slot, largest groups first.

    slot [R, N] int32 (outside [0, V) = ignored) ->
      s_idx [R, N] token indices sorted by (slot, index),
      g_start [R, Ng] offset of each group in s_idx, g_count [R, Ng] tokens in it (0 for unused
      groups), g_slot [R, Ng] its voxel slot (V for unused groups); groups by count descending.
    """
    R, N = slot.shape
    key = jnp.where((slot >= 0) & (slot < V), slot, V).astype(jnp.int32)
    iota = jnp.broadcast_to(jnp.arange(N, dtype=jnp.int32), (R, N))
    s_slot, s_idx = _sort_pairs(key, V, iota, N)  # [R, N] by (slot, index)
    in_voxel = s_slot < V
    prev = jnp.concatenate([jnp.full((R, 1), -1, jnp.int32), s_slot[:, :-1]], axis=1)
    is_start = in_voxel & (s_slot != prev)
    gid = jnp.cumsum(is_start.astype(jnp.int32), axis=1) - 1  # [R, N]
    ri = jnp.arange(R, dtype=jnp.int32)[:, None]
    start_dst = jnp.where(is_start, gid, n_groups)
    g_start = jnp.zeros((R, n_groups), jnp.int32).at[ri, start_dst].set(iota, mode="drop")
    g_slot = jnp.full((R, n_groups), V, jnp.int32).at[ri, start_dst].set(s_slot, mode="drop")
    g_count = jnp.zeros((R, n_groups), jnp.int32).at[ri, jnp.where(in_voxel, gid, n_groups)].add(1, mode="drop")
    # largest first; equal counts in group order (i.e. by slot)
    gi = jnp.broadcast_to(jnp.arange(n_groups, dtype=jnp.int32), (R, n_groups))
    missing, order = _sort_pairs(N - g_count, N, gi, n_groups)
    g_start, g_slot = (jnp.take_along_axis(x, order, axis=1) for x in (g_start, g_slot))
    return s_idx, g_start, N - missing, g_slot


def _sort_pairs(major: jax.Array, major_max: int, minor: jax.Array, n_minor: int) -> tuple[jax.Array, jax.Array]:
    """Sorts int32 [R, M] pairs along axis 1 by (major, minor); 0 <= major <= major_max and 0 <= minor < n_minor
    (static bounds). When major_max * n_minor + n_minor fits in int32, as ONE packed key: XLA's CPU sort of one
    int32 operand is ~6x faster than of two operands with two keys (bench/RESULTS.md, session 7)."""
    if (major_max + 1) * n_minor <= np.iinfo(np.int32).max:
        packed = jax.lax.sort(major * n_minor + minor, dimension=1)
        return packed // n_minor, packed % n_minor
    return jax.lax.sort((major, minor), dimension=1, num_keys=2)


def _geometric_blocks(n_groups: int, cap: int) -> list[tuple[int, int]]:
    """(offset, size) blocks of sizes 1, 3, 12, 48, ... (each 3x what came before it), while <= `cap`."""
    blocks, lo, size = [], 0, 1
    while lo < n_groups and size <= cap:
        blocks.append((lo, min(size, n_groups - lo)))
        lo += size
        size = 3 * lo
    return blocks


def _merge_tokens_impl(store: VoxelStore, slot, k, v, score, lam, weighting: MergeWeighting, group_block: int,
                       rows=None):
    TRACE_COUNTS["merge_tokens"] += 1
    L, H, V, G, E, D = store_dims(store)
    B, N = slot.shape[0], slot.shape[-1]
    R = B * L * H
    Ng = min(N, V)  # distinct voxels per row in one call
    s_idx, g_start, g_count, g_slot = _group_tokens(slot.reshape(R, N), V, Ng)
    row_base = jnp.arange(R, dtype=jnp.int32)[:, None] * V  # flat store rows: r*V + slot
    tok_base = jnp.arange(R, dtype=jnp.int32)[:, None] * N  # flat token rows: r*N + position
    # Rank r of the group starting at `start` is sorted position start + r, i.e. flat token row order[...]: the
    # loop reads its tokens' rows straight from k / v (no sorted copy of the tokens).
    order = (tok_base + s_idx).reshape(R * N)
    if rows is None:  # k, v [B, L, H, N, D]
        kf, vf = k.reshape(R * N, D), v.reshape(R * N, D)
    else:  # k, v are tables [T, D] and rows [R, N] the table row of each token
        kf, vf = k, v
        order_rows = rows.reshape(R * N)[order]
    s32 = score.astype(jnp.float32).reshape(R * N)[order]
    lam = jnp.asarray(lam, jnp.float32)
    value_dtype = kv_value_dtype(store.g_k.dtype, k.dtype)  # what the K/V entries are rounded to
    fields = {name: getattr(store, name).reshape((R * V,) + getattr(store, name).shape[4:])
              for name in _MERGE_FIELDS}  # [R*V, G|E, (D)]

    def load(name, x):  # gathered rows of a store field -> the loop's state (K/V in float32)
        return decode_kv(x, value_dtype).astype(jnp.float32) if name in _FLOAT_FIELDS else x

    def store_as(name, x, like):  # the loop's state -> the store field's dtype
        return encode_kv(x, value_dtype, like.dtype) if name in _FLOAT_FIELDS else x.astype(like.dtype)

    def per_stream(x):  # [S, R, G|E] bool -> [B] int32
        return jnp.sum(x.reshape(x.shape[0], B, -1), axis=(0, 2), dtype=jnp.int32)

    def run_block(fields, n_g, n_e, start, count, slot_b):
        """Gathers the groups' state once, runs the rank loop on it, scatters it back once."""
        # [S, R] layout: position s of every row side by side. Rows share most evicted tokens (one voxel per
        # token for all layers and heads), and the heads of a cache slot are adjacent in memory, so the rank
        # loop's token gathers hit few pages.
        start, count, slot_b = start.T, count.T, slot_b.T
        row = row_base.T + jnp.minimum(slot_b, V - 1)  # [S, R]; unused groups read slot V-1, unchanged
        state = {name: load(name, x[row]) for name, x in fields.items() if name not in _BUFFER_KV}
        n_g = n_g - per_stream(state["g_valid"])
        n_e = n_e - per_stream(state["e_valid"])
        e_valid = state.pop("e_valid")
        state.update(g_nrm=_norm(state["g_k"]), e_len=jnp.sum(e_valid, axis=-1, dtype=jnp.int32))  # a prefix

        def body(carry):
            r, st, e_kv = carry
            active = r < count  # [S, R]
            tok = tok_base.T + jnp.minimum(start + r, N - 1)  # [S, R] flat sorted positions
            src = (order if rows is None else order_rows)[tok]  # [S, R] flat token rows
            km = kf[src].astype(jnp.float32)
            st, e_kv = _merge_step(st, e_kv, row, km, vf[src].astype(jnp.float32), _norm(km), s32[tok], active,
                                   lam, weighting, value_dtype)
            return r + 1, st, e_kv

        max_count = jnp.max(count)
        e_kv = (fields["e_k"], fields["e_v"])
        _, state, e_kv = jax.lax.while_loop(lambda c: c[0] < max_count, body,
                                            (jnp.zeros((), jnp.int32), state, e_kv))
        fields = dict(fields, e_k=e_kv[0], e_v=e_kv[1])
        state["e_valid"] = jax.lax.broadcasted_iota(jnp.int32, e_valid.shape, 2) < state["e_len"][..., None]
        dst = jnp.where(count > 0, row, R * V)  # unused groups are dropped
        fields = {name: x if name in _BUFFER_KV else x.at[dst].set(store_as(name, state[name], x), mode="drop")
                  for name, x in fields.items()}
        return fields, n_g + per_stream(state["g_valid"]), n_e + per_stream(state["e_valid"])

    # Groups are sorted by size (largest first) and a block's trip count is its first group's size, so with
    # each block 3x the groups before it, a block costs at most 4x the tokens of the groups before it: the
    # whole merge costs at most ~5x the tokens merged, whatever their spread over voxels. Past `group_block`,
    # equal blocks in a while_loop.
    n_g, n_e = store.n_g, store.n_e
    blocks = _geometric_blocks(Ng, group_block)
    for lo, size in blocks:
        fields, n_g, n_e = run_block(fields, n_g, n_e, *(x[:, lo:lo + size] for x in (g_start, g_count, g_slot)))
    lo = sum(s for _, s in blocks)
    if lo < Ng:
        Bg = group_block
        n_rest = -(-(Ng - lo) // Bg)
        pad = lo + n_rest * Bg - Ng
        padded = [jnp.pad(x, ((0, 0), (0, pad)), constant_values=c)
                  for x, c in ((g_start, 0), (g_count, 0), (g_slot, V))]
        used_blocks = -(-(jnp.max(jnp.sum(g_count > 0, axis=1)) - lo) // Bg)

        def outer(carry):
            i, fields, n_g, n_e = carry
            part = (jax.lax.dynamic_slice_in_dim(x, lo + i * Bg, Bg, axis=1) for x in padded)
            return (i + 1,) + run_block(fields, n_g, n_e, *part)

        _, fields, n_g, n_e = jax.lax.while_loop(lambda c: c[0] < used_blocks, outer,
                                                 (jnp.zeros((), jnp.int32), fields, n_g, n_e))
    return store._replace(n_g=n_g, n_e=n_e, **{
        name: x.reshape(getattr(store, name).shape) for name, x in fields.items()})


_merge_tokens_jit = jax.jit(_merge_tokens_impl, static_argnames=("weighting", "group_block"))


def merge_tokens(
    store: VoxelStore,
    slot: jax.Array,
    k: jax.Array,
    v: jax.Array,
    score: jax.Array,
    *,
    lam=0.8,
    weighting: MergeWeighting = MergeWeighting.COSINE_EXP,
    group_block: int = 64,
) -> VoxelStore:
    """Merges evicted tokens into their voxels (Algorithm 1 of the paper, Supplementary B).

    Per (stream, layer, head, voxel), the tokens of this call are processed in index order
    n = 0..N-1 (voxels are independent). For a token m with key k_m:
      * if G is nonempty: p = argmax cos_k(m, G) (ties -> lower index); if cos >= lam, merge
        G_p <- (Z_p G_p + w m) / (Z_p + w) for k and v, Z_p += w, n_p += 1, w = exp(cos),
        score_p = max(score_p, score_m); otherwise append m to E. If G is empty, append to E.
      * if |E| reaches E: pivot q = argmax score in E (ties -> lowest index),
        omega_i = exp(cos_k(m_i, m_q)), new = sum(omega m) / sum(omega) for k and v,
        Z = sum(omega), n = E, score = score_q; clear E. If |G| == G first re-merge: l = argmin Z
        (ties -> lowest index), p = argmax over G minus l of cos_k(l, p),
        w_hat = e^-1 Z_l exp(cos), G_p <- (Z_p G_p + w_hat G_l) / (Z_p + w_hat), Z_p += w_hat,
        n_p += n_l, score_p = max(score_p, score_l), pop l. The new representative goes into the
        lowest free slot of G.
    `MergeWeighting.UNIFORM` sets w and omega to 1 and w_hat to Z_l (every token weighs 1). Cosines use norms clamped to 1e-6 and
    are clipped to [-1, 1] (so lam = -1 merges everything); arithmetic is float32 and results are
    rounded to the cache dtype when stored.

    Args:
      store: the VoxelStore (with or without the B axis; the arrays below follow it).
      slot: [(B,) L, H, N] int32 voxel slot of each token; -1 (or anything outside [0, V)) = ignored,
        not counted (see the module doc for `dropped`).
      k, v: [(B,) L, H, N, D] the tokens' keys and values.
      score: [(B,) L, H, N] float importance scores (used for the aggregation pivot).
      lam: similarity threshold (traced: changing it does not recompile).
      weighting: MergeWeighting.
      group_block: static; the largest block of voxel groups processed together (bounds the
        working set to about B*L*H*group_block*G*D*2 float32; the result does not depend on it).

    Implementation: the batch is folded into the row axis (R = B*L*H rows). Tokens are sorted by
    (slot, index) per row (one packed int32 key where it fits, `_sort_pairs`) and grouped by voxel;
    groups are ordered by size (largest first; ties by slot) and cut into blocks of sizes 1, 3, 12,
    48, ... up to `group_block`, then equal blocks. For each block the groups' state is gathered ONCE
    (laid out [S, R], so that the rows' tokens at one position, mostly the same cache slot in every
    layer and head, are read side by side), a `lax.while_loop` over the within-voxel rank r (trip
    count = the block's largest group) processes the r-th token of every group of the block on that
    small gathered block, and the state is scattered back ONCE (distinct voxels, so no write
    conflicts). The buffer's keys and values are the exception: they are never gathered; the loop
    writes an appended token into the store in place and the aggregation reads the buffer from there.
    The sum over blocks of size x trip count is at most about 5x the number of tokens merged, so one
    voxel receiving every token costs about what spreading them does.
    The loop body (`_merge_step`) does per group what the step needs, not what the group holds: each
    step reads its tokens' rows straight from k / v (through the sort order; no sorted copy), its key
    norm once, carries the representatives' norms, reads all G keys only for the cosines, gathers the
    chosen representative and scatters ONE D-row (the merged representative or the appended buffer
    entry); the aggregation / re-merge / insertion (D-wide over E and G, its weighted sums as batched
    matrix products) runs only for the groups whose buffer fills on that step, listed and processed in
    passes of 1/8 of the block (as many as needed).
    The processing order is the one above
    (unchanged), so the result is Algorithm 1's, equal to the sequential reference.
    Not donated: jit the caller with the store donated.
    """
    check_store(store)
    L, H, V, G, E, D = store_dims(store)
    batched = _is_batched(store)
    bshape = tuple(store.n_used.shape)
    _check_array("slot", slot, bshape + (L, H, None), "int")
    N = slot.shape[-1]
    _check_array("k", k, bshape + (L, H, N, D), "float")
    _check_array("v", v, bshape + (L, H, N, D), "float")
    _check_array("score", score, bshape + (L, H, N), "float")
    if not isinstance(weighting, MergeWeighting):
        raise TypeError(f"weighting must be a MergeWeighting, got {weighting!r}")
    if isinstance(lam, (int, float, np.number)) and not math.isfinite(lam):
        raise ValueError(f"lam must be finite, got {lam}")
    group_block = _check_pos_int("group_block", group_block)
    if N == 0:
        return store
    args = (slot.astype(jnp.int32), k, v, score)
    if batched:
        return _merge_tokens_jit(store, *args, lam, weighting=weighting, group_block=group_block)
    out = _merge_tokens_jit(_add_batch(store), *(x[None] for x in args), lam, weighting=weighting,
                            group_block=group_block)
    return _drop_batch(out)


def merge_token_rows(store: VoxelStore, slot: jax.Array, k_table: jax.Array, v_table: jax.Array, rows: jax.Array,
                     score: jax.Array, *, lam=0.8, weighting: MergeWeighting = MergeWeighting.COSINE_EXP,
                     group_block: int = 64) -> VoxelStore:
    """`merge_tokens` on a batched store with the tokens' keys / values read from tables: token (b, l, h, n) is
    row rows[b, l, h, n] of k_table / v_table [T, D] (e.g. a KV cache's slots, so that the evicted tokens are
    never copied out of it). slot, rows, score [B, L, H, N]. Same result as `merge_tokens` with
    k = k_table[rows], v = v_table[rows]. For jitted callers (no host checks of the row values)."""
    check_store(store)
    if not _is_batched(store):
        raise ValueError("merge_token_rows takes a batched store (leading B axis)")
    L, H, V, G, E, D = store_dims(store)
    B = store.n_used.shape[0]
    _check_array("slot", slot, (B, L, H, None), "int")
    N = slot.shape[-1]
    _check_array("rows", rows, (B, L, H, N), "int")
    _check_array("score", score, (B, L, H, N), "float")
    _check_array("k_table", k_table, (None, D), "float")
    _check_array("v_table", v_table, (k_table.shape[0], D), "float")
    if not isinstance(weighting, MergeWeighting):
        raise TypeError(f"weighting must be a MergeWeighting, got {weighting!r}")
    if N == 0:
        return store
    return _merge_tokens_jit(store, slot.astype(jnp.int32), k_table, v_table, score, lam, weighting=weighting,
                             group_block=_check_pos_int("group_block", group_block), rows=rows.astype(jnp.int32))


# ----------------------------------------------------------------------------------------------
# Stats
# ----------------------------------------------------------------------------------------------


def active_voxels(store: VoxelStore) -> jax.Array:
    """[(B,)] int32: voxel slots in use."""
    return store.n_used


def store_occupancy(store: VoxelStore) -> tuple[jax.Array, jax.Array]:
    """(n_g, n_e) [(B,)] int32 recounted from the flags: valid representatives / buffered tokens.

    A whole-store reduction, for checks; the STAC step reads the running counters `store.n_g`,
    `store.n_e` instead (kept up to date by `merge_tokens` and eviction)."""
    axes = tuple(range(store.g_valid.ndim - 4, store.g_valid.ndim))
    return (jnp.sum(store.g_valid, axis=axes, dtype=jnp.int32), jnp.sum(store.e_valid, axis=axes, dtype=jnp.int32))


def voxel_store_bytes(store: VoxelStore) -> int:
    """Allocated bytes of every array of the store (static: from shapes and dtypes)."""
    return int(sum(math.prod(x.shape) * jnp.dtype(x.dtype).itemsize for x in store))
