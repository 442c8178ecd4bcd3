"""One biased-attention entry point for the whole model.

`biased_attention(q, k, v, bias)` returns `(out, lse, colsum)`:

  q    [B, T, H, D]   queries (T = tokens of the current chunk)
  k, v [B, S, H, D]   keys / values attended (cache slots + current chunk)
  bias [B, H, S]      additive per-key logit bias: 0 plain, log n merged, -inf empty slot
                      (anything broadcastable to [B, H, S]; a rank-4 [B, H, T, S] is a dense bias)
  out  [B, T, H, D]   attention output, in q's dtype
  lse  [B, H, T]      natural-log log-sum-exp of the biased logits (float32)
  colsum [B, H, S]    sum over (unmasked) queries of the softmax probabilities (float32)

Edge cases: a query whose keys are all -inf gets out = 0, lse = -inf and adds 0 to colsum; a
query with q_mask = 0 keeps its normal out / lse and is only left out of colsum.

Implementations (`AttentionImpl`): the XLA path below (CPU, or on request) and the Pallas kernel
in `pallas_kernels/` (Triton-lowered; chosen automatically when JAX's default backend is a GPU).
"""
from __future__ import annotations

import enum
import functools

import jax
import jax.numpy as jnp
from jax import lax

from pallas_kernels import BlockSizes
from pallas_kernels import _backend
from pallas_kernels import biased_attention as pallas_biased_attention
from pallas_kernels.checks import check_inputs
from pallas_kernels.reference import attend_block
from stac_jax.context_attention import filled_length, xla_context_attention

DEFAULT_QUERY_CHUNK = 512


class AttentionImpl(enum.Enum):
    """Which implementation `biased_attention` runs."""

    AUTO = "auto"  # PALLAS on a GPU default backend, XLA otherwise
    XLA = "xla"  # plain jnp, chunked over queries (the cache attention: blocked, only the filled key blocks)
    XLA_DENSE = "xla_dense"  # plain jnp over every key, no dynamic loop: differentiable (training)
    PALLAS = "pallas"  # the Triton-lowered Pallas kernel, natively (GPU only)
    PALLAS_INTERPRET = "pallas_interpret"  # the same kernel in Pallas interpret mode (any backend)


def resolve_impl(impl: AttentionImpl) -> AttentionImpl:
    """Turn AUTO into a concrete implementation; reject PALLAS without a GPU."""
    if not isinstance(impl, AttentionImpl):
        raise TypeError(f"impl must be an AttentionImpl, got {impl!r}")
    on_gpu = _backend.gpu_available()
    if impl is AttentionImpl.AUTO:
        return AttentionImpl.PALLAS if on_gpu else AttentionImpl.XLA
    if impl is AttentionImpl.PALLAS and not on_gpu:
        raise ValueError(
            f"AttentionImpl.PALLAS needs a GPU default backend, found {jax.default_backend()!r}; "
            "use AttentionImpl.XLA or AttentionImpl.PALLAS_INTERPRET"
        )
    return impl


def xla_biased_attention(q, k, v, bias, *, scale=None, q_mask=None, return_colsum=True,
                         query_chunk: int | None = DEFAULT_QUERY_CHUNK):
    """Plain-XLA biased attention with float32 softmax. Shapes in the module docstring.

    Queries are processed `query_chunk` at a time (a `lax.scan`), which bounds the logits to
    [B, H, query_chunk, S]; `query_chunk=None` does all T at once. Exact either way.
    """
    if query_chunk is not None and (not isinstance(query_chunk, int) or isinstance(query_chunk, bool)
                                    or query_chunk < 1):
        raise ValueError(f"query_chunk must be a positive int or None, got {query_chunk!r}")
    x = check_inputs(q, k, v, bias, scale=scale, q_mask=q_mask)
    if query_chunk is None or x.q.shape[1] <= query_chunk:
        return attend_block(x.q, x.k, x.v, x.bias, scale=x.scale, weights=x.weights,
                            return_colsum=bool(return_colsum))
    return _chunked_attention(x.q, x.k, x.v, x.bias, x.weights, scale=x.scale,
                              query_chunk=query_chunk, return_colsum=bool(return_colsum))


