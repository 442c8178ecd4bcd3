"""Working temporal token cache: decayed importance scores and anchor selection (paper §3.1).

Shape letters: `L` layers, `H` heads, `M` candidate tokens, `k` anchors kept.

The caller (the streaming step) owns the window ring buffer; this module holds the two rules
that act on scores: the exponential decay s_t = gamma * s_{t-1} + sum_j alpha_t^{j,i}
(eq. scores) and the per-(layer, head) Top-K over the candidates I(M_anchor u m_{t-s}).
"""
from __future__ import annotations

import enum
import math
from collections import Counter

import jax
import jax.numpy as jnp
import numpy as np

# Number of times each jitted core was traced (a Python side effect at trace time).
TRACE_COUNTS: Counter = Counter()


class SelectionMode(enum.Enum):
    """How anchors are chosen among the candidates."""

    TOP_K = "top_k"    # highest decayed score (the paper)
    RANDOM = "random"  # uniformly random among valid candidates (the "random selection" ablation)


class ScoreDecay(enum.Enum):
    """What one factor of `gamma` decays: a jitted step (a chunk of frames) or a frame.

    The paper writes the update per time step with the current frame's queries; at chunk 1 both are the same.
    With chunks of T frames, PER_STEP decays once a chunk (the authors' code: `S <- gamma S + s` per chunk) and
    PER_FRAME decays by gamma**T for a chunk of T valid frames (the chunk's attention is summed, as in PER_STEP).
    PER_FRAME is the default: on 24 fresh loops of session 20's model it was 2.9% more accurate (bench/RESULTS.md,
    session 26, by a rule registered before those loops ran).
    """

    PER_STEP = "per_step"    # gamma once per step (the authors' code)
    PER_FRAME = "per_frame"  # gamma ** (valid frames of the step): the paper's formula read literally (default)


def step_decay(gamma: float, mode: ScoreDecay, frame_valid: jax.Array) -> jax.Array:
    """The decay factor of one step for each stream: frame_valid [B, T] bool -> [B] float32."""
    mode = ScoreDecay(mode)
    per_stream = jnp.full(frame_valid.shape[:1], gamma, jnp.float32)
    if mode is ScoreDecay.PER_STEP:
        return per_stream
    return per_stream ** jnp.sum(frame_valid, axis=1).astype(jnp.float32)


def _check(name: str, x, ndim: int, kind: str) -> None:
    if not hasattr(x, "shape") or not hasattr(x, "dtype"):
        raise TypeError(f"{name} must be an array, got {type(x).__name__}")
    if len(x.shape) != ndim:
        raise ValueError(f"{name} must have rank {ndim}, got shape {tuple(x.shape)}")
    ok = jnp.issubdtype(x.dtype, jnp.floating) if kind == "float" else x.dtype == jnp.bool_
    if not ok:
        raise TypeError(f"{name} must have a {kind} dtype, got {x.dtype}")


def decay_scores(scores: jax.Array, colsum: jax.Array, gamma) -> jax.Array:
    """Decayed importance scores: `gamma * scores + colsum`.

    Args:
      scores: [L, H, M] float32 previous scores (pass 0 for tokens new in this step, so they start
        at their own column sum).
      colsum: [L, H, M] float32 attention column sums of this step (sum over queries).
      gamma: decay factor in [0, 1] (a Python number is checked; an array is traced).

    Returns:
      [L, H, M] float32.
    """
    _check("scores", scores, 3, "float")
    _check("colsum", colsum, 3, "float")
    if scores.shape != colsum.shape:
        raise ValueError(f"scores {tuple(scores.shape)} and colsum {tuple(colsum.shape)} differ")
    if isinstance(gamma, (int, float, np.number)) and not (
        math.isfinite(gamma) and 0.0 <= gamma <= 1.0
    ):
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    gamma = jnp.asarray(gamma, jnp.float32)
    return gamma * scores.astype(jnp.float32) + colsum.astype(jnp.float32)


def _is_prng_key(rng) -> bool:
    if not hasattr(rng, "dtype") or not hasattr(rng, "shape"):
        return False
    if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
        return rng.shape == ()
    return rng.dtype == jnp.uint32 and len(rng.shape) == 1  # raw key, e.g. PRNGKey(0)


def _rank_keys(scores, mode: SelectionMode, rng):
    """Ascending sort key of the candidates [..., M] (RANDOM: random bits drawn with `rng` in the shape of
    `scores`); TOP_K: the scores themselves (ranked by `_top_k_order`)."""
    if mode is SelectionMode.TOP_K:
        return scores
    return jax.random.bits(rng, scores.shape, jnp.uint32)


