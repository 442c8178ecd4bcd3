"""Plain-jnp biased attention: the oracle for the Pallas kernel, and the XLA path's inner step.

Semantics (shared by every implementation):
  logits[b, h, t, s] = scale * <q[b, t, h], k[b, s, h]> + bias[b, h, (t,) s]     (float32)
  lse[b, h, t]       = log sum_s exp(logits)                                       (natural log)
  p                  = exp(logits - lse)
  out[b, t, h]       = sum_s p[b, h, t, s] v[b, s, h]                              (q's dtype)
  colsum[b, h, s]    = sum_t w[b, t] p[b, h, t, s],   w = q_mask (1 where None)
A query row whose logits are all -inf (every key masked) gets out = 0, lse = -inf and adds 0 to
colsum. A masked query (w = 0) still gets its normal out and lse; it only drops out of colsum.
`p` is cast to v's dtype before the p @ v product (as a flash kernel does); everything else is
float32. float32 inputs use full-precision matmuls (no TF32).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from pallas_kernels.checks import BiasKind, check_inputs


def matmul_precision(dtype) -> lax.Precision:
    """HIGHEST for float32 (no silent TF32 on GPU), DEFAULT for the half types."""
    return lax.Precision.HIGHEST if jnp.dtype(dtype) == jnp.float32 else lax.Precision.DEFAULT


@functools.partial(jax.jit, static_argnames=("scale", "return_colsum"))
def attend_block(q, k, v, bias, *, scale: float, weights=None, return_colsum: bool = True):
    """One dense block of biased attention on validated inputs.

    q [B, T, H, D]; k, v [B, S, H, D]; bias float32 [B, H, S] or [B, H, T, S];
    weights float32 [B, T] or None. Returns out [B, T, H, D], lse [B, H, T], colsum [B, H, S] | None.
    """
    precision = matmul_precision(q.dtype)
    logits = jnp.einsum("bthd,bshd->bhts", q, k, preferred_element_type=jnp.float32,
                        precision=precision) * scale  # [B, H, T, S]
    logits = logits + (bias[:, :, None, :] if bias.ndim == 3 else bias)
    m = jnp.max(logits, axis=-1, keepdims=True)  # [B, H, T, 1]
    m = jnp.where(m == -jnp.inf, 0.0, m)  # all -inf row: any finite reference point
    p = jnp.exp(logits - m)
    l = jnp.sum(p, axis=-1, keepdims=True)
    lse = jnp.where(l == 0.0, -jnp.inf, m + jnp.log(l))[..., 0]  # [B, H, T]
    p = p / jnp.where(l == 0.0, 1.0, l)
    out = jnp.einsum("bhts,bshd->bthd", p.astype(v.dtype), v, preferred_element_type=jnp.float32,
                     precision=precision).astype(q.dtype)
    colsum = None
    if return_colsum:
        if weights is not None:
            p = p * weights[:, None, :, None]
        colsum = jnp.sum(p, axis=2)  # [B, H, S]
    return out, lse, colsum


def biased_attention_reference(q, k, v, bias=None, *, scale=None, q_mask=None, return_colsum=True):
    """Dense, unchunked reference. Returns `(out, lse, colsum)`; see the module docstring."""
    x = check_inputs(q, k, v, bias, scale=scale, q_mask=q_mask)
    return attend_block(x.q, x.k, x.v, x.bias, scale=x.scale, weights=x.weights,
                        return_colsum=return_colsum)


def dot_product_attention_second_opinion(q, k, v, bias=None, *, scale=None):
    """`jax.nn.dot_product_attention` (XLA) with the same bias: returns (out, lse [B, H, T]).

    Only meaningful where every query row has at least one finite logit.
    """
    x = check_inputs(q, k, v, bias, scale=scale)
    dense = x.bias if x.bias_kind is BiasKind.DENSE else x.bias[:, :, None, :]
    return _dot_product_attention(x.q, x.k, x.v, dense, scale=x.scale)


@functools.partial(jax.jit, static_argnames=("scale",))
def _dot_product_attention(q, k, v, bias, *, scale):
    out, lse = jax.nn.dot_product_attention(q, k, v, bias=bias, scale=scale, implementation="xla",
                                            return_residual=True)
    return out, jnp.transpose(lse, (0, 2, 1))  # lse [B, T, H] -> [B, H, T]