@functools.partial(jax.jit, static_argnames=("scale", "query_chunk", "return_colsum"))
def _chunked_attention(q, k, v, bias, weights, *, scale, query_chunk, return_colsum):
    """`attend_block` over query chunks (a scan); T is padded to a chunk multiple with weight 0."""
    b, t, h, d = q.shape
    s = k.shape[1]
    n = -(-t // query_chunk)
    pad = n * query_chunk - t
    w = jnp.ones((b, t), jnp.float32) if weights is None else weights
    q_c = jnp.pad(q, ((0, 0), (0, pad), (0, 0), (0, 0))).reshape(b, n, query_chunk, h, d)
    q_c = jnp.moveaxis(q_c, 1, 0)  # [n, B, c, H, D]
    w_c = jnp.moveaxis(jnp.pad(w, ((0, 0), (0, pad))).reshape(b, n, query_chunk), 1, 0)  # [n, B, c]
    dense = bias.ndim == 4
    xs = (q_c, w_c)
    if dense:
        bias_c = jnp.pad(bias, ((0, 0), (0, 0), (0, pad), (0, 0))).reshape(b, h, n, query_chunk, s)
        xs += (jnp.moveaxis(bias_c, 2, 0),)  # [n, B, H, c, S]

    def step(colsum, xs_i):
        q_i, w_i, *dense_bias_i = xs_i
        bias_i = dense_bias_i[0] if dense else bias  # per-key bias is shared by all chunks
        out_i, lse_i, cs_i = attend_block(q_i, k, v, bias_i, scale=scale, weights=w_i,
                                          return_colsum=return_colsum)
        return (colsum + cs_i if return_colsum else colsum), (out_i, lse_i)

    colsum0 = jnp.zeros((b, h, s), jnp.float32)
    colsum, (out_c, lse_c) = lax.scan(step, colsum0, xs)
    out = jnp.moveaxis(out_c, 0, 1).reshape(b, n * query_chunk, h, d)[:, :t]  # [B, T, H, D]
    lse = jnp.moveaxis(lse_c, 0, 2).reshape(b, h, n * query_chunk)[:, :, :t]  # [B, H, T]
    return out, lse, (colsum if return_colsum else None)


def biased_attention(q, k, v, bias, *, scale=None, q_mask=None, return_colsum=True,
                     impl: AttentionImpl = AttentionImpl.AUTO, block_sizes: BlockSizes | None = None,
                     query_chunk: int | None = DEFAULT_QUERY_CHUNK):
    """Dispatching entry point: `(out, lse, colsum)`; see the module docstring.

    `impl` picks the implementation (AUTO: Pallas on GPU, XLA elsewhere); `block_sizes` tunes the
    Pallas kernel, `query_chunk` the XLA path. Inputs are validated before anything runs.
    """
    chosen = resolve_impl(impl)
    if chosen in (AttentionImpl.XLA, AttentionImpl.XLA_DENSE):
        return xla_biased_attention(q, k, v, bias, scale=scale, q_mask=q_mask,
                                    return_colsum=return_colsum, query_chunk=query_chunk)
    return pallas_biased_attention(q, k, v, bias, scale=scale, q_mask=q_mask,
                                   return_colsum=return_colsum, block_sizes=block_sizes,
                                   interpret=chosen is AttentionImpl.PALLAS_INTERPRET)


def context_attention(q, own, ctx, *, impl: AttentionImpl = AttentionImpl.AUTO, key_block: int | None = None,
                      own_mask=None):
    """Queries q [B, T, H, D] over their own keys `own = (k, v [B, N, H, D], bias [B, H, N])` and the cache `ctx`
    (a `CacheView`), attending only to the cache's filled blocks; returns out [B, T, H, D] (no lse, no colsum).

    `own_mask` [T, N] bool or None (XLA_DENSE only): query t sees own key n only where it is True (the
    training forward's block-causal mask over a whole sequence, train/forward.py); the cache stays visible.

    See `stac_jax/context_attention.py`. XLA: blocked online softmax; Pallas: own keys first, then the cache,
    with the kernel's key loop stopped at N + the cache's filled length.
    """
    chosen = resolve_impl(impl)
    if own_mask is not None and chosen is not AttentionImpl.XLA_DENSE:
        raise ValueError(f"own_mask needs AttentionImpl.XLA_DENSE (the training path), got {chosen}")
    if chosen is AttentionImpl.XLA:
        return xla_context_attention(q, own, ctx, key_block=key_block)
    k_ctx, v_ctx, bias_ctx = ctx.layer_arrays()
    k_own, v_own, bias_own = own
    keys = jnp.concatenate([k_own, k_ctx.astype(k_own.dtype)], axis=1)  # [B, N + C, H, D]: own keys first
    vals = jnp.concatenate([v_own, v_ctx.astype(v_own.dtype)], axis=1)
    bias = jnp.concatenate([bias_own.astype(jnp.float32), bias_ctx.astype(jnp.float32)], axis=-1)
    if chosen is AttentionImpl.XLA_DENSE:  # every key, empty slots masked by their -inf bias
        if own_mask is not None:
            b, t, h, _ = q.shape
            n, c = k_own.shape[1], k_ctx.shape[1]
            if tuple(own_mask.shape) != (t, n):
                raise ValueError(f"own_mask must have shape [T, N] = {(t, n)}, got {tuple(own_mask.shape)}")
            own_b = jnp.where(own_mask[None, None], bias_own.astype(jnp.float32)[:, :, None, :], -jnp.inf)
            ctx_b = jnp.broadcast_to(bias_ctx.astype(jnp.float32)[:, :, None, :], (b, h, t, c))
            bias = jnp.concatenate([own_b, ctx_b], axis=-1)  # [B, H, T, N + C] dense
        # one dense block (no query chunking): the training path differentiates it, and a chunked scan's
        # backward stores every chunk's residuals anyway
        out, _, _ = xla_biased_attention(q, keys, vals, bias, return_colsum=False, query_chunk=None)
        return out
    kv_len = k_own.shape[1] + filled_length(bias_ctx)
    out, _, _ = pallas_biased_attention(q, keys, vals, bias, return_colsum=False, kv_len=kv_len,
                                        interpret=chosen is AttentionImpl.PALLAS_INTERPRET)
    return out
