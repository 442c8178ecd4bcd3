"""Frame-slot caches for the `full` and `window` policies (and the camera cache of every policy).

A cache of `slots` frame slots: `full` maps frame f to slot f; `window(n)` keeps frame 0 in slot 0 and frames
f ≥ 1 in the ring slot 1 + (f − 1) mod n, so frame 0 plus the last n frames stay cached. Attention order is
irrelevant (softmax is permutation invariant), so a ring needs no shifting. Every stream of the batch has its own
slots; frames marked invalid (padding of a partial chunk, a finished stream) write nothing.

The aggregator cache's keys and values are stored head-major, [L, B, H, C, D], by the `full` and `window`
policies (each head's keys contiguous: the blocked cache attention reads a key block of every head as one strided
copy, no per-block transpose; context_attention.py); `KVLayout.TOKEN_MAJOR` ([L, B, C, H, D], the model's own
[B, N, H, D] order) is what STAC's cache keeps. The bias is [L, B, H, C] in both.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from stac_jax.context_attention import KVLayout

NEG_INF = -jnp.inf


class KVSlots(NamedTuple):
    """Aggregator global-attention cache: per layer, `slots * P` token slots (layout: module docstring)."""

    k: jnp.ndarray  # [L, B, C, H, D] (HEAD_MAJOR: [L, B, H, C, D])  C = slots * P, keys after qk-norm and RoPE
    v: jnp.ndarray  # like k
    bias: jnp.ndarray  # [L, B, H, C]  0 = cached token, -inf = empty slot


class CameraSlots(NamedTuple):
    """Camera-trunk cache. I = iterations (per_iteration) or 1 (shared: `per_frame` entries per frame)."""

    k: jnp.ndarray  # [I, Lc, B, Cc, Hc, Dc]
    v: jnp.ndarray
    bias: jnp.ndarray  # [I, B, Cc]


def frame_slot(frame_idx, window: int | None):
    """Slot of frame index (int array). window=None means `full` (slot = frame index)."""
    if window is None:
        return frame_idx
    return jnp.where(frame_idx == 0, 0, 1 + (frame_idx - 1) % window)


def init_kv_slots(layers, batch, slots, tokens, heads, head_dim, dtype,
                  layout: KVLayout = KVLayout.TOKEN_MAJOR) -> KVSlots:
    c = slots * tokens
    if not isinstance(layout, KVLayout):
        raise TypeError(f"layout must be a KVLayout, got {layout!r}")
    hc = (heads, c) if layout is KVLayout.HEAD_MAJOR else (c, heads)
    shape = (layers, batch) + hc + (head_dim,)  # separate buffers: the step donates the cache
    return KVSlots(jnp.zeros(shape, dtype), jnp.zeros(shape, dtype), jnp.full((layers, batch, heads, c), NEG_INF, jnp.float32))


def init_camera_slots(iters, layers, batch, entries, heads, head_dim, dtype=jnp.float32) -> CameraSlots:
    shape = (iters, layers, batch, entries, heads, head_dim)
    return CameraSlots(jnp.zeros(shape, dtype), jnp.zeros(shape, dtype),
                       jnp.full((iters, batch, entries), NEG_INF, jnp.float32))


def per_stream(slots, valid, batch: int):
    """slots [T] or [B, T] int32 and valid [B, T] bool or None -> ([B, T] slots, [B, T] valid)."""
    slots = jnp.broadcast_to(slots, (batch,) + slots.shape[-1:])
    valid = jnp.ones(slots.shape, bool) if valid is None else jnp.broadcast_to(valid, slots.shape)
    return slots, valid


def _entry_index(slots, valid, per_slot: int, capacity: int):
    """[B, T] slots -> [B, T*per_slot] entry indices, slot-major; invalid frames -> `capacity` (dropped)."""
    idx = slots[..., None] * per_slot + jnp.arange(per_slot)  # [B, T, per_slot]
    idx = jnp.where(valid[..., None], idx, capacity)
    return idx.reshape(slots.shape[0], -1)


def write_frames(cache: KVSlots, k_new, v_new, slots, tokens: int, valid=None,
                 layout: KVLayout = KVLayout.TOKEN_MAJOR) -> KVSlots:
    """Write a chunk's tokens. k_new [L, B, T*P, H, D]; slots [B, T] (or [T]) int32, distinct per stream;
    valid [B, T] bool: invalid frames write nothing; `layout` is the cache's (init_kv_slots)."""
    b, c = cache.bias.shape[1], cache.bias.shape[-1]
    slots, valid = per_stream(slots, valid, b)
    idx = _entry_index(slots, valid, tokens, c)  # [B, T*P]
    rows = jnp.arange(b)[:, None]
    if layout is KVLayout.HEAD_MAJOR:  # x[:, rows, :, idx] indexes as [B, T*P, L, H, D]
        put = lambda x, new: x.at[:, rows, :, idx].set(  # noqa: E731
            jnp.moveaxis(new, (1, 2), (0, 1)).astype(x.dtype), mode="drop")
    elif layout is KVLayout.TOKEN_MAJOR:
        put = lambda x, new: x.at[:, rows, idx].set(new.astype(x.dtype), mode="drop")  # noqa: E731
    else:
        raise TypeError(f"layout must be a KVLayout, got {layout!r}")
    return KVSlots(put(cache.k, k_new), put(cache.v, v_new), cache.bias.at[:, rows, :, idx].set(0.0, mode="drop"))


def write_camera(cache: CameraSlots, k_new, v_new, slots, shared: bool, valid=None) -> CameraSlots:
    """k_new [It, Lc, B, T, Hc, Dc]; slots [B, T] (or [T]); valid [B, T] (invalid frames write nothing).
    per_iteration writes iteration i to cache i at the frame's slot; shared writes all It entries of a frame
    to cache 0 at slot * It + i."""
    b, cc = cache.k.shape[2], cache.k.shape[3]
    slots, valid = per_stream(slots, valid, b)
    rows = jnp.arange(b)[:, None]
    if not shared:
        idx = jnp.where(valid, slots, cc)  # [B, T]
        return CameraSlots(cache.k.at[:, :, rows, idx].set(k_new.astype(cache.k.dtype), mode="drop"),
                           cache.v.at[:, :, rows, idx].set(v_new.astype(cache.v.dtype), mode="drop"),
                           cache.bias.at[:, rows, idx].set(0.0, mode="drop"))
    it = k_new.shape[0]
    idx = _entry_index(slots, valid, it, cc)  # [B, T*It], frame-major

    def flat(x):  # [It, Lc, B, T, Hc, Dc] -> [Lc, B, T*It, Hc, Dc]
        x = jnp.moveaxis(x, 0, 3)
        return x.reshape(x.shape[:2] + (-1,) + x.shape[4:])

    k0 = cache.k[0].at[:, rows, idx].set(flat(k_new).astype(cache.k.dtype), mode="drop")
    v0 = cache.v[0].at[:, rows, idx].set(flat(v_new).astype(cache.v.dtype), mode="drop")
    b0 = cache.bias[0].at[rows, idx].set(0.0, mode="drop")
    return CameraSlots(k0[None], v0[None], b0[None])
