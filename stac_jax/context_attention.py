"""Attention of a chunk over its own keys plus a cache, with a cost that follows the cache's filled part.

`context_attention(q, own, ctx)` is what the model's cache layers call when no column sums are needed (the full
and window caches, the camera trunk):

  q          [B, T, H, D]   the chunk's queries
  own        (k, v [B, N, H, D], bias [B, H, N])       the chunk's own keys (bias 0, -inf = invalid frame)
  ctx        CacheView: k, v [B, C, H, D] (or [L, B, C, H, D] with `layer`), bias [B, H, C] (or [L, B, H, C]);
             with `layout=KVLayout.HEAD_MAJOR` the keys and values are [B, H, C, D] (or [L, B, H, C, D])
  returns    out [B, T, H, D] in q's dtype

Empty cache slots have bias -inf. Only the key blocks up to the last finite slot are attended (a dynamic trip
count, computed inside the step from the bias), so a full cache of capacity 300 frames that holds 5 costs what 5
frames cost, with one compiled step. Slots in the middle that are empty are masked by their bias as usual.

XLA path: an online softmax over `key_block`-sized blocks (float32 running max / sum / accumulator), starting
from the chunk's own keys, so no [C + N] concatenation of the cache is made and the score matrix of one block
stays in cache. The blocks are read with dynamic slices straight out of the layer-stacked cache array. In the
head-major layout (the `full` and `window` caches) a block [B, H, S, D] is one strided copy that the dots take as
it is; token-major blocks [B, S, H, D] are transposed per block (the STAC cache's layout, kept for its column-sum
code).
Pallas path: the kernel is given the filled length and its key loop stops there.
"""
from __future__ import annotations

import enum
from typing import NamedTuple

import jax.numpy as jnp
from jax import lax

from pallas_kernels.reference import matmul_precision

SCORE_BYTES = 8 * 2 ** 20  # one block's float32 score matrix [B, H, T, key_block] (CPU: bigger blocks, fewer loop trips)
MAX_KEY_BLOCK = 2048
MIN_KEY_BLOCK = 128


class KVLayout(enum.Enum):
    """Axis order of a cache's keys and values (the bias is [.., B, H, C] in both)."""

    TOKEN_MAJOR = "token_major"  # [L, B, C, H, D]: the model's own [B, N, H, D] order (STAC's cache)
    HEAD_MAJOR = "head_major"  # [L, B, H, C, D]: each head's keys contiguous (the full and window caches)


class CacheView(NamedTuple):
    """A cache as attention reads it: one layer's arrays, or the layer-stacked arrays plus a layer index."""

    k: jnp.ndarray  # [B, C, H, D] or [L, B, C, H, D]; HEAD_MAJOR: [B, H, C, D] or [L, B, H, C, D]
    v: jnp.ndarray  # like k
    bias: jnp.ndarray  # [B, H, C] or [L, B, H, C]: 0 plain, log n merged, -inf empty
    layer: jnp.ndarray | int | None = None  # index into L when the arrays are stacked
    layout: KVLayout = KVLayout.TOKEN_MAJOR

    def layer_arrays(self):
        """This layer's (k [B, C, H, D], v, bias [B, H, C]), token-major whatever the layout: a copy of the
        layer when the arrays are stacked (and a transpose when they are head-major)."""
        k, v, bias = (self.k, self.v, self.bias) if self.layer is None else (
            self.k[self.layer], self.v[self.layer], self.bias[self.layer])
        if self.layout is KVLayout.HEAD_MAJOR:
            k, v = jnp.swapaxes(k, 1, 2), jnp.swapaxes(v, 1, 2)
        return k, v, bias


def filled_length(bias) -> jnp.ndarray:
    """[] int32: 1 + the last slot with a finite bias in any row of bias [..., C] (0 when all are empty)."""
    c = bias.shape[-1]
    last = jnp.max(jnp.where(jnp.isfinite(bias), jnp.arange(c, dtype=jnp.int32), -1))
    return last + 1


