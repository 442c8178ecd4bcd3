"""Retrieval: neighbour voxels vs brute force, budgeted gather vs the plain reference."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stac_jax.cache import retrieval as rt
from stac_jax.cache import voxel as vx
from tests.stac_reference import (
    MergeRef,
    morton_encode_ref,
    neighbor_voxels_ref,
    retrieve_ref,
)

L, H, V, G, E, D = 2, 3, 48, 2, 3, 4


@pytest.fixture(autouse=True)
def _strict_jax():
    with jax.numpy_dtype_promotion("strict"), jax.numpy_rank_promotion("raise"):
        yield


def _table(rng, n_voxels=40):
    """A store whose table holds `n_voxels` voxels near the origin and at the 10-bit edges."""
    specials = [[511, 511, 511], [-512, 0, 0], [510, 511, 511], [511, -512, 3], [0, 0, 0], [1, 0, 0]]
    rows = specials + rng.integers(-4, 5, (200, 3)).tolist()
    ijk = np.array(list(dict.fromkeys(map(tuple, rows)))[:n_voxels], np.int32)  # distinct
    rng.shuffle(ijk)
    code = morton_encode_ref(ijk)
    store = vx.init_voxel_store(L, H, V, G, E, D, jnp.float32)
    store, slot = vx.assign_slots(store, jnp.asarray(code), jnp.ones((len(code),), bool))
    slot_ijk = np.zeros((V, 3), np.int32)
    slot_ijk[np.asarray(slot)] = ijk
    return store, slot_ijk, len(code)


def test_ball_offsets():
    for r, n in [(0, 1), (1, 7), (2, 33), (3, 123)]:
        o = rt.ball_offsets(r)
        assert o.shape == (n, 3)
        assert np.all(np.sum(o * o, axis=1) <= r * r)
        assert len(np.unique(o, axis=0)) == n


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("radius", [0, 1, 2, 3])
def test_neighbor_voxels_matches_brute_force(seed, radius):
    rng = np.random.default_rng(seed)
    store, slot_ijk, n_used = _table(rng)
    M = 24
    q = rng.integers(-7, 8, (M, 3)).astype(np.int32)
    q[3:12] = slot_ijk[rng.integers(0, n_used, 9)] + rng.integers(-2, 3, (9, 3))  # near voxels
    q[:3] = [[511, 510, 511], [-512, 1, 0], [2000, 0, 0]]  # near the edges / far outside
    q_valid = rng.random(M) < 0.5
    q[3:5] = slot_ijk[rng.integers(0, n_used, 2)]  # exact hits
    q_valid[:5] = True
    sel = rt.neighbor_voxels(store, jnp.asarray(q), jnp.asarray(q_valid), radius_voxels=radius)
    want = neighbor_voxels_ref(slot_ijk, n_used, V, q, q_valid, radius)
    np.testing.assert_array_equal(sel, want)
    assert want.any()


def test_neighbor_voxels_by_hand():
    store = vx.init_voxel_store(1, 1, 8, 2, 2, 4, jnp.float32)
    ijk = np.array([[0, 0, 0], [2, 0, 0], [1, 1, 1], [2, 1, 0], [3, 0, 0]], np.int32)
    store, slot = vx.assign_slots(store, jnp.asarray(morton_encode_ref(ijk)), jnp.ones((5,), bool))
    sel = rt.neighbor_voxels(store, jnp.array([[0, 0, 0]], jnp.int32), jnp.array([True]))
    # |(2,0,0)| = 2 in, |(1,1,1)| = 1.73 in, |(2,1,0)| = 2.24 out, |(3,0,0)| = 3 out.
    np.testing.assert_array_equal(np.asarray(sel)[np.asarray(slot)], [True, True, True, False, False])
    none = rt.neighbor_voxels(store, jnp.array([[0, 0, 0]], jnp.int32), jnp.array([False]))
    assert not bool(none.any())


def _random_store(rng):
    """Random contents: integer Z and scores (ties), E a prefix, some voxels empty."""
    store, _, n_used = _table(rng)
    a = {
        "g_k": rng.normal(size=(L, H, V, G, D)), "g_v": rng.normal(size=(L, H, V, G, D)),
        "g_z": rng.integers(1, 4, (L, H, V, G)), "g_n": rng.integers(1, 6, (L, H, V, G)),
        "g_score": rng.random((L, H, V, G)), "g_valid": rng.random((L, H, V, G)) < 0.5,
        "e_k": rng.normal(size=(L, H, V, E, D)), "e_v": rng.normal(size=(L, H, V, E, D)),
        "e_score": rng.integers(0, 3, (L, H, V, E)),
    }
    a["e_valid"] = np.arange(E) < rng.integers(0, E, (L, H, V))[..., None]
    a = {n: (x if x.dtype == bool else x.astype(np.float32)) for n, x in a.items()}
    store = store._replace(**{n: jnp.asarray(x) for n, x in a.items()})
    return store, a


# Over budget, in between, under budget (R > V*G and R > V*E).
@pytest.mark.parametrize("R,count_bias", [(6, True), (40, False), (300, True)])
@pytest.mark.parametrize("seed", range(2))
def test_retrieve_matches_reference(R, count_bias, seed):
    rng = np.random.default_rng(10 + seed)
    store, a = _random_store(rng)
    selected = rng.random(V) < 0.6
    k, v, bias, valid, n = rt.retrieve(store, jnp.asarray(selected), R, count_bias=count_bias)
    k_r, v_r, bias_r, valid_r, n_r = retrieve_ref(a, selected, R, count_bias=count_bias)
    assert k.shape == (L, H, R, D) and bias.dtype == jnp.float32
    np.testing.assert_array_equal(valid, valid_r)
    np.testing.assert_array_equal(k, k_r)
    np.testing.assert_array_equal(v, v_r)
    np.testing.assert_allclose(bias, bias_r, rtol=1e-6)
    assert int(n) == n_r
    n_sel = (a["g_valid"] & selected[:, None]).sum((-1, -2)) + (a["e_valid"] & selected[:, None]).sum((-1, -2))
    np.testing.assert_array_equal(np.asarray(valid).sum(-1), np.minimum(n_sel, R))


def test_retrieve_by_hand_ranking():
    store = vx.init_voxel_store(1, 1, 3, 2, 2, 1, jnp.float32)
    store = store._replace(
        g_k=jnp.arange(6, dtype=jnp.float32).reshape(1, 1, 3, 2, 1),
        g_z=jnp.array([[[[1.0, 5.0], [5.0, 2.0], [9.0, 9.0]]]]),
        g_n=jnp.array([[[[1.0, 4.0], [2.0, 2.0], [8.0, 8.0]]]]),
        g_valid=jnp.array([[[[True, True], [True, False], [True, True]]]]),
        e_k=10 + jnp.arange(6, dtype=jnp.float32).reshape(1, 1, 3, 2, 1),
        e_score=jnp.array([[[[0.5, 0.7], [0.7, 0.0], [9.0, 9.0]]]]),
        e_valid=jnp.array([[[[True, True], [True, False], [True, True]]]]),
    )
    selected = jnp.array([True, True, False])
    k, _, bias, valid, n = rt.retrieve(store, selected, 6)
    # G by Z desc (tie 5 vs 5 -> lower slot first), then E by score desc (tie -> lower slot).
    np.testing.assert_array_equal(k[0, 0, :, 0], [1, 2, 0, 11, 12, 10])
    np.testing.assert_allclose(bias[0, 0], np.log([4, 2, 1, 1, 1, 1]) * [1, 1, 1, 0, 0, 0])
    assert bool(valid.all()) and int(n) == 6
    k, _, bias, valid, n = rt.retrieve(store, selected, 8)
    np.testing.assert_array_equal(valid[0, 0], [True] * 6 + [False] * 2)
    assert np.all(np.isneginf(np.asarray(bias[0, 0, 6:]))) and np.all(np.asarray(k[0, 0, 6:]) == 0)
    k, _, _, _, n = rt.retrieve(store, selected, 2)
    np.testing.assert_array_equal(k[0, 0, :, 0], [1, 2])
    assert int(n) == 2


def test_retrieve_after_merging_pipeline():
    """voxelize -> assign_slots -> merge_tokens -> neighbor_voxels -> retrieve, vs the reference."""
    rng = np.random.default_rng(4)
    N = 30
    xyz = rng.uniform(-0.2, 0.2, (N, 3)).astype(np.float32)
    ijk, code, has = vx.voxelize(jnp.asarray(xyz), jnp.ones((N,), bool), 0.05)
    store = vx.init_voxel_store(L, H, V, G, E, D, jnp.float32)
    store, slot = vx.assign_slots(store, code, has)
    slot = np.broadcast_to(np.asarray(slot), (L, H, N)).copy()
    slot[0, 1, ::3] = -1  # per-head evictions differ
    k = rng.normal(size=(L, H, N, D)).astype(np.float32)
    v = rng.normal(size=(L, H, N, D)).astype(np.float32)
    score = rng.random((L, H, N)).astype(np.float32)
    store = vx.merge_tokens(store, jnp.asarray(slot), jnp.asarray(k), jnp.asarray(v),
                            jnp.asarray(score), lam=0.2)
    ref = MergeRef(L, H, V, G, E, D)
    ref.merge(slot, k, v, score, 0.2)
    sel = rt.neighbor_voxels(store, ijk[:5], has[:5], radius_voxels=2)
    got = rt.retrieve(store, sel, 25)
    want = retrieve_ref(ref.to_arrays(), np.asarray(sel), 25)
    np.testing.assert_array_equal(got[3], want[3])
    for g, w in zip(got[:3], want[:3]):
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)
    assert int(got[4]) == want[4] > 0


@pytest.mark.parametrize("dtype", [jnp.float16, jnp.bfloat16], ids=["float16", "bfloat16"])
def test_retrieve_from_a_16_bit_store_equals_the_rounded_float32_one(dtype):
    """A 16-bit store holds K/V as uint16 bits; retrieval gives them back as `value_dtype`, equal to a float32
    store fed the same (rounded) tokens."""
    rng = np.random.default_rng(6)
    N = 30
    xyz = rng.uniform(-0.2, 0.2, (N, 3)).astype(np.float32)
    ijk, code, has = vx.voxelize(jnp.asarray(xyz), jnp.ones((N,), bool), 0.05)
    got = {}
    k = jnp.asarray(rng.normal(size=(L, H, N, D)), dtype)
    v = jnp.asarray(rng.normal(size=(L, H, N, D)), dtype)
    score = jnp.asarray(rng.random((L, H, N)), jnp.float32)
    for name, store_dtype in (("bits", dtype), ("f32", jnp.float32)):
        store = vx.init_voxel_store(L, H, V, G, E, D, store_dtype)
        store, slot = vx.assign_slots(store, code, has)
        slots = jnp.broadcast_to(slot, (L, H, N))
        toks = (k, v) if name == "bits" else (k.astype(jnp.float32), v.astype(jnp.float32))
        store = vx.merge_tokens(store, slots, *toks, score, lam=0.2)
        sel = rt.neighbor_voxels(store, ijk[:5], has[:5], radius_voxels=2)
        got[name] = rt.retrieve(store, sel, 25, value_dtype=dtype if name == "bits" else None)
        if name == "bits":
            assert store.g_k.dtype == jnp.uint16
            with pytest.raises(TypeError, match="value_dtype"):
                rt.retrieve(store, sel, 25)
    assert got["bits"][0].dtype == dtype and got["f32"][0].dtype == jnp.float32
    np.testing.assert_array_equal(got["bits"][3], got["f32"][3])
    assert int(got["bits"][4]) == int(got["f32"][4]) > 0
    for a, b in zip(got["bits"][:2], got["f32"][:2]):  # merged in float32 either way, rounded once when stored
        tol = 2e-2 if dtype == jnp.bfloat16 else 2e-3
        np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b), rtol=tol, atol=tol)


def test_retrieval_rejects_bad_input():
    store = vx.init_voxel_store(L, H, V, G, E, D, jnp.float32)
    sel = jnp.ones((V,), bool)
    with pytest.raises(ValueError, match="R must be"):
        rt.retrieve(store, sel, 0)
    with pytest.raises(TypeError, match="R must be"):
        rt.retrieve(store, sel, 4.0)
    with pytest.raises(ValueError, match="selected"):
        rt.retrieve(store, jnp.ones((V + 1,), bool), 4)
    with pytest.raises(TypeError, match="count_bias"):
        rt.retrieve(store, sel, 4, count_bias=1)
    with pytest.raises(ValueError, match="query_ijk"):
        rt.neighbor_voxels(store, jnp.zeros((3, 2), jnp.int32), jnp.ones((3,), bool))
    with pytest.raises(ValueError, match="radius"):
        rt.neighbor_voxels(store, jnp.zeros((3, 3), jnp.int32), jnp.ones((3,), bool), -1)
    with pytest.raises(TypeError, match="query_ijk"):
        rt.neighbor_voxels(store, jnp.zeros((3, 3)), jnp.ones((3,), bool))


def test_retrieval_compiles_once():
    rng = np.random.default_rng(5)
    before = dict(rt.TRACE_COUNTS)
    for i in range(3):
        store, _ = _random_store(rng)
        q = jnp.asarray(rng.integers(-5, 6, (10, 3)).astype(np.int32))
        sel = rt.neighbor_voxels(store, q, jnp.asarray(rng.random(10) < 0.5))
        rt.retrieve(store, sel, 17)
        if i == 0:
            first = dict(rt.TRACE_COUNTS)
    for name in ("neighbor_slots", "retrieve"):
        assert first[name] - before.get(name, 0) <= 1
        assert rt.TRACE_COUNTS[name] == first[name], name


def test_vmap_over_streams_equals_per_stream_calls():
    rng = np.random.default_rng(6)
    stores = [_random_store(rng)[0] for _ in range(2)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *stores)
    q = jnp.asarray(rng.integers(-5, 6, (2, 10, 3)).astype(np.int32))
    q_valid = jnp.asarray(rng.random((2, 10)) < 0.7)
    sel = jax.vmap(rt.neighbor_voxels)(batch, q, q_valid)
    out = jax.vmap(lambda s, x: rt.retrieve(s, x, 17))(batch, sel)
    for b in range(2):
        one_sel = rt.neighbor_voxels(stores[b], q[b], q_valid[b])
        np.testing.assert_array_equal(sel[b], one_sel)
        for x, y in zip(rt.retrieve(stores[b], one_sel, 17), out):
            np.testing.assert_array_equal(x, y[b])
