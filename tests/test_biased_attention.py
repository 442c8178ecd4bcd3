"""The Pallas biased-attention kernel against a float64 numpy oracle written here.

On the CPU the kernel runs in Pallas interpret mode; on a GPU default backend it runs natively.
Every case compares out, lse and colsum, and checks colsum's total against the number of
unmasked queries that see at least one key.

Tolerances (absolute / relative, against float64 on the same rounded inputs):
  float32:  out 2e-5 / 2e-5   lse 2e-5 / 1e-6   colsum 2e-5 / 2e-5
  bfloat16: out 2e-2 / 2e-2   lse 1e-4 / 1e-5   colsum 1e-4 / 1e-4
  float16:  out 4e-3 / 4e-3   lse 1e-4 / 1e-5   colsum 1e-4 / 1e-4
(half types: logits and softmax stay float32; out is rounded to the input dtype and p is rounded
to it before p @ v, which is what the out tolerance covers).
"""
from __future__ import annotations

import dataclasses
import math
import re

import hypothesis
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pallas_kernels.biased_attention_kernel as kernel_module
from pallas_kernels import BlockSizes, biased_attention, biased_attention_reference
from pallas_kernels.reference import dot_product_attention_second_opinion

INTERPRET = jax.default_backend() != "gpu"
SMALL = BlockSizes(block_q=16, block_k=16, block_q_colsum=16, block_k_colsum=16)

TOL = {
    "float32": dict(out=(2e-5, 2e-5), lse=(2e-5, 1e-6), colsum=(2e-5, 2e-5)),
    "bfloat16": dict(out=(2e-2, 2e-2), lse=(1e-4, 1e-5), colsum=(1e-4, 1e-4)),
    "float16": dict(out=(4e-3, 4e-3), lse=(1e-4, 1e-5), colsum=(1e-4, 1e-4)),
}


# ------------------------------------------------------------------------------------------
# The oracle: explicit loops in float64.


def numpy_reference(q, k, v, bias, scale, q_mask=None):
    """q [B,T,H,D], k/v [B,S,H,D], bias broadcastable to [B,H,S] or rank-4 [B,H,T,S]."""
    q, k, v = (np.asarray(jnp.asarray(x).astype(jnp.float32), np.float64) for x in (q, k, v))
    b_, t_, h_, _ = q.shape
    s_ = k.shape[1]
    if bias is None:
        bias = np.zeros((b_, h_, s_))
    bias = np.asarray(bias, np.float64)
    bias4 = np.broadcast_to(bias, (b_, h_, t_, s_)) if bias.ndim == 4 else \
        np.broadcast_to(bias, (b_, h_, s_))[:, :, None, :]
    w = np.ones((b_, t_)) if q_mask is None else np.asarray(q_mask, np.float64)
    out = np.zeros(q.shape[:3] + (v.shape[-1],))
    lse = np.zeros((b_, h_, t_))
    colsum = np.zeros((b_, h_, s_))
    for b in range(b_):
        for h in range(h_):
            logits = scale * q[b, :, h] @ k[b, :, h].T + np.broadcast_to(bias4[b, h], (t_, s_))
            for t in range(t_):
                row = logits[t]
                if np.all(row == -np.inf):
                    lse[b, h, t] = -np.inf
                    continue
                m = row.max()
                e = np.exp(row - m)
                lse[b, h, t] = m + math.log(e.sum())
                p = e / e.sum()
                out[b, t, h] = p @ v[b, :, h]
                colsum[b, h] += w[b, t] * p
    return out, lse, colsum


def live_query_count(lse, q_mask):
    """Per (b, h): sum of query weights over rows that saw at least one finite logit."""
    w = np.ones(lse.shape[::2]) if q_mask is None else np.asarray(q_mask, np.float64)  # [B, T]
    return np.sum(w[:, None, :] * np.isfinite(lse), axis=-1)  # [B, H]


def assert_matches(result, expected, dtype_name, q_mask):
    out, lse, colsum = (np.asarray(jnp.asarray(x).astype(jnp.float32), np.float64) for x in result)
    e_out, e_lse, e_colsum = expected
    tol = TOL[dtype_name]
    assert np.all(np.isfinite(out)), "out has NaN/inf"
    assert np.all(np.isfinite(colsum)), "colsum has NaN/inf"
    assert not np.any(np.isnan(lse)), "lse has NaN"
    np.testing.assert_array_equal(np.isneginf(lse), np.isneginf(e_lse), err_msg="empty rows differ")
    np.testing.assert_allclose(out, e_out, atol=tol["out"][0], rtol=tol["out"][1], err_msg="out")
    np.testing.assert_allclose(lse, e_lse, atol=tol["lse"][0], rtol=tol["lse"][1], err_msg="lse")
    np.testing.assert_allclose(colsum, e_colsum, atol=tol["colsum"][0], rtol=tol["colsum"][1],
                               err_msg="colsum")
    # Empty rows: out exactly 0. colsum totals the live, unmasked queries.
    empty = np.transpose(np.isneginf(e_lse), (0, 2, 1))  # [B, T, H]
    assert np.all(out[empty] == 0.0)
    live = live_query_count(e_lse, q_mask)
    np.testing.assert_allclose(colsum.sum(-1), live, rtol=1e-4, atol=1e-4, err_msg="colsum total")