def _ordered_int(scores):
    """float scores -> int32 keys in the same order (NaN as -inf, -0.0 as 0.0): the float's bits, with the
    magnitude bits of negative numbers flipped. Every key is > int32 min."""
    s = scores.astype(jnp.float32)
    s = jnp.where(jnp.isnan(s), -jnp.inf, s)
    s = jnp.where(s == 0.0, 0.0, s)  # -0.0 ties with 0.0
    bits = jax.lax.bitcast_convert_type(s, jnp.int32)
    return jnp.where(bits < 0, bits ^ jnp.int32(0x7FFFFFFF), bits)


def _top_k_keep(scores, valid, k: int):
    """keep_idx of TOP_K (see `_order_candidates`): scores, valid [..., M] -> [..., k] int32.

    Two exact ways to the same indices. Common case (every row has >= k valid candidates, none with a NaN or -inf
    score): one `lax.top_k` on the float32 scores with the invalid ones at -inf and -0.0 as 0.0 (XLA's CPU top_k
    on float32 is ~3x faster than on int32: 0.18 vs 0.52 s at the released size). Otherwise: valid candidates by
    order-preserving int32 keys, then (where fewer than k are valid) the invalid ones, also by score. Both put
    equal scores in index order."""
    ax = scores.ndim - 1
    s = scores.astype(jnp.float32)
    n_valid = jnp.sum(valid, axis=ax, keepdims=True, dtype=jnp.int32)
    clean = jnp.where(s == 0.0, jnp.float32(0.0), s)  # -0.0 ties with 0.0
    common = jnp.all(n_valid >= k) & jnp.all(~valid | (clean > -jnp.inf))  # NaN > -inf is False

    def by_float():
        return jax.lax.top_k(jnp.where(valid, clean, -jnp.inf), k)[1].astype(jnp.int32)

    def by_int_keys():
        key, low = _ordered_int(s), jnp.iinfo(jnp.int32).min
        _, top_v = jax.lax.top_k(jnp.where(valid, key, low), k)
        _, top_i = jax.lax.top_k(jnp.where(valid, low, key), k)
        n_v = jnp.minimum(n_valid, k)
        j = jax.lax.broadcasted_iota(jnp.int32, top_v.shape, ax)
        keep = jnp.where(j < n_v, top_v, jnp.take_along_axis(top_i, jnp.maximum(j - n_v, 0), axis=ax))
        return keep.astype(jnp.int32)

    return jax.lax.cond(common, by_float, by_int_keys)


def _order_candidates(rank_key, valid, k: int, mode: SelectionMode = SelectionMode.RANDOM):
    """The selection given the keys: rank_key, valid [..., M] -> (keep_idx, keep_valid, evict_idx,
    evict_valid) as `select_anchors` returns them (any number of leading axes). TOP_K: rank_key are the
    scores, ranked by `lax.top_k` (`_top_k_keep`), valid candidates first, then (where fewer than k are valid)
    invalid ones (top_k puts equal keys in index order); the evicted list is a stable partition by counting.
    RANDOM: a 3-key sort (valid first, key, index). Both give the same order."""
    ax = rank_key.ndim - 1
    M = rank_key.shape[-1]
    iota = jax.lax.broadcasted_iota(jnp.int32, rank_key.shape, ax)
    if mode is SelectionMode.TOP_K:
        if k > 0:
            keep_idx = _top_k_keep(rank_key, valid, k)
        else:
            keep_idx = jnp.zeros(rank_key.shape[:-1] + (0,), jnp.int32)
        keep_valid = jnp.take_along_axis(valid, keep_idx, axis=ax)
        lead_k = tuple(jax.lax.broadcasted_iota(jnp.int32, keep_idx.shape, d) for d in range(ax))
        kept = jnp.zeros(rank_key.shape, jnp.bool_).at[lead_k + (keep_idx,)].set(True)
        # Evicted candidates: valid ones first, each group by ascending candidate index (a stable partition).
        ev_v, ev_i = ~kept & valid, ~kept & ~valid
        n_v = jnp.sum(ev_v, axis=ax, keepdims=True, dtype=jnp.int32)
        pos = jnp.where(ev_v, jnp.cumsum(ev_v, axis=ax, dtype=jnp.int32) - 1,
                        jnp.where(ev_i, n_v + jnp.cumsum(ev_i, axis=ax, dtype=jnp.int32) - 1, M - k))
        lead = tuple(jax.lax.broadcasted_iota(jnp.int32, pos.shape, d) for d in range(ax))
        evict_idx = jnp.zeros(rank_key.shape[:-1] + (M - k,), jnp.int32).at[lead + (pos,)].set(iota, mode="drop")
        evict_valid = jnp.take_along_axis(valid, evict_idx, axis=ax)
        return keep_idx, keep_valid, evict_idx, evict_valid
    invalid = (~valid).astype(jnp.int32)
    # Valid first, then by rank key, then by candidate index.
    _, _, order = jax.lax.sort((invalid, rank_key, iota), dimension=ax, num_keys=3)  # [..., M]
    keep_idx = order[..., :k]
    keep_valid = jnp.take_along_axis(valid, keep_idx, axis=ax)
    # Evicted candidates: valid ones first, each group by ascending candidate index.
    ev = order[..., k:]
    ev_valid = jnp.take_along_axis(valid, ev, axis=ax)
    _, evict_idx = jax.lax.sort(((~ev_valid).astype(jnp.int32), ev), dimension=ax, num_keys=2)
    evict_valid = jnp.take_along_axis(valid, evict_idx, axis=ax)
    return keep_idx, keep_valid, evict_idx, evict_valid


