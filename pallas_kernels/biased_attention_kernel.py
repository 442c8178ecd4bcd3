"""Pallas kernel: count-biased attention that also returns per-key softmax column sums.

`biased_attention(q, k, v, bias)` -> `(out, lse, colsum)`, semantics in `reference.py`.

Two passes, both Triton-lowered Pallas (backend choice: `_backend.py`):

1. Forward (query-major). Grid `(T/block_q, B, H)`. Each program keeps a `[block_q, D]` query
   tile and walks the keys in `block_k` steps with an online softmax (running max `m`, running
   sum `l`, float32 accumulator), adding the per-key (or dense) bias after scaling. Writes
   `out` and the natural-log `lse`.
2. Column sums (key-major, no atomics). Grid `(S/block_k_colsum, B, H)`. Each program owns a
   `[block_k_colsum, D]` key tile, walks the queries in `block_q_colsum` steps, recomputes
   `p = exp(scale * q k^T + bias - lse)` and sums `w * p` over queries into its own output
   slice. Every output element has exactly one writer.

The wrapper pads T and S up to the block sizes and D up to a power of two (>= 16, as Triton's
`dot` needs). Padded keys get bias -inf, padded queries get colsum weight 0, padded head-dim
lanes are zeros; all padding is sliced off again. Rows with no finite logit get out = 0 and
lse = -inf in pass 1; the wrapper hands pass 2 `lse = +inf` for them, so they add exactly 0.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

from pallas_kernels import _backend
from pallas_kernels.checks import check_inputs
from pallas_kernels.reference import matmul_precision

_MIN_BLOCK = 16  # Triton's tl.dot needs every matmul dimension >= 16


def _is_pow2(n: int) -> bool:
    return n >= 1 and (n & (n - 1)) == 0


def _next_pow2(n: int) -> int:
    return 1 << max(0, (n - 1).bit_length())


def _round_up(n: int, m: int) -> int:
    return -(-n // m) * m


@dataclasses.dataclass(frozen=True)
class BlockSizes:
    """Tile sizes (powers of two, >= 16) and Triton launch parameters.

    block_q / block_k: query tile per program / key step of the forward pass.
    block_q_colsum / block_k_colsum: query step / key tile per program of the colsum pass.
    Blocks larger than the (power-of-two rounded) problem are shrunk automatically.
    """

    # Defaults follow common Triton flash-attention choices for D = 64 (128-query tiles, 64-key
    # steps, 4 warps); they are not tuned on an H100 yet (`bench/kernel_attention.py --sweep`).
    block_q: int = 128
    block_k: int = 64
    block_q_colsum: int = 64
    block_k_colsum: int = 128
    num_warps: int = 4
    num_stages: int = 2

    def __post_init__(self):
        for name in ("block_q", "block_k", "block_q_colsum", "block_k_colsum"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise TypeError(f"BlockSizes.{name} must be an int, got {type(value).__name__}")
            if value < _MIN_BLOCK or not _is_pow2(value):
                raise ValueError(f"BlockSizes.{name} must be a power of two >= {_MIN_BLOCK}, got {value}")
        for name in ("num_warps", "num_stages"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"BlockSizes.{name} must be a positive int, got {value!r}")

    def fitted(self, t: int, s: int) -> "BlockSizes":
        """Shrink blocks that exceed the problem (T queries, S keys), keeping powers of two."""
        tq = max(_MIN_BLOCK, _next_pow2(t))
        ts = max(_MIN_BLOCK, _next_pow2(s))
        return dataclasses.replace(
            self,
            block_q=min(self.block_q, tq), block_k=min(self.block_k, ts),
            block_q_colsum=min(self.block_q_colsum, tq), block_k_colsum=min(self.block_k_colsum, ts),
        )


# --------------------------------------------------------------------------------------------
# Kernels. Refs carry the block shapes of their BlockSpecs (padded sizes: Tp, Sp, Dp).


def _logits(q, k, bias, *, scale, precision):
    """scale * q k^T + bias in float32. q [Tq, Dp], k [Tk, Dp], bias [1 | Tq, Tk] -> [Tq, Tk]."""
    s = lax.dot_general(q, k, (((1,), (1,)), ((), ())), preferred_element_type=jnp.float32,
                        precision=precision)
    return s * scale + bias


def _forward_kernel(q_ref, k_ref, v_ref, bias_ref, kv_len_ref, out_ref, lse_ref, *, scale, block_k, dense,
                    precision):
    """q_ref [bq, Dp]; k_ref, v_ref [Sp, Dp]; bias_ref [Sp] or [bq, Sp]; kv_len_ref [1] int32 (keys from
    kv_len on are absent: their blocks are skipped); out_ref [bq, Dp]; lse_ref [bq]."""
    block_q, head_dim = q_ref.shape
    num_k_blocks = jnp.minimum(k_ref.shape[0] // block_k, (kv_len_ref[0] + block_k - 1) // block_k)
    q = q_ref[...]

    def body(j, carry):
        acc, m_prev, l_prev = carry
        keys = pl.ds(pl.multiple_of(j * block_k, block_k), block_k)
        bias = bias_ref[:, keys] if dense else bias_ref[keys][None, :]
        s = _logits(q, k_ref[keys, :], bias, scale=scale, precision=precision)  # [bq, bk]
        m_next = jnp.maximum(m_prev, jnp.max(s, axis=1))
        m_safe = jnp.where(m_next == -jnp.inf, 0.0, m_next)  # rows with no finite logit yet
        alpha = jnp.exp(m_prev - m_safe)  # 0 while m_prev is -inf
        p = jnp.exp(s - m_safe[:, None])
        l_next = alpha * l_prev + jnp.sum(p, axis=1)
        v = v_ref[keys, :]
        pv = lax.dot_general(p.astype(v.dtype), v, (((1,), (0,)), ((), ())),
                             preferred_element_type=jnp.float32, precision=precision)
        return alpha[:, None] * acc + pv, m_next, l_next

    init = (
        jnp.zeros((block_q, head_dim), jnp.float32),
        jnp.full((block_q,), -jnp.inf, jnp.float32),
        jnp.zeros((block_q,), jnp.float32),
    )
    acc, m, l = lax.fori_loop(0, num_k_blocks, body, init)
    empty = l == 0.0
    out_ref[...] = (acc / jnp.where(empty, 1.0, l)[:, None]).astype(out_ref.dtype)
    lse_ref[...] = jnp.where(empty, -jnp.inf, m + jnp.log(jnp.where(empty, 1.0, l)))


def _colsum_kernel(q_ref, k_ref, bias_ref, lse_ref, w_ref, colsum_ref, *, scale, block_q, dense,
                   precision):
    """q_ref [Tp, Dp]; k_ref [bk, Dp]; bias_ref [bk] or [Tp, bk]; lse_ref, w_ref [Tp]; colsum_ref [bk]."""
    num_q_blocks = q_ref.shape[0] // block_q
    block_k = k_ref.shape[0]
    k = k_ref[...]
    key_bias = None if dense else bias_ref[...][None, :]

    def body(i, acc):
        rows = pl.ds(pl.multiple_of(i * block_q, block_q), block_q)
        bias = bias_ref[rows, :] if dense else key_bias
        s = _logits(q_ref[rows, :], k, bias, scale=scale, precision=precision)  # [bq, bk]
        p = jnp.exp(s - lse_ref[rows][:, None])  # lse = +inf on empty / padded rows -> p = 0
        return acc + jnp.sum(p * w_ref[rows][:, None], axis=0)

    colsum_ref[...] = lax.fori_loop(0, num_q_blocks, body, jnp.zeros((block_k,), jnp.float32))


# --------------------------------------------------------------------------------------------
# Wrapper.


def _forward(q, k, v, bias, kv_len, *, scale, blocks, interpret, precision):
    b, tp, h, dp = q.shape
    sp = k.shape[1]
    dense = bias.ndim == 4
    bq = blocks.block_q
    if dense:
        bias_spec = pl.BlockSpec((None, None, bq, sp), lambda i, bi, hi: (bi, hi, i, 0))
    else:
        bias_spec = pl.BlockSpec((None, None, sp), lambda i, bi, hi: (bi, hi, 0))
    kernel = functools.partial(_forward_kernel, scale=scale, block_k=blocks.block_k, dense=dense,
                               precision=precision)
    return pl.pallas_call(
        kernel,
        grid=(tp // bq, b, h),
        in_specs=[
            pl.BlockSpec((None, bq, None, dp), lambda i, bi, hi: (bi, i, hi, 0)),
            pl.BlockSpec((None, sp, None, dp), lambda i, bi, hi: (bi, 0, hi, 0)),
            pl.BlockSpec((None, sp, None, dp), lambda i, bi, hi: (bi, 0, hi, 0)),
            bias_spec,
            pl.BlockSpec((1,), lambda i, bi, hi: (0,)),
        ],
        out_specs=[
            pl.BlockSpec((None, bq, None, dp), lambda i, bi, hi: (bi, i, hi, 0)),
            pl.BlockSpec((None, None, bq), lambda i, bi, hi: (bi, hi, i)),
        ],
        out_shape=[
            jax.ShapeDtypeStruct((b, tp, h, dp), q.dtype),
            jax.ShapeDtypeStruct((b, h, tp), jnp.float32),
        ],
        compiler_params=_backend.compiler_params(blocks.num_warps, blocks.num_stages),
        interpret=interpret,
        name="stac_biased_attention_fwd",
    )(q, k, v, bias, kv_len)


def _colsum(q, k, bias, lse, weights, *, scale, blocks, interpret, precision):
    b, tp, h, dp = q.shape
    sp = k.shape[1]
    dense = bias.ndim == 4
    bk = blocks.block_k_colsum
    if dense:
        bias_spec = pl.BlockSpec((None, None, tp, bk), lambda j, bi, hi: (bi, hi, 0, j))
    else:
        bias_spec = pl.BlockSpec((None, None, bk), lambda j, bi, hi: (bi, hi, j))
    kernel = functools.partial(_colsum_kernel, scale=scale, block_q=blocks.block_q_colsum,
                               dense=dense, precision=precision)
    return pl.pallas_call(
        kernel,
        grid=(sp // bk, b, h),
        in_specs=[
            pl.BlockSpec((None, tp, None, dp), lambda j, bi, hi: (bi, 0, hi, 0)),
            pl.BlockSpec((None, bk, None, dp), lambda j, bi, hi: (bi, j, hi, 0)),
            bias_spec,
            pl.BlockSpec((None, None, tp), lambda j, bi, hi: (bi, hi, 0)),
            pl.BlockSpec((None, tp), lambda j, bi, hi: (bi, 0)),
        ],
        out_specs=pl.BlockSpec((None, None, bk), lambda j, bi, hi: (bi, hi, j)),
        out_shape=jax.ShapeDtypeStruct((b, h, sp), jnp.float32),
        compiler_params=_backend.compiler_params(blocks.num_warps, blocks.num_stages),
        interpret=interpret,
        name="stac_biased_attention_colsum",
    )(q, k, bias, lse, weights)


@functools.partial(jax.jit, static_argnames=("scale", "blocks", "interpret", "return_colsum"))
def _biased_attention(q, k, v, bias, weights, kv_len, *, scale, blocks, interpret, return_colsum):
    b, t, h, d = q.shape
    s = k.shape[1]
    if kv_len is None:
        kv_len = jnp.int32(s)
    else:  # keys from kv_len on are absent everywhere (colsum pass too); the forward pass skips their blocks
        kv_len = jnp.clip(jnp.asarray(kv_len, jnp.int32), 0, s)
        bias = jnp.where(jnp.arange(s) < kv_len, bias, -jnp.inf)
    blocks = blocks.fitted(t, s)
    tp = _round_up(t, max(blocks.block_q, blocks.block_q_colsum))
    sp = _round_up(s, max(blocks.block_k, blocks.block_k_colsum))
    dp = max(_MIN_BLOCK, _next_pow2(d))
    precision = matmul_precision(q.dtype)

    pad_t, pad_s, pad_d = tp - t, sp - s, dp - d
    q_p = jnp.pad(q, ((0, 0), (0, pad_t), (0, 0), (0, pad_d)))
    k_p = jnp.pad(k, ((0, 0), (0, pad_s), (0, 0), (0, pad_d)))
    v_p = jnp.pad(v, ((0, 0), (0, pad_s), (0, 0), (0, pad_d)))
    if bias.ndim == 4:  # [B, H, T, S]
        bias_p = jnp.pad(bias, ((0, 0), (0, 0), (0, pad_t), (0, 0)))
        bias_p = jnp.pad(bias_p, ((0, 0), (0, 0), (0, 0), (0, pad_s)), constant_values=-jnp.inf)
    else:  # [B, H, S]
        bias_p = jnp.pad(bias, ((0, 0), (0, 0), (0, pad_s)), constant_values=-jnp.inf)

    out_p, lse_p = _forward(q_p, k_p, v_p, bias_p, kv_len.reshape(1), scale=scale, blocks=blocks,
                            interpret=interpret, precision=precision)
    out = out_p[:, :t, :, :d]
    lse = lse_p[:, :, :t]
    if not return_colsum:
        return out, lse, None

    w = jnp.ones((b, t), jnp.float32) if weights is None else weights
    w_p = jnp.pad(w, ((0, 0), (0, pad_t)))  # [B, Tp], padded queries weigh 0
    lse_cs = jnp.where(lse_p == -jnp.inf, jnp.inf, lse_p)  # empty rows contribute exp(-inf) = 0
    colsum_p = _colsum(q_p, k_p, bias_p, lse_cs, w_p, scale=scale, blocks=blocks,
                       interpret=interpret, precision=precision)
    return out, lse, colsum_p[:, :, :s]


def biased_attention(q, k, v, bias=None, *, scale=None, q_mask=None, return_colsum=True,
                     block_sizes: BlockSizes | None = None, interpret: bool = False, kv_len=None):
    """Biased attention with per-key column sums, as a Pallas (Triton) kernel.

    q [B, T, H, D]; k, v [B, S, H, D] (float32 / bfloat16 / float16, one dtype);
    bias broadcastable to [B, H, S] (per key) or a rank-4 [B, H, T, S] (dense), -inf = masked;
    q_mask [B, T] (bool or weights) excludes queries from colsum only.
    Returns out [B, T, H, D] (q's dtype), lse [B, H, T] (float32, natural log),
    colsum [B, H, S] (float32) or None when `return_colsum=False`.
    `interpret=True` runs the same kernels on the CPU (slow; for tests).
    `kv_len` ([] int array, traced is fine): keys at index >= kv_len are absent (as with bias -inf) and the
    forward pass does not visit their blocks, so a partly filled cache costs what its filled part costs.
    """
    if block_sizes is None:
        block_sizes = BlockSizes()
    if not isinstance(block_sizes, BlockSizes):
        raise TypeError(f"block_sizes must be a BlockSizes, got {type(block_sizes).__name__}")
    if not isinstance(interpret, bool):
        raise TypeError(f"interpret must be a bool, got {type(interpret).__name__}")
    x = check_inputs(q, k, v, bias, scale=scale, q_mask=q_mask)
    if kv_len is not None and getattr(kv_len, "ndim", 0) != 0:
        raise ValueError(f"kv_len must be a scalar, got shape {kv_len.shape}")
    return _biased_attention(x.q, x.k, x.v, x.bias, x.weights, kv_len, scale=x.scale, blocks=block_sizes,
                             interpret=interpret, return_colsum=bool(return_colsum))