# ------------------------------------------------------------------------------------------
# Cases.


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    b: int
    t: int
    h: int
    s: int
    d: int
    bias: str = "per_key"  # none | per_key | dense | dense_broadcast | one_d | b1s
    mask_block: bool = False  # keys 16..31 all -inf (a whole 16-key block)
    empty_head: bool = False  # every key of (b=B-1, h=0) is -inf
    empty_rows: bool = False  # dense bias: a few query rows all -inf
    q_mask: bool = False
    q_gain: float = 1.0
    scale: float | None = None
    blocks: BlockSizes = SMALL


CASES = [
    Case("s_below_one_block", 1, 5, 1, 7, 16, bias="none"),
    Case("ragged_multi_block", 2, 37, 3, 50, 32, q_mask=True),
    Case("masked_key_block", 1, 20, 2, 48, 16, mask_block=True),
    Case("empty_head_rows", 2, 9, 2, 20, 16, empty_head=True, q_mask=True, scale=0.3),
    Case("dense_bias", 2, 19, 2, 23, 16, bias="dense", empty_rows=True, q_mask=True),
    Case("dense_broadcast", 1, 21, 2, 40, 16, bias="dense_broadcast"),
    Case("bias_one_d", 2, 17, 2, 33, 16, bias="one_d"),
    Case("bias_b1s", 2, 17, 2, 33, 16, bias="b1s", mask_block=True),
    Case("large_logits", 1, 24, 2, 40, 16, q_gain=6.0),
    Case("head_dim_40_mixed_blocks", 2, 33, 2, 70, 40, q_mask=True,
         blocks=BlockSizes(block_q=32, block_k=16, block_q_colsum=16, block_k_colsum=32)),
]
DTYPE_CASES = ["ragged_multi_block", "dense_bias"]


def make_inputs(case: Case, dtype, seed: int = 0):
    rng = np.random.default_rng(seed)
    b, t, h, s, d = case.b, case.t, case.h, case.s, case.d
    q = jnp.asarray(case.q_gain * rng.standard_normal((b, t, h, d)), dtype)
    k = jnp.asarray(rng.standard_normal((b, s, h, d)), dtype)
    v = jnp.asarray(rng.standard_normal((b, s, h, d)), dtype)
    counts = rng.integers(1, 50, size=(b, h, s))
    per_key = np.log(counts).astype(np.float32)  # log n: 0 for plain tokens, > 0 for merged ones
    per_key[rng.random((b, h, s)) < 0.15] = -np.inf  # empty slots
    if case.mask_block:
        per_key[:, :, 16:32] = -np.inf
    if case.empty_head:
        per_key[-1, 0, :] = -np.inf
    bias = {
        "none": None,
        "per_key": per_key,
        "one_d": per_key[0, 0],
        "b1s": per_key[:, :1],
        "dense": None,
        "dense_broadcast": None,
    }[case.bias]
    if case.bias in ("dense", "dense_broadcast"):
        shape = (b, h, t, s) if case.bias == "dense" else (1, 1, t, s)
        dense = rng.standard_normal(shape).astype(np.float32)
        dense[rng.random(shape) < 0.2] = -np.inf
        if case.empty_rows:
            dense[0, -1, 3, :] = -np.inf
            dense[-1, 0, t - 1, :] = -np.inf
        bias = dense
    q_mask = (rng.random((b, t)) > 0.3) if case.q_mask else None
    if bias is not None:
        bias = jnp.asarray(bias)
    if q_mask is not None:
        q_mask = jnp.asarray(q_mask)
    return q, k, v, bias, q_mask