def _select_anchors_impl(scores, valid, rng, k: int, mode: SelectionMode):
    TRACE_COUNTS["select_anchors"] += 1
    return _order_candidates(_rank_keys(scores, mode, rng), valid, k, mode)


def select_anchors_batched(scores, valid, k: int, *, mode: SelectionMode, rngs=None):
    """`select_anchors` for B streams at once, inside a jitted caller (no vmap, no checks): scores, valid
    [B, L, H, M]; rngs [B, ...] one PRNG key per stream (RANDOM; the stream's bits are drawn exactly as
    `select_anchors(scores[b], ..., rng=rngs[b])` draws them). Returns the four arrays with the leading B."""
    if mode is SelectionMode.RANDOM:
        key = jax.vmap(lambda r: _rank_keys(scores[0], mode, r))(rngs)  # the draw only, per stream
    else:
        key = _rank_keys(scores, mode, None)
    return _order_candidates(key, valid, k, mode)


_select_anchors_jit = jax.jit(_select_anchors_impl, static_argnames=("k", "mode"))


def select_anchors(
    scores: jax.Array,
    valid: jax.Array,
    k: int,
    *,
    mode: SelectionMode = SelectionMode.TOP_K,
    rng: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Keeps k anchors per (layer, head) among the candidates; the rest are evicted.

    Args:
      scores: [L, H, M] float decayed scores of the candidates (old anchors + tokens leaving the
        window). NaN ranks as -inf.
      valid: [L, H, M] bool, which candidates exist.
      k: anchors to keep (static Python int, 0 <= k <= M).
      mode: TOP_K (highest score, ties -> lower candidate index) or RANDOM (a uniformly random
        k-subset of the valid candidates, drawn with `rng`).
      rng: a JAX PRNG key (typed key or uint32[2]); required for RANDOM, ignored by TOP_K.

    Returns:
      keep_idx [L, H, k] int32 candidate indices, best first (TOP_K) / in random order (RANDOM);
      keep_valid [L, H, k] bool, False only where fewer than k candidates are valid (invalid
        candidates are never kept while a valid one is left);
      evict_idx [L, H, M-k] int32, valid evictions first, each part in ascending index order (so
        evicted tokens reach `merge_tokens` in arrival order);
      evict_valid [L, H, M-k] bool.
      Every candidate index appears exactly once in keep_idx u evict_idx.
    """
    _check("scores", scores, 3, "float")
    _check("valid", valid, 3, "bool")
    if tuple(valid.shape) != tuple(scores.shape):
        raise ValueError(f"valid {tuple(valid.shape)} must match scores {tuple(scores.shape)}")
    M = scores.shape[2]
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise TypeError(f"k must be a Python int, got {type(k).__name__}")
    if not 0 <= k <= M:
        raise ValueError(f"k must be in [0, M={M}], got {k}")
    if not isinstance(mode, SelectionMode):
        raise TypeError(f"mode must be a SelectionMode, got {mode!r}")
    if mode is SelectionMode.RANDOM:
        if rng is None:
            raise ValueError("mode=RANDOM needs rng (a jax PRNG key)")
        if not _is_prng_key(rng):
            raise TypeError(f"rng must be a jax PRNG key, got {getattr(rng, 'dtype', type(rng))}")
    else:
        rng = None  # unused by TOP_K
    return _select_anchors_jit(scores, valid, rng, k=int(k), mode=mode)
