"""Input validation shared by every biased-attention implementation.

Everything here looks only at shapes and dtypes, so it works on tracers and runs before any
kernel is launched or traced.
"""
from __future__ import annotations

import dataclasses
import enum
import math
import numbers

import jax
import jax.numpy as jnp
import numpy as np

SUPPORTED_DTYPES = (jnp.dtype(jnp.float32), jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))


class BiasKind(enum.Enum):
    """How the additive logit bias is laid out after broadcasting."""

    PER_KEY = "per_key"  # [B, H, S]
    DENSE = "dense"  # [B, H, T, S]


@dataclasses.dataclass(frozen=True)
class AttentionInputs:
    """Validated, normalised inputs. Shapes use the legend B T H D S."""

    q: jax.Array  # [B, T, H, D]
    k: jax.Array  # [B, S, H, D]
    v: jax.Array  # [B, S, H, D]
    bias: jax.Array  # float32, [B, H, S] (PER_KEY) or [B, H, T, S] (DENSE)
    bias_kind: BiasKind
    weights: jax.Array | None  # float32 [B, T] query weights for colsum, None = all ones
    scale: float


def _require_array(name: str, x) -> None:
    if not (hasattr(x, "shape") and hasattr(x, "dtype")):
        raise TypeError(f"{name} must be an array, got {type(x).__name__}")


def _check_scale(scale, head_dim: int) -> float:
    if scale is None:
        return 1.0 / math.sqrt(head_dim)
    if isinstance(scale, jax.core.Tracer):
        raise TypeError("scale must be a static Python number, not a traced array")
    if isinstance(scale, (bool, np.bool_)) or not isinstance(scale, (numbers.Real, np.ndarray, jax.Array)):
        raise TypeError(f"scale must be a real number, got {type(scale).__name__}")
    if getattr(scale, "ndim", 0) != 0:
        raise ValueError(f"scale must be a scalar, got shape {scale.shape}")
    value = float(scale)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"scale must be finite and > 0, got {value}")
    return value


def _broadcast(name: str, x: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    try:
        out_shape = np.broadcast_shapes(tuple(x.shape), shape)
    except ValueError:
        out_shape = None
    if out_shape != shape:
        raise ValueError(f"{name} of shape {tuple(x.shape)} does not broadcast to {shape}")
    return jnp.broadcast_to(x, shape)


def check_inputs(q, k, v, bias, *, scale=None, q_mask=None) -> AttentionInputs:
    """Validate `(q, k, v, bias, q_mask, scale)` and normalise bias / mask.

    q [B, T, H, D]; k, v [B, S, H, D]; all one of float32 / bfloat16 / float16, same dtype.
    bias: None (no bias), broadcastable to [B, H, S] if ndim <= 3 (per key), or to
    [B, H, T, S] if ndim == 4 (dense); any floating dtype, converted to float32.
    q_mask: None or [B, T] (bool, or numbers used as colsum weights; 0 = excluded).
    Raises TypeError for non-arrays / wrong dtypes and ValueError for wrong shapes.
    """
    for name, x in (("q", q), ("k", k), ("v", v)):
        _require_array(name, x)
        if len(x.shape) != 4:
            raise ValueError(f"{name} must have rank 4 ([B, T|S, H, D]), got shape {tuple(x.shape)}")
        if jnp.dtype(x.dtype) not in SUPPORTED_DTYPES:
            raise TypeError(
                f"{name} has dtype {jnp.dtype(x.dtype).name}; expected float32, bfloat16 or float16"
            )
    if not (q.dtype == k.dtype == v.dtype):
        raise TypeError(f"q, k, v must share one dtype, got {q.dtype}, {k.dtype}, {v.dtype}")
    b, t, h, d = q.shape
    if k.shape != v.shape:
        raise ValueError(f"k and v must have the same shape, got {tuple(k.shape)} and {tuple(v.shape)}")
    bk, s, hk, dk = k.shape
    if bk != b:
        raise ValueError(f"batch mismatch: q has B={b}, k/v have B={bk}")
    if hk != h:
        raise ValueError(f"head mismatch: q has H={h} heads, k/v have H={hk}")
    if dk != d:
        raise ValueError(f"head-dim mismatch: q has D={d}, k/v have D={dk}")
    if min(b, t, h, d, s) < 1:
        raise ValueError(f"empty dimension in q {tuple(q.shape)} or k {tuple(k.shape)}")

    scale_value = _check_scale(scale, d)

    if bias is None:
        bias_arr = jnp.zeros((b, h, s), jnp.float32)
        kind = BiasKind.PER_KEY
    else:
        _require_array("bias", bias)
        if not jnp.issubdtype(bias.dtype, jnp.floating):
            raise TypeError(f"bias must be floating, got dtype {jnp.dtype(bias.dtype).name}")
        bias = jnp.asarray(bias)
        if bias.ndim <= 3:
            kind = BiasKind.PER_KEY
            bias_arr = _broadcast("bias", bias, (b, h, s))
        elif bias.ndim == 4:
            kind = BiasKind.DENSE
            bias_arr = _broadcast("bias", bias, (b, h, t, s))
        else:
            raise ValueError(f"bias must have rank <= 4, got shape {tuple(bias.shape)}")
        bias_arr = bias_arr.astype(jnp.float32)

    weights = None
    if q_mask is not None:
        _require_array("q_mask", q_mask)
        if tuple(q_mask.shape) != (b, t):
            raise ValueError(f"q_mask must have shape [B, T] = {(b, t)}, got {tuple(q_mask.shape)}")
        if not (jnp.issubdtype(q_mask.dtype, jnp.bool_) or jnp.issubdtype(q_mask.dtype, jnp.integer)
                or jnp.issubdtype(q_mask.dtype, jnp.floating)):
            raise TypeError(f"q_mask must be bool or real, got dtype {jnp.dtype(q_mask.dtype).name}")
        weights = jnp.asarray(q_mask).astype(jnp.float32)

    return AttentionInputs(
        q=jnp.asarray(q), k=jnp.asarray(k), v=jnp.asarray(v), bias=bias_arr, bias_kind=kind,
        weights=weights, scale=scale_value,
    )