def run_case(case: Case, dtype):
    q, k, v, bias, q_mask = make_inputs(case, dtype)
    result = biased_attention(q, k, v, bias, scale=case.scale, q_mask=q_mask,
                              block_sizes=case.blocks, interpret=INTERPRET)
    scale = case.scale if case.scale is not None else 1.0 / math.sqrt(case.d)
    expected = numpy_reference(q, k, v, bias, scale, q_mask)
    assert result[0].dtype == dtype and result[0].shape == q.shape
    assert result[1].dtype == jnp.float32 and result[1].shape == (case.b, case.h, case.t)
    assert result[2].dtype == jnp.float32 and result[2].shape == (case.b, case.h, case.s)
    assert_matches(result, expected, jnp.dtype(dtype).name, q_mask)
    return (q, k, v, bias, q_mask), result, expected


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_kernel_float32_matches_oracle(case):
    (q, k, v, bias, _), result, expected = run_case(case, jnp.float32)
    # Second opinion for out / lse: jax.nn.dot_product_attention with the same bias, on the
    # rows it can handle (at least one finite logit; it returns NaN on empty rows).
    dpa_out, dpa_lse = dot_product_attention_second_opinion(q, k, v, bias, scale=case.scale)
    live = np.isfinite(expected[1])  # [B, H, T]
    np.testing.assert_allclose(np.asarray(result[1])[live], np.asarray(dpa_lse)[live], atol=1e-4)
    live_bth = np.transpose(live, (0, 2, 1))
    np.testing.assert_allclose(np.asarray(result[0])[live_bth], np.asarray(dpa_out)[live_bth],
                               atol=1e-4)


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float16], ids=["bfloat16", "float16"])
@pytest.mark.parametrize("name", DTYPE_CASES)
def test_kernel_half_precision_matches_oracle(name, dtype):
    case = next(c for c in CASES if c.name == name)
    run_case(case, dtype)


def test_empty_rows_are_exact():
    case = next(c for c in CASES if c.name == "empty_head_rows")
    _, (out, lse, colsum), _ = run_case(case, jnp.float32)
    assert np.all(np.asarray(lse)[-1, 0] == -np.inf)
    assert np.all(np.asarray(out)[-1, :, 0] == 0.0)
    assert np.all(np.asarray(colsum)[-1, 0] == 0.0)


@hypothesis.settings(max_examples=4, deadline=None, derandomize=True,
                     suppress_health_check=list(hypothesis.HealthCheck))
@hypothesis.given(
    b=st.integers(1, 2), t=st.integers(1, 40), h=st.integers(1, 3), s=st.integers(1, 70),
    d=st.sampled_from([8, 16, 24, 64]), bias=st.sampled_from(["none", "per_key", "dense"]),
    q_mask=st.booleans(), seed=st.integers(0, 2**16),
)
def test_kernel_sampled_shapes(b, t, h, s, d, bias, q_mask, seed):
    case = Case("sampled", b, t, h, s, d, bias=bias, q_mask=q_mask)
    q, k, v, bias_arr, mask = make_inputs(case, jnp.float32, seed)
    result = biased_attention(q, k, v, bias_arr, q_mask=mask, block_sizes=SMALL, interpret=INTERPRET)
    assert_matches(result, numpy_reference(q, k, v, bias_arr, 1.0 / math.sqrt(d), mask), "float32", mask)


def test_without_colsum_and_default_blocks():
    case = next(c for c in CASES if c.name == "ragged_multi_block")
    q, k, v, bias, q_mask = make_inputs(case, jnp.float32)
    out, lse, colsum = biased_attention(q, k, v, bias, q_mask=q_mask, return_colsum=False,
                                        interpret=INTERPRET)
    assert colsum is None
    e_out, e_lse, _ = numpy_reference(q, k, v, bias, 1.0 / math.sqrt(case.d), q_mask)
    np.testing.assert_allclose(np.asarray(out), e_out, atol=2e-5, rtol=2e-5)
    np.testing.assert_allclose(np.asarray(lse), e_lse, atol=2e-5, rtol=1e-6)


def test_jnp_reference_matches_numpy_oracle():
    for case in (CASES[1], CASES[3], CASES[4]):
        q, k, v, bias, q_mask = make_inputs(case, jnp.float32)
        scale = case.scale if case.scale is not None else 1.0 / math.sqrt(case.d)
        result = biased_attention_reference(q, k, v, bias, scale=case.scale, q_mask=q_mask)
        assert_matches(result, numpy_reference(q, k, v, bias, scale, q_mask), "float32", q_mask)


# ------------------------------------------------------------------------------------------
# Triton lowering: the kernels must lower to Triton IR for CUDA even on a CPU-only machine.


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16, jnp.float16],
                         ids=["float32", "bfloat16", "float16"])
@pytest.mark.parametrize("dense", [False, True], ids=["per_key", "dense"])
def test_kernels_lower_to_triton_for_cuda(dtype, dense):
    """Catches ops or shapes the Triton lowering rejects (e.g. non-power-of-two tiles).

    With jaxlib <= 0.10.2 lowering only emits Triton IR, so this runs on a CPU-only machine;
    on a GPU machine it also compiles the kernels.
    """
    b, t, h, s, d = 1, 4 * 37, 2, 9 * 37, 64  # ragged, like 4 x 1041 queries
    q = jax.ShapeDtypeStruct((b, t, h, d), dtype)
    kv = jax.ShapeDtypeStruct((b, s, h, d), dtype)
    bias = jax.ShapeDtypeStruct((b, h, t, s) if dense else (b, h, s), jnp.float32)
    mask = jax.ShapeDtypeStruct((b, t), jnp.bool_)
    fn = jax.jit(lambda q, k, v, bias, m: biased_attention(q, k, v, bias, q_mask=m))
    text = fn.trace(q, kv, kv, bias, mask).lower(lowering_platforms=("cuda",)).as_text()
    names = re.findall(r'name = "(stac_biased_attention_\w+)"', text)
    assert sorted(names) == ["stac_biased_attention_colsum", "stac_biased_attention_fwd"]


