"""`stac_jax.attention`: the dispatcher and the (query-chunked) XLA path."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pallas_kernels.biased_attention_kernel as kernel_module
from pallas_kernels import _backend
from stac_jax import attention
from stac_jax.attention import AttentionImpl, biased_attention, resolve_impl, xla_biased_attention
from test_biased_attention import CASES, SMALL, assert_matches, make_inputs, numpy_reference


def _case(name):
    return next(c for c in CASES if c.name == name)


def _scale(case):
    return case.scale if case.scale is not None else 1.0 / math.sqrt(case.d)


@pytest.mark.parametrize("name", ["ragged_multi_block", "empty_head_rows", "dense_bias"])
@pytest.mark.parametrize("query_chunk", [None, 8, 16, 1000])
def test_xla_path_matches_oracle(name, query_chunk):
    case = _case(name)
    q, k, v, bias, q_mask = make_inputs(case, jnp.float32)
    result = xla_biased_attention(q, k, v, bias, scale=case.scale, q_mask=q_mask,
                                  query_chunk=query_chunk)
    assert_matches(result, numpy_reference(q, k, v, bias, _scale(case), q_mask), "float32", q_mask)


def test_xla_path_bfloat16_chunked():
    case = _case("dense_bias")
    q, k, v, bias, q_mask = make_inputs(case, jnp.bfloat16)
    result = xla_biased_attention(q, k, v, bias, q_mask=q_mask, query_chunk=8)
    assert result[0].dtype == jnp.bfloat16
    assert_matches(result, numpy_reference(q, k, v, bias, _scale(case), q_mask), "bfloat16", q_mask)


def test_xla_path_without_colsum():
    case = _case("ragged_multi_block")
    q, k, v, bias, q_mask = make_inputs(case, jnp.float32)
    out, lse, colsum = xla_biased_attention(q, k, v, bias, q_mask=q_mask, return_colsum=False,
                                            query_chunk=16)
    assert colsum is None
    e_out, e_lse, _ = numpy_reference(q, k, v, bias, _scale(case), q_mask)
    np.testing.assert_allclose(np.asarray(out), e_out, atol=2e-5, rtol=2e-5)
    np.testing.assert_allclose(np.asarray(lse), e_lse, atol=2e-5, rtol=1e-6)


@pytest.mark.parametrize("query_chunk", [0, -3, 2.5, True])
def test_xla_path_rejects_bad_query_chunk(query_chunk):
    q, k, v, bias, _ = make_inputs(_case("s_below_one_block"), jnp.float32)
    with pytest.raises(ValueError, match="query_chunk"):
        xla_biased_attention(q, k, v, bias, query_chunk=query_chunk)


def test_resolve_impl_follows_default_backend(monkeypatch):
    monkeypatch.setattr(_backend.jax, "default_backend", lambda: "cpu")
    assert resolve_impl(AttentionImpl.AUTO) is AttentionImpl.XLA
    assert resolve_impl(AttentionImpl.XLA) is AttentionImpl.XLA
    assert resolve_impl(AttentionImpl.PALLAS_INTERPRET) is AttentionImpl.PALLAS_INTERPRET
    with pytest.raises(ValueError, match="needs a GPU"):
        resolve_impl(AttentionImpl.PALLAS)
    monkeypatch.setattr(_backend.jax, "default_backend", lambda: "gpu")
    assert resolve_impl(AttentionImpl.AUTO) is AttentionImpl.PALLAS
    assert resolve_impl(AttentionImpl.PALLAS) is AttentionImpl.PALLAS
    assert resolve_impl(AttentionImpl.XLA) is AttentionImpl.XLA
    monkeypatch.setattr(_backend.jax, "default_backend", lambda: "tpu")
    assert resolve_impl(AttentionImpl.AUTO) is AttentionImpl.XLA


@pytest.mark.parametrize("impl", ["xla", "pallas", None])
def test_impl_must_be_the_enum(impl):
    q, k, v, bias, _ = make_inputs(_case("s_below_one_block"), jnp.float32)
    with pytest.raises(TypeError, match="AttentionImpl"):
        biased_attention(q, k, v, bias, impl=impl)


def test_auto_routes_to_the_right_implementation(monkeypatch):
    """AUTO sends work to the XLA path on CPU and to the native kernel on GPU."""
    seen = []
    monkeypatch.setattr(attention, "xla_biased_attention", lambda *a, **kw: seen.append(("xla", kw)))
    monkeypatch.setattr(attention, "pallas_biased_attention",
                        lambda *a, **kw: seen.append(("pallas", kw)))
    q, k, v, bias, _ = make_inputs(_case("s_below_one_block"), jnp.float32)
    monkeypatch.setattr(_backend.jax, "default_backend", lambda: "cpu")
    biased_attention(q, k, v, bias)
    monkeypatch.setattr(_backend.jax, "default_backend", lambda: "gpu")
    biased_attention(q, k, v, bias, block_sizes=SMALL)
    biased_attention(q, k, v, bias, impl=AttentionImpl.PALLAS_INTERPRET)
    assert [name for name, _ in seen] == ["xla", "pallas", "pallas"]
    assert seen[1][1]["interpret"] is False and seen[1][1]["block_sizes"] is SMALL
    assert seen[2][1]["interpret"] is True


def test_dispatcher_pallas_interpret_matches_xla_inside_jit():
    """Both implementations, called through the one entry point under jit, agree."""
    case = _case("ragged_multi_block")
    q, k, v, bias, q_mask = make_inputs(case, jnp.float32)

    def run(impl):
        fn = jax.jit(lambda q, k, v, bias, m: biased_attention(
            q, k, v, bias, q_mask=m, impl=impl, block_sizes=SMALL, query_chunk=16))
        return fn(q, k, v, bias, q_mask)

    xla = run(AttentionImpl.XLA)
    pallas = run(AttentionImpl.PALLAS_INTERPRET)
    for a, b in zip(xla, pallas):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-5, rtol=2e-5)
    expected = numpy_reference(q, k, v, bias, _scale(case), q_mask)
    assert_matches(pallas, expected, "float32", q_mask)


def test_dispatcher_validates_before_running(monkeypatch):
    calls = []
    monkeypatch.setattr(kernel_module, "_biased_attention", lambda *a, **kw: calls.append(1))
    q = jnp.zeros((1, 4, 2, 16))
    kv = jnp.zeros((1, 6, 3, 16))
    for impl in (AttentionImpl.XLA, AttentionImpl.PALLAS_INTERPRET):
        with pytest.raises(ValueError, match="head mismatch"):
            biased_attention(q, kv, kv, None, impl=impl)
    assert not calls