def key_block_size(b: int, h: int, t: int, c: int) -> int:
    """Keys per block: the largest power of two whose score matrix [B, H, T, block] fits SCORE_BYTES, kept in
    [MIN_KEY_BLOCK, MAX_KEY_BLOCK] and <= C. Measured on the quiet 2-core CPU (bench/cache_attention_cpu.py):
    at the issue-13 sizes (H 4, T 197) 2048-key blocks take 0.65-0.75x the wall time of 512 (each loop trip is
    ~12 synchronised ops, so fewer, larger trips win); at the released chunk (H 16, T 4164) 128-2048 are equal."""
    fit = max(1, SCORE_BYTES // (4 * b * h * t))
    pow2 = 1 << (fit.bit_length() - 1)
    return int(max(1, min(c, MAX_KEY_BLOCK, max(MIN_KEY_BLOCK, pow2))))


def _stacked_slice(x, layer, start, size: int, axis: int):
    """x[layer] cut to [start, start + size) along `axis` of x: one dynamic slice, no copy of the whole layer."""
    starts = [jnp.zeros((), jnp.int32)] * x.ndim
    starts[0] = jnp.asarray(layer, jnp.int32)
    starts[axis] = jnp.asarray(start, jnp.int32)
    sizes = (1,) + tuple(x.shape[1:axis]) + (size,) + tuple(x.shape[axis + 1:])
    return lax.dynamic_slice(x, starts, sizes)[0]


def _view_block(ctx: CacheView, start, size: int):
    """This layer's keys, values [B, size, H, D] (HEAD_MAJOR: [B, H, size, D]) and bias [B, H, size] of slots
    [start, start + size)."""
    axis = 2 if ctx.layout is KVLayout.HEAD_MAJOR else 1  # the slot axis of one layer's k, v
    if ctx.layer is None:
        return (lax.dynamic_slice_in_dim(ctx.k, start, size, axis=axis),
                lax.dynamic_slice_in_dim(ctx.v, start, size, axis=axis),
                lax.dynamic_slice_in_dim(ctx.bias, start, size, axis=2))
    return (_stacked_slice(ctx.k, ctx.layer, start, size, axis + 1),
            _stacked_slice(ctx.v, ctx.layer, start, size, axis + 1),
            _stacked_slice(ctx.bias, ctx.layer, start, size, 3))


class _Softmax(NamedTuple):
    """Running state of the online softmax, per (B, H, T) query row."""

    m: jnp.ndarray  # [B, H, T] running max of the logits (-inf: none finite yet)
    l: jnp.ndarray  # [B, H, T] running sum of exp(logit - m)
    acc: jnp.ndarray  # [B, H, T, D] running sum of exp(logit - m) v, float32


def _absorb(state: _Softmax, q, k, v, bias, scale: float, precision, head_major: bool = False) -> _Softmax:
    """Fold one key block into the state. q [B, H, T, D]; k, v [B, S, H, D] ([B, H, S, D] when head_major);
    bias [B, H, S] float32."""
    kv = "bhsd" if head_major else "bshd"
    s = jnp.einsum(f"bhtd,{kv}->bhts", q, k, preferred_element_type=jnp.float32, precision=precision)
    s = s * scale + bias[:, :, None, :]  # scaled in float32, as the reference does
    m_new = jnp.maximum(state.m, jnp.max(s, axis=-1))
    m_safe = jnp.where(m_new == -jnp.inf, 0.0, m_new)  # rows with no finite logit yet
    alpha = jnp.exp(state.m - m_safe)  # 0 while the old max is -inf
    p = jnp.exp(s - m_safe[..., None])
    pv = jnp.einsum(f"bhts,{kv}->bhtd", p.astype(v.dtype), v, preferred_element_type=jnp.float32,
                    precision=precision)
    return _Softmax(m_new, alpha * state.l + jnp.sum(p, axis=-1), alpha[..., None] * state.acc + pv)


def xla_context_attention(q, own, ctx: CacheView, *, key_block: int | None = None):
    """XLA online-softmax attention over the chunk's keys and the filled blocks of the cache (module docstring)."""
    k_own, v_own, bias_own = own
    b, t, h, d = q.shape
    c = ctx.bias.shape[-1]
    if not isinstance(ctx.layout, KVLayout):
        raise TypeError(f"CacheView.layout must be a KVLayout, got {ctx.layout!r}")
    head_major = ctx.layout is KVLayout.HEAD_MAJOR
    if key_block is not None and (isinstance(key_block, bool) or not isinstance(key_block, int) or key_block < 1):
        raise ValueError(f"key_block must be a positive int or None, got {key_block!r}")
    bk = key_block_size(b, h, t, c) if key_block is None else int(min(key_block, c))
    precision = matmul_precision(q.dtype)
    qh = jnp.transpose(q, (0, 2, 1, 3))  # [B, H, T, D]
    scale = 1.0 / d ** 0.5
    init = _Softmax(jnp.full((b, h, t), -jnp.inf, jnp.float32), jnp.zeros((b, h, t), jnp.float32),
                    jnp.zeros((b, h, t, d), jnp.float32))
    state = _absorb(init, qh, k_own, v_own, bias_own.astype(jnp.float32), scale, precision)
    filled = filled_length(ctx.bias if ctx.layer is None else ctx.bias[ctx.layer])
    n_blocks = (filled + bk - 1) // bk

    def block(i, state):
        start = jnp.minimum(i * bk, c - bk)  # the last block is shifted back to stay inside the cache ...
        k, v, bias = _view_block(ctx, start, bk)
        fresh = start + jnp.arange(bk) >= i * bk  # ... and masks the slots the previous block already covered
        bias = jnp.where(fresh[None, None, :], bias.astype(jnp.float32), -jnp.inf)
        return _absorb(state, qh, k, v, bias, scale, precision, head_major)

    state = lax.fori_loop(0, n_blocks, block, state)
    out = state.acc / jnp.where(state.l == 0.0, 1.0, state.l)[..., None]  # all-masked rows: 0
    return jnp.transpose(out, (0, 2, 1, 3)).astype(q.dtype)
