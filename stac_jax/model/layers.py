"""Building blocks shared by the encoder, the aggregator and the camera head.

Param names mirror the torch modules (`qkv`, `proj`, `norm1`, `ls1/gamma`, `mlp/fc1`, ...) so the converter is
a plain renaming table.
"""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from stac_jax.attention import AttentionImpl, biased_attention, context_attention
from stac_jax.context_attention import CacheView

Dtype = Any
F32 = jnp.float32


def layer_norm(eps: float, name: str, affine: bool = True) -> nn.LayerNorm:
    """LayerNorm computed in float32 (as torch autocast does), epsilon always explicit."""
    return nn.LayerNorm(epsilon=eps, dtype=F32, param_dtype=F32, use_scale=affine, use_bias=affine, name=name)


def gelu(x):
    return jax.nn.gelu(x, approximate=False)  # torch nn.GELU() is the exact erf form


def block_index(s: int, causal_block: int) -> np.ndarray:
    """[S] int: the causal block (of `causal_block` frames) of each of S frames; S must be a multiple."""
    if isinstance(causal_block, bool) or not isinstance(causal_block, (int, np.integer)) or causal_block < 1 \
            or s % causal_block:
        raise ValueError(f"causal_block must be a positive divisor of the {s} frames, got {causal_block!r}")
    return np.arange(s) // int(causal_block)


class LayerScale(nn.Module):
    dim: int

    @nn.compact
    def __call__(self, x):
        gamma = self.param("gamma", nn.initializers.constant(0.01), (self.dim,), F32)
        return x * gamma  # f32 gamma promotes a bf16 branch back to the f32 residual stream


class Mlp(nn.Module):
    hidden: int
    out: int
    dtype: Dtype = F32

    @nn.compact
    def __call__(self, x):
        x = nn.Dense(self.hidden, dtype=self.dtype, param_dtype=F32, name="fc1")(x)
        x = gelu(x)
        return nn.Dense(self.out, dtype=self.dtype, param_dtype=F32, name="fc2")(x)