# ------------------------------------------------------------------------------------------
# Bad input: clear errors, raised before the kernel is traced.


@pytest.fixture
def no_kernel(monkeypatch):
    calls = []
    monkeypatch.setattr(kernel_module, "_biased_attention", lambda *a, **kw: calls.append(1))
    yield
    assert not calls, "the kernel ran despite bad input"


def _arrays(b=1, t=4, h=2, s=6, d=16, dtype=jnp.float32):
    q = jnp.zeros((b, t, h, d), dtype)
    kv = jnp.zeros((b, s, h, d), dtype)
    return q, kv, kv, jnp.zeros((b, h, s), jnp.float32)


@pytest.mark.parametrize("mutate, error, match", [
    (lambda q, k, v, bias: (q[0], k, v, bias), ValueError, "q must have rank 4"),
    (lambda q, k, v, bias: (q, k[..., None], v, bias), ValueError, "k must have rank 4"),
    (lambda q, k, v, bias: (q, k[:, :, :1], v[:, :, :1], bias), ValueError, "head mismatch"),
    (lambda q, k, v, bias: (q, k[..., :8], v[..., :8], bias), ValueError, "head-dim mismatch"),
    (lambda q, k, v, bias: (q, k, v[:, :3], bias), ValueError, "k and v must have the same shape"),
    (lambda q, k, v, bias: (q, jnp.concatenate([k, k]), jnp.concatenate([v, v]), bias),
     ValueError, "batch mismatch"),
    (lambda q, k, v, bias: (q.astype(jnp.int32), k, v, bias), TypeError, "q has dtype int32"),
    (lambda q, k, v, bias: (q, k.astype(jnp.bool_), v, bias), TypeError, "k has dtype bool"),
    (lambda q, k, v, bias: (q, k, v.astype(jnp.bfloat16), bias), TypeError, "share one dtype"),
    (lambda q, k, v, bias: (q.tolist(), k, v, bias), TypeError, "q must be an array"),
    (lambda q, k, v, bias: (q, k, v, bias[:, :, :5]), ValueError, "does not broadcast"),
    (lambda q, k, v, bias: (q, k, v, bias.astype(jnp.int32)), TypeError, "bias must be floating"),
    (lambda q, k, v, bias: (q, k, v, bias[None, None]), ValueError, "rank <= 4"),
])
def test_bad_inputs_raise_before_kernel(no_kernel, mutate, error, match):
    args = mutate(*_arrays())
    with pytest.raises(error, match=match):
        biased_attention(*args, interpret=True)


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(q_mask=jnp.ones((1, 5), bool)), ValueError, "q_mask must have shape"),
    (dict(q_mask=jnp.ones((1, 4), jnp.complex64)), TypeError, "q_mask must be bool or real"),
    (dict(scale=-1.0), ValueError, "scale must be finite and > 0"),
    (dict(scale=float("nan")), ValueError, "scale must be finite"),
    (dict(scale="0.1"), TypeError, "scale must be a real number"),
    (dict(block_sizes=(16, 16)), TypeError, "block_sizes must be a BlockSizes"),
    (dict(interpret="yes"), TypeError, "interpret must be a bool"),
])
def test_bad_options_raise_before_kernel(no_kernel, kwargs, error, match):
    kwargs.setdefault("interpret", True)
    with pytest.raises(error, match=match):
        biased_attention(*_arrays(), **kwargs)


def test_traced_scale_is_rejected(no_kernel):
    q, k, v, bias = _arrays()
    with pytest.raises(TypeError, match="static Python number"):
        jax.jit(lambda sc: biased_attention(q, k, v, bias, scale=sc, interpret=True))(0.5)


@pytest.mark.parametrize("kwargs, match", [
    (dict(block_q=48), "power of two"),
    (dict(block_k_colsum=8), "power of two >= 16"),
    (dict(num_warps=0), "positive int"),
])
def test_block_sizes_are_validated(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BlockSizes(**kwargs)


def test_block_sizes_shrink_to_problem():
    fitted = BlockSizes(block_q=128, block_k=128, block_q_colsum=64, block_k_colsum=128).fitted(5, 40)
    assert (fitted.block_q, fitted.block_k, fitted.block_q_colsum, fitted.block_k_colsum) == (16, 64, 16, 64)