def rope_2d(x, pos, base: float):
    """2D rotary embedding, rotate-half convention: first half of D by y, second by x.

    x: [B, N, H, D]; pos: [N, 2] int (y, x), 0 = identity rotation for special tokens.
    """
    d = x.shape[-1] // 2
    inv_freq = 1.0 / (base ** (jnp.arange(0, d, 2, dtype=F32) / d))  # [d/2]

    def rotate(u, p):
        ang = p.astype(F32)[:, None] * inv_freq[None, :]  # [N, d/2]
        ang = jnp.concatenate([ang, ang], axis=-1).astype(u.dtype)
        cos, sin = jnp.cos(ang)[None, :, None, :], jnp.sin(ang)[None, :, None, :]
        u1, u2 = u[..., : d // 2], u[..., d // 2:]
        return u * cos + jnp.concatenate([-u2, u1], axis=-1) * sin

    return jnp.concatenate([rotate(x[..., :d], pos[:, 0]), rotate(x[..., d:], pos[:, 1])], axis=-1)


def plain_attention(q, k, v):
    """Unmasked softmax attention in float32. q [B, T, H, D], k/v [B, S, H, D] -> [B, T, H, D]."""
    scale = 1.0 / q.shape[-1] ** 0.5
    logits = jnp.einsum("bthd,bshd->bhts", q, k, preferred_element_type=F32) * scale
    p = jax.nn.softmax(logits, axis=-1)
    return jnp.einsum("bhts,bshd->bthd", p.astype(v.dtype), v, preferred_element_type=F32).astype(q.dtype)


class Attention(nn.Module):
    """Multi-head self-attention with optional qk-norm, 2D RoPE and an external key/value context.

    Without `context` it attends within x. With `context = (k_ctx [B, C, H, D], v_ctx, bias [B, H, C])` (or a
    `CacheView` of layer-stacked arrays and a layer index) the queries
    attend to the context and to x's own keys (bias 0), and the call also returns x's keys (post-norm, post-RoPE)
    and values for caching, and optionally the per-key column sums over [C + N]. `token_valid [B, N]` bool
    (context calls only) masks invalid tokens out as keys (bias -inf) and out of the column sums as queries.
    `own_mask [N, N]` bool (context calls, XLA_DENSE only): query i sees own key j only where it is True.
    """

    dim: int
    num_heads: int
    qk_norm: bool = False
    rope_base: float | None = None
    dtype: Dtype = F32
    impl: AttentionImpl = AttentionImpl.AUTO  # implementation of the context (cache) attention

    @nn.compact
    def __call__(self, x, pos=None, context=None, need_colsum: bool = False, token_valid=None, own_mask=None):
        b, n, _ = x.shape
        h, d = self.num_heads, self.dim // self.num_heads
        qkv = nn.Dense(3 * self.dim, dtype=self.dtype, param_dtype=F32, name="qkv")(x)
        qkv = qkv.reshape(b, n, 3, h, d)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # [B, N, H, D]
        if self.qk_norm:
            q = layer_norm(1e-5, "q_norm")(q).astype(self.dtype)
            k = layer_norm(1e-5, "k_norm")(k).astype(self.dtype)
        if self.rope_base is not None:
            q = rope_2d(q, pos, self.rope_base)
            k = rope_2d(k, pos, self.rope_base)
        colsum = None
        if context is None:
            o = plain_attention(q, k, v)
        else:
            own = jnp.zeros((b, h, n), F32) if token_valid is None else jnp.broadcast_to(
                jnp.where(token_valid, 0.0, -jnp.inf).astype(F32)[:, None, :], (b, h, n))  # [B, H, N]
            view = context if isinstance(context, CacheView) else CacheView(*context)
            if need_colsum and own_mask is not None:
                raise ValueError("own_mask is for the training forward; it has no column sums")
            if need_colsum:  # column sums over [C + N] in cache order (STAC's scores): one dense call
                k_ctx, v_ctx, bias_ctx = view.layer_arrays()
                keys = jnp.concatenate([k_ctx.astype(k.dtype), k], axis=1)  # [B, C + N, H, D]
                vals = jnp.concatenate([v_ctx.astype(v.dtype), v], axis=1)
                bias = jnp.concatenate([bias_ctx.astype(F32), own], axis=-1)
                o, _, colsum = biased_attention(q, keys, vals, bias, q_mask=token_valid, return_colsum=True,
                                                impl=self.impl)
            else:  # cost follows the cache's filled blocks, no concatenation (context_attention.py)
                o = context_attention(q, (k, v, own), view, impl=self.impl, own_mask=own_mask)
        o = nn.Dense(self.dim, dtype=self.dtype, param_dtype=F32, name="proj")(o.reshape(b, n, self.dim))
        return o, (k, v), colsum


class Block(nn.Module):
    """Pre-norm transformer block: x + ls1(attn(norm1 x)); x + ls2(mlp(norm2 x))."""

    dim: int
    num_heads: int
    mlp_ratio: float = 4.0
    norm_eps: float = 1e-5
    qk_norm: bool = False
    rope_base: float | None = None
    dtype: Dtype = F32
    impl: AttentionImpl = AttentionImpl.AUTO

    @nn.compact
    def __call__(self, x, pos=None, context=None, need_colsum: bool = False, token_valid=None, own_mask=None):
        y = layer_norm(self.norm_eps, "norm1")(x).astype(self.dtype)
        y, kv, colsum = Attention(self.dim, self.num_heads, self.qk_norm, self.rope_base, self.dtype, self.impl, name="attn")(
            y, pos, context, need_colsum, token_valid, own_mask)
        x = x + LayerScale(self.dim, name="ls1")(y)
        y = layer_norm(self.norm_eps, "norm2")(x).astype(self.dtype)
        y = Mlp(int(self.dim * self.mlp_ratio), self.dim, self.dtype, name="mlp")(y)
        x = x + LayerScale(self.dim, name="ls2")(y)
        return x, kv, colsum
