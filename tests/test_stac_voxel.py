"""Voxel store: Morton codes, voxelization, the slot table and online merging vs the reference."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from stac_jax.cache import voxel as vx
from stac_jax.cache.voxel import MergeWeighting
from tests.stac_reference import (
    MergeRef,
    TableRef,
    morton_decode_ref,
    morton_encode_ref,
    voxelize_ref,
)

MERGE_FIELDS = ("g_k", "g_v", "g_z", "g_n", "g_score", "g_valid", "e_k", "e_v", "e_score", "e_valid")


@pytest.fixture(autouse=True)
def _strict_jax():
    with jax.numpy_dtype_promotion("strict"), jax.numpy_rank_promotion("raise"):
        yield


def store_arrays(store, value_dtype=None):
    """The merge fields as numpy; K/V as float32 values (a 16-bit store holds their bits: give its dtype)."""
    def kv(x):
        x = np.asarray(x)
        if x.dtype == np.uint16:
            assert value_dtype is not None, "a store of 16-bit K/V needs its value dtype"
            x = x.view(value_dtype)
        return x.astype(np.float32)
    return {name: kv(getattr(store, name)) if name in ("g_k", "g_v", "e_k", "e_v") else np.asarray(getattr(store, name))
            for name in MERGE_FIELDS}


def assert_matches(store, ref: MergeRef, rtol=1e-5, atol=1e-6, value_dtype=None):
    got = store_arrays(store, value_dtype)
    want = ref.to_arrays()
    np.testing.assert_array_equal(got["g_valid"], want["g_valid"], err_msg="g_valid")
    np.testing.assert_array_equal(got["e_valid"], want["e_valid"], err_msg="e_valid")
    for name in MERGE_FIELDS:
        if name.endswith("valid"):
            continue
        mask = got["g_valid"] if name.startswith("g") else got["e_valid"]
        mask = np.broadcast_to(mask[..., None] if got[name].ndim == 5 else mask, got[name].shape)
        np.testing.assert_allclose(got[name][mask], want[name][mask], rtol=rtol, atol=atol,
                                   err_msg=name)


# ----------------------------------------------------------------------------------------------
# Morton codes and voxelization
# ----------------------------------------------------------------------------------------------


def test_morton_bit_layout():
    ijk = jnp.array([[-512, -512, -512], [-511, -512, -512], [-512, -511, -512],
                     [-512, -512, -511], [-510, -512, -512], [511, 511, 511]], jnp.int32)
    np.testing.assert_array_equal(vx.morton_encode(ijk), [0, 1, 2, 4, 8, 2**30 - 1])


def test_morton_matches_reference_and_roundtrips():
    rng = np.random.default_rng(0)
    ijk = rng.integers(-512, 512, (500, 3)).astype(np.int32)
    ijk[:4] = [[-512, 511, 0], [511, -512, -1], [0, 0, 0], [-1, -1, -1]]
    code = np.asarray(vx.morton_encode(jnp.asarray(ijk)))
    np.testing.assert_array_equal(code, morton_encode_ref(ijk))
    assert code.min() >= 0 and code.max() < 2**30
    np.testing.assert_array_equal(vx.morton_decode(jnp.asarray(code)), ijk)
    np.testing.assert_array_equal(morton_decode_ref(code), ijk)
    assert len(np.unique(code)) == len(np.unique(ijk, axis=0))


def test_morton_out_of_range_has_no_code():
    ijk = jnp.array([[512, 0, 0], [0, -513, 0], [0, 0, 2**20], [5, 5, 5]], jnp.int32)
    np.testing.assert_array_equal(vx.morton_encode(ijk)[:3], [-1, -1, -1])
    assert int(vx.morton_encode(ijk)[3]) >= 0


def test_voxelize_matches_reference():
    rng = np.random.default_rng(1)
    vs = 0.05
    xyz = rng.uniform(-30.0, 30.0, (300, 3)).astype(np.float32)
    xyz[0] = [np.nan, 0, 0]
    xyz[1] = [0, np.inf, 0]
    xyz[2] = [0, 0, -np.inf]
    xyz[3] = [511.5 * vs, 0, 0]    # ijk 511: in range
    xyz[4] = [512.5 * vs, 0, 0]    # 512: out of range
    xyz[5] = [-512 * vs + 1e-4, -0.0, 0]  # -512: in range
    xyz[6] = [1e30, 0, 0]          # huge finite
    valid = rng.random(300) < 0.9
    valid[:7] = True
    ijk, code, has = vx.voxelize(jnp.asarray(xyz), jnp.asarray(valid), vs)
    with np.errstate(over="ignore", invalid="ignore"):
        ijk_r, code_r, has_r = voxelize_ref(xyz, valid, vs)
    np.testing.assert_array_equal(has, has_r)
    np.testing.assert_array_equal(code, code_r)
    np.testing.assert_array_equal(ijk, ijk_r)
    np.testing.assert_array_equal(has[:7], [False, False, False, True, False, True, False])
    assert int(vx.count_no_voxel(jnp.asarray(valid), has)) == int((valid & ~has_r).sum())


def test_voxelize_rejects_bad_input():
    with pytest.raises(ValueError, match="xyz"):
        vx.voxelize(jnp.zeros((4, 2)), jnp.ones((4,), bool), 0.05)
    with pytest.raises(TypeError, match="valid"):
        vx.voxelize(jnp.zeros((4, 3)), jnp.ones((4,), jnp.int32), 0.05)
    with pytest.raises(ValueError, match="voxel_size"):
        vx.voxelize(jnp.zeros((4, 3)), jnp.ones((4,), bool), 0.0)


# ----------------------------------------------------------------------------------------------
# The slot table
# ----------------------------------------------------------------------------------------------


def _check_table(store, table: TableRef):
    codes = np.asarray(store.codes)
    slot_of = np.asarray(store.slot_of)
    n = len(table.slot)
    assert int(store.n_used) == n
    assert np.all(np.diff(codes.astype(np.int64)) > 0) or n <= 1
    np.testing.assert_array_equal(codes[n:], vx.EMPTY_CODE)
    assert dict(zip(codes[:n].tolist(), slot_of[:n].tolist())) == table.slot
    ijk = np.asarray(store.slot_ijk)
    for c, s in table.slot.items():
        np.testing.assert_array_equal(ijk[s], morton_decode_ref([c])[0])


@pytest.mark.parametrize("seed", range(4))
def test_assign_slots_matches_reference(seed):
    rng = np.random.default_rng(seed)
    V, N = 12, 40
    store = vx.init_voxel_store(1, 1, V, 2, 2, 4, jnp.float32)
    table = TableRef(V)
    pool = rng.integers(0, 2**30, 25).astype(np.int32)  # 25 distinct voxels > V: the table fills
    for call in range(5):
        code = pool[rng.integers(0, len(pool), N)]
        code[:3] = code[3]  # duplicates within one call
        has = rng.random(N) < 0.85
        valid = has | (rng.random(N) < 0.5)
        pass_valid = call % 2 == 0
        store, slot = vx.assign_slots(store, jnp.asarray(code), jnp.asarray(has),
                                      valid=jnp.asarray(valid) if pass_valid else None)
        want = table.assign(code, has, valid if pass_valid else None)
        np.testing.assert_array_equal(slot, want)
        assert int(store.dropped) == table.dropped
        _check_table(store, table)
    assert int(store.n_used) == V  # full by now, and dropping
    assert table.dropped > 0


def test_assign_slots_same_code_same_slot_and_full_table_keeps_old_voxels():
    store = vx.init_voxel_store(1, 1, 3, 2, 2, 4, jnp.float32)

    def assign(store, codes, **kw):
        n = len(codes)  # padded to 5 tokens: one compiled shape
        code = jnp.asarray(np.pad(np.asarray(codes, np.int32), (0, 5 - n)))
        has = jnp.arange(5) < n
        store, slot = vx.assign_slots(store, code, has, **kw)
        np.testing.assert_array_equal(slot[n:], -1)
        return store, slot[:n]

    store, s1 = assign(store, [50, 7, 50, 9])
    np.testing.assert_array_equal(s1, [0, 1, 0, 2])  # order of first appearance
    store, s2 = assign(store, [9, 11, 50, 11, 3])
    np.testing.assert_array_equal(s2, [2, -1, 0, -1, -1])
    assert int(store.dropped) == 3 and int(store.n_used) == 3
    # Out-of-range codes are treated as "no voxel" (counted when `valid` says the token exists).
    store, s3 = assign(store, [-5, 2**30], valid=jnp.arange(5) < 2)
    np.testing.assert_array_equal(s3, [-1, -1])
    assert int(store.dropped) == 5


# ----------------------------------------------------------------------------------------------
# Online merging (Algorithm 1) vs the sequential reference
# ----------------------------------------------------------------------------------------------


def _tokens(rng, L, H, N, D, n_dirs, noise, slot_lo, slot_hi, int_scores=False):
    slot = rng.integers(slot_lo, slot_hi, (L, H, N)).astype(np.int32)
    dirs = rng.normal(size=(n_dirs, D)).astype(np.float32)
    k = dirs[rng.integers(0, n_dirs, (L, H, N))] + noise * rng.normal(size=(L, H, N, D))
    v = rng.normal(size=(L, H, N, D))
    if int_scores:
        score = rng.integers(0, 3, (L, H, N))
    else:
        score = rng.random((L, H, N))
    return slot, k.astype(np.float32), v.astype(np.float32), score.astype(np.float32)


def _run(store, ref, slot, k, v, score, lam, weighting, group_block=256):
    store = vx.merge_tokens(store, jnp.asarray(slot), jnp.asarray(k), jnp.asarray(v),
                            jnp.asarray(score), lam=lam, weighting=weighting,
                            group_block=group_block)
    ref.merge(slot, k, v, score, lam, uniform=weighting is MergeWeighting.UNIFORM)
    return store


CASES = {
    # name: (L, H, V, G, E, D, N, n_dirs, noise, slot range, lam, weighting, int scores)
    # "many_voxels" runs in blocks of 5 voxels (several blocks per call); the rest in one block.
    "many_voxels": (2, 3, 16, 3, 4, 8, 48, 4, 0.3, (-1, 14), 0.8, MergeWeighting.COSINE_EXP, False),
    "clustered": (2, 3, 16, 3, 4, 8, 48, 3, 0.15, (-1, 4), 0.9, MergeWeighting.COSINE_EXP, True),
    "collisions_none_merge": (1, 2, 4, 2, 3, 8, 64, 6, 0.5, (0, 2), 2.0, MergeWeighting.COSINE_EXP, False),
    "collisions_all_merge": (1, 2, 4, 2, 3, 8, 64, 6, 0.5, (0, 2), -1.0, MergeWeighting.COSINE_EXP, False),
    "uniform_ties": (1, 2, 4, 2, 3, 8, 64, 2, 0.0, (-1, 3), 0.5, MergeWeighting.UNIFORM, True),
    "uniform_none_merge": (1, 2, 4, 2, 3, 8, 64, 5, 0.4, (0, 3), 2.0, MergeWeighting.UNIFORM, True),
}


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("seed", range(2))
def test_merge_matches_reference(name, seed):
    L, H, V, G, E, D, N, n_dirs, noise, (lo, hi), lam, weighting, int_scores = CASES[name]
    rng = np.random.default_rng(100 + seed)
    store = vx.init_voxel_store(L, H, V, G, E, D, jnp.float32)
    ref = MergeRef(L, H, V, G, E, D)
    for _ in range(3):  # the state carries over between calls
        slot, k, v, score = _tokens(rng, L, H, N, D, n_dirs, noise, lo, hi, int_scores)
        store = _run(store, ref, slot, k, v, score, lam, weighting,
                     group_block=5 if name == "many_voxels" else 256)
        assert_matches(store, ref)
    n_g, n_e = vx.store_occupancy(store)
    assert int(n_g) > 0  # aggregation happened
    if lam == -1.0:
        # Once a voxel has a representative, everything merges: G holds exactly one per voxel.
        assert np.all(np.asarray(store.g_valid).sum(-1) <= 1)
    if lam == 2.0 and name.startswith("collisions"):
        # Nothing merges one-to-one: every token is in E or went through an aggregation.
        g_n = np.asarray(store.g_n)[np.asarray(store.g_valid)]
        assert g_n.sum() + int(n_e) == L * H * 3 * N
        assert np.all(np.asarray(store.g_valid).sum(-1)[..., :2] == G)  # full G: re-merges ran


def test_merge_from_prefilled_state_full_g_and_almost_full_e():
    """Arbitrary starting states: full G, holes in G, E one short of full, empty voxels."""
    L, H, V, G, E, D, N = 2, 3, 16, 3, 4, 8, 48
    rng = np.random.default_rng(7)
    a = {
        "g_k": rng.normal(size=(L, H, V, G, D)), "g_v": rng.normal(size=(L, H, V, G, D)),
        "g_z": rng.integers(1, 4, (L, H, V, G)).astype(np.float32),  # integer Z: ties
        "g_n": rng.integers(1, 9, (L, H, V, G)).astype(np.float32),
        "g_score": rng.random((L, H, V, G)),
        "g_valid": rng.random((L, H, V, G)) < 0.8,
        "e_k": rng.normal(size=(L, H, V, E, D)), "e_v": rng.normal(size=(L, H, V, E, D)),
        "e_score": rng.integers(0, 2, (L, H, V, E)).astype(np.float32),
    }
    e_len = rng.integers(0, E, (L, H, V))
    e_len[:, :, :4] = E - 1
    a["e_valid"] = np.arange(E) < e_len[..., None]
    a["g_valid"][:, :, :3] = True
    a["g_valid"][:, :, 10:12] = False
    a = {n: (x.astype(np.float32) if x.dtype != bool else x) for n, x in a.items()}
    store = vx.init_voxel_store(L, H, V, G, E, D, jnp.float32)._replace(
        **{n: jnp.asarray(x) for n, x in a.items()})
    ref = MergeRef.from_arrays(a)
    for lam in (0.3, 2.0):
        slot, k, v, score = _tokens(rng, L, H, N, D, 4, 0.5, -1, 16, int_scores=True)
        store = _run(store, ref, slot, k, v, score, lam, MergeWeighting.COSINE_EXP)
        assert_matches(store, ref)


@pytest.mark.parametrize("dtype", [jnp.float16, jnp.bfloat16])
def test_merge_low_precision_store_matches_rounded_reference(dtype):
    L, H, V, G, E, D, N = 2, 3, 16, 3, 4, 8, 48
    rng = np.random.default_rng(3)
    np_dtype = ml_dtypes.bfloat16 if dtype == jnp.bfloat16 else np.float16
    store = vx.init_voxel_store(L, H, V, G, E, D, dtype)
    ref = MergeRef(L, H, V, G, E, D, dtype=np_dtype)
    for _ in range(2):
        slot, k, v, score = _tokens(rng, L, H, N, D, 3, 0.2, -1, 6)
        k, v = k.astype(np_dtype), v.astype(np_dtype)
        store = vx.merge_tokens(store, jnp.asarray(slot), jnp.asarray(k), jnp.asarray(v),
                                jnp.asarray(score), lam=0.8)
        ref.merge(slot, k.astype(np.float32), v.astype(np.float32), score, 0.8)
        assert store.g_k.dtype == vx.kv_storage_dtype(dtype) == jnp.uint16  # 16-bit K/V kept as their bits
        tol = 1e-2 if dtype == jnp.bfloat16 else 2e-3
        assert_matches(store, ref, rtol=tol, atol=tol, value_dtype=np_dtype)
    with pytest.raises(TypeError, match="16-bit float"):  # the bits need the tokens' 16-bit dtype to mean values
        vx.merge_tokens(store, jnp.asarray(slot), jnp.asarray(k, jnp.float32), jnp.asarray(v, jnp.float32),
                        jnp.asarray(score), lam=0.8)


def test_merge_ignores_slot_minus_one_and_empty_calls():
    L, H, V, G, E, D, N = 2, 3, 16, 3, 4, 8, 48
    store = vx.init_voxel_store(L, H, V, G, E, D, jnp.float32)
    rng = np.random.default_rng(5)
    _, k, v, score = _tokens(rng, L, H, N, D, 3, 0.2, 0, 1)
    slot = np.full((L, H, N), -1, np.int32)
    slot[0, 0, 5] = 3
    slot[1, 2, 7] = V + 4  # out of range -> ignored too
    out = vx.merge_tokens(store, jnp.asarray(slot), jnp.asarray(k), jnp.asarray(v), jnp.asarray(score))
    n_g, n_e = vx.store_occupancy(out)
    assert (int(n_g), int(n_e)) == (0, 1)  # G empty -> the token is buffered
    np.testing.assert_allclose(out.e_k[0, 0, 3, 0], k[0, 0, 5])
    assert int(out.dropped) == 0  # merge_tokens does not count (assign_slots does)
    empty = vx.merge_tokens(store, jnp.zeros((L, H, 0), jnp.int32), jnp.zeros((L, H, 0, D)),
                            jnp.zeros((L, H, 0, D)), jnp.zeros((L, H, 0)))
    assert int(vx.store_occupancy(empty)[1]) == 0


def test_merge_single_voxel_by_hand():
    """E = 3, G = 2, lam = 2 (never merge): 9 tokens in one voxel -> 3 aggregations, 1 re-merge."""
    L, H, V, G, E, D, N = 1, 2, 4, 2, 3, 8, 64  # the shapes of the "collisions" cases
    store = vx.init_voxel_store(L, H, V, G, E, D, jnp.float32)
    k = np.zeros((L, H, N, D), np.float32)
    k[0, 0, :9, :2] = [[1, 0]] * 3 + [[0, 1]] * 3 + [[1, 1]] * 3
    v = np.arange(L * H * N * D, dtype=np.float32).reshape(L, H, N, D)
    score = np.zeros((L, H, N), np.float32)
    score[0, 0, :9] = [0, 1, 1, 0, 2, 0, 5, 5, 1]
    slot = np.full((L, H, N), -1, np.int32)
    slot[0, 0, :9] = 2
    out = vx.merge_tokens(store, jnp.asarray(slot), jnp.asarray(k), jnp.asarray(v),
                          jnp.asarray(score), lam=2.0, weighting=MergeWeighting.UNIFORM)
    # Aggregates: A = mean(v0..v2), B = mean(v3..v5), C = mean(v6..v8), each Z 3, n 3.
    # Third aggregation: G full -> l = argmin Z = slot 0 (tie -> lowest), p = slot 1,
    # w_hat = Z_l = 3 (uniform: every token weighs 1): B <- (3 B + 3 A) / 6, Z 6, n 6; C into the freed slot 0.
    A, B, C = (v[0, 0, i:i + 3].mean(0) for i in (0, 3, 6))
    np.testing.assert_allclose(out.g_v[0, 0, 2], [C, (3 * B + 3 * A) / 6], rtol=1e-6)
    np.testing.assert_allclose(out.g_z[0, 0, 2], [3, 6])
    np.testing.assert_allclose(out.g_n[0, 0, 2], [3, 6])
    np.testing.assert_allclose(out.g_score[0, 0, 2], [5, 2])  # pivot scores, max on re-merge
    assert not bool(out.e_valid.any()) and not bool(out.g_valid[0, 1].any())
    assert int(vx.store_occupancy(out)[0]) == 2


def test_merge_rejects_bad_input():
    store = vx.init_voxel_store(2, 3, 8, 2, 2, 4, jnp.float32)
    slot = jnp.zeros((2, 3, 5), jnp.int32)
    kv = jnp.zeros((2, 3, 5, 4))
    score = jnp.zeros((2, 3, 5))
    with pytest.raises(ValueError, match="k must have shape"):
        vx.merge_tokens(store, slot, jnp.zeros((2, 3, 5, 3)), kv, score)
    with pytest.raises(ValueError, match="slot"):
        vx.merge_tokens(store, jnp.zeros((3, 3, 5), jnp.int32), kv, kv, score)
    with pytest.raises(TypeError, match="slot"):
        vx.merge_tokens(store, slot.astype(jnp.float32), kv, kv, score)
    with pytest.raises(TypeError, match="weighting"):
        vx.merge_tokens(store, slot, kv, kv, score, weighting="uniform")
    with pytest.raises(ValueError, match="G"):
        vx.init_voxel_store(2, 3, 8, 1, 2, 4)
    with pytest.raises(TypeError, match="store"):
        vx.merge_tokens(dict(), slot, kv, kv, score)
    with pytest.raises(ValueError, match="group_block"):
        vx.merge_tokens(store, slot, kv, kv, score, group_block=0)


def test_jitted_functions_compile_once():
    L, H, V, G, E, D, N = 2, 3, 16, 3, 4, 8, 48
    rng = np.random.default_rng(11)
    store = vx.init_voxel_store(L, H, V, G, E, D, jnp.float32)
    before = dict(vx.TRACE_COUNTS)
    for i, lam in enumerate((0.8, 0.5, 0.9)):
        slot, k, v, score = _tokens(rng, L, H, N, D, 4, 0.3, -1, 14)
        store = vx.merge_tokens(store, jnp.asarray(slot), jnp.asarray(k), jnp.asarray(v),
                                jnp.asarray(score), lam=lam)
        code = jnp.asarray(rng.integers(0, 2**30, 20).astype(np.int32))
        store, _ = vx.assign_slots(store, code, jnp.asarray(rng.random(20) < 0.5))
        if i == 0:
            first = dict(vx.TRACE_COUNTS)
    for name in ("merge_tokens", "assign_slots"):
        assert first.get(name, 0) - before.get(name, 0) <= 1
        assert vx.TRACE_COUNTS[name] == first[name], name


def test_stats():
    L, H, V, G, E, D = 2, 3, 16, 3, 4, 8
    store = vx.init_voxel_store(L, H, V, G, E, D, jnp.float16)
    rng = np.random.default_rng(2)
    gv = rng.random((L, H, V, G)) < 0.3
    ev = rng.random((L, H, V, E)) < 0.6
    store = store._replace(g_valid=jnp.asarray(gv), e_valid=jnp.asarray(ev), n_used=jnp.int32(5))
    n_g, n_e = vx.store_occupancy(store)
    assert (int(n_g), int(n_e)) == (int(gv.sum()), int(ev.sum()))
    assert int(vx.active_voxels(store)) == 5
    want = (V * 4 * 4 + V * 3 * 4 + 5 * 4                     # table (codes, slot_of, slot_code, last_used) + counters
            + 2 * L * H * V * (G + E) * D * 2                  # k, v in float16
            + 3 * L * H * V * G * 4 + L * H * V * E * 4        # z, n, score, e_score
            + L * H * V * (G + E))                             # valid flags
    assert vx.voxel_store_bytes(store) == want


def test_batched_store_equals_per_stream_calls():
    """A store with a leading B axis (the batch folded into the rows, no vmap) equals one call per stream."""
    L, H, V, G, E, D, N = 2, 3, 16, 3, 4, 8, 48
    rng = np.random.default_rng(31)
    store = vx.init_voxel_store(L, H, V, G, E, D, jnp.float32)
    batch = vx.init_voxel_store(L, H, V, G, E, D, jnp.float32, batch=2)
    code = jnp.asarray(rng.integers(0, 30, (2, 20)).astype(np.int32))
    has = jnp.asarray(rng.random((2, 20)) < 0.8)
    batch, slots = vx.assign_slots(batch, code, has)
    toks = [_tokens(rng, L, H, N, D, 4, 0.3, -1, 14) for _ in range(2)]
    slot, k, v, score = (jnp.asarray(np.stack(x)) for x in zip(*toks))
    batch = vx.merge_tokens(batch, slot, k, v, score, lam=0.6)
    n_g, n_e = vx.store_occupancy(batch)
    np.testing.assert_array_equal(batch.n_g, n_g)  # running counters equal the recount
    np.testing.assert_array_equal(batch.n_e, n_e)
    for b in range(2):
        one, one_slot = vx.assign_slots(store, code[b], has[b])
        np.testing.assert_array_equal(slots[b], one_slot)
        one = vx.merge_tokens(one, slot[b], k[b], v[b], score[b], lam=0.6)
        for name, x, y in zip(vx.VoxelStore._fields, one, batch):
            np.testing.assert_allclose(x, y[b], rtol=1e-5, atol=1e-6, err_msg=name)


def test_full_table_evicts_least_recently_used_voxels():
    """EVICT_LRU: a full table evicts the voxels used longest ago (ties -> lowest slot), never one the call
    touches, frees and clears their slots, and counts them; DROP_NEW (the ablation) drops the tokens instead."""
    L, H, V, G, E, D = 1, 2, 3, 2, 2, 4
    lru = vx.FullPolicy.EVICT_LRU
    store = vx.init_voxel_store(L, H, V, G, E, D, jnp.float32)
    code = lambda *c: jnp.asarray(np.array(c, np.int32))  # noqa: E731
    yes = lambda n: jnp.ones((n,), bool)  # noqa: E731
    store, s = vx.assign_slots(store, code(10, 20, 30), yes(3), now=1, when_full=lru)
    np.testing.assert_array_equal(s, [0, 1, 2])
    # something in every voxel, so eviction has entries to clear
    slot = jnp.asarray(np.broadcast_to(np.array([0, 1, 2], np.int32), (L, H, 3)).copy())
    kv = jnp.ones((L, H, 3, D))
    store = vx.merge_tokens(store, slot, kv, kv, jnp.zeros((L, H, 3)))
    assert int(store.n_e) == L * H * 3
    store, s = vx.assign_slots(store, code(20), yes(1), now=5, when_full=lru)  # touch voxel 20
    store, s = vx.assign_slots(store, code(40, 30, 50), yes(3), now=6, when_full=lru)
    # 10 (used at 1) and 20 (used at 5) are evicted, in that order; 30 is touched by the call and stays
    np.testing.assert_array_equal(s, [0, 2, 1])
    assert int(store.evicted) == 2 and int(store.dropped) == 0 and int(store.n_used) == 3
    np.testing.assert_array_equal(vx.lookup_slots(store, code(10, 20, 30, 40, 50)), [-1, -1, 2, 0, 1])
    np.testing.assert_array_equal(store.slot_code, [40, 50, 30])
    assert not bool(store.e_valid[:, :, :2].any()) and bool(store.e_valid[:, :, 2, 0].all())
    assert int(store.n_e) == L * H == int(vx.store_occupancy(store)[1])
    np.testing.assert_array_equal(store.last_used, [6, 6, 6])
    drop, s = vx.assign_slots(store, code(60), yes(1), when_full=vx.FullPolicy.DROP_NEW)
    np.testing.assert_array_equal(s, [-1])
    assert int(drop.dropped) == 1 and int(drop.evicted) == 2


def test_one_voxel_and_spread_tokens_match_reference_with_many_tokens():
    """Issue 11's worst case: every token of a call in ONE voxel (a long rank loop on a one-group block) and the
    same tokens spread over distinct voxels, both against the sequential reference."""
    L, H, V, G, E, D, N = 1, 2, 64, 3, 4, 8, 60
    rng = np.random.default_rng(12)
    for slot_hi in (1, V):
        store = vx.init_voxel_store(L, H, V, G, E, D, jnp.float32)
        ref = MergeRef(L, H, V, G, E, D)
        _, k, v, score = _tokens(rng, L, H, N, D, 3, 0.3, 0, 1)
        slot = np.zeros((L, H, N), np.int32) if slot_hi == 1 else np.broadcast_to(
            rng.permutation(V)[:N].astype(np.int32), (L, H, N)).copy()
        store = _run(store, ref, slot, k, v, score, 0.7, MergeWeighting.COSINE_EXP, group_block=8)
        assert_matches(store, ref)


@pytest.mark.parametrize("major_max", [7, 2**30])  # one packed int32 key / the two-key sort (would overflow)
def test_sort_pairs_orders_by_major_then_minor(major_max):
    rng = np.random.default_rng(3)
    R, M = 4, 40
    major = rng.integers(0, 8, size=(R, M)).astype(np.int32)  # many ties, broken by minor
    major[1, 5] = major_max
    minor = np.stack([rng.permutation(M) for _ in range(R)]).astype(np.int32)
    got_major, got_minor = vx._sort_pairs(jnp.asarray(major), major_max, jnp.asarray(minor), M)
    order = np.lexsort((minor, major), axis=-1)
    np.testing.assert_array_equal(got_major, np.take_along_axis(major, order, axis=1))
    np.testing.assert_array_equal(got_minor, np.take_along_axis(minor, order, axis=1))


def test_group_tokens_lists_groups_largest_first_then_by_slot():
    slot = np.array([[3, 1, 3, -1, 5, 1, 3, 9, 5, 0]], np.int32)  # 9 >= V = 8: ignored like -1
    s_idx, g_start, g_count, g_slot = vx._group_tokens(jnp.asarray(slot), 8, 5)
    np.testing.assert_array_equal(s_idx[0, :8], [9, 1, 5, 0, 2, 6, 4, 8])  # by (slot, index)
    np.testing.assert_array_equal(g_slot, [[3, 1, 5, 0, 8]])  # sizes 3, 2, 2, 1; ties by slot; 8 = unused
    np.testing.assert_array_equal(g_count, [[3, 2, 2, 1, 0]])
    np.testing.assert_array_equal(g_start, [[3, 1, 6, 0, 0]])


def test_merge_token_rows_equals_merge_tokens_of_the_gathered_rows():
    """Tokens read from a table by row (the STAC update reads evicted tokens straight from the KV cache) merge
    exactly as the same tokens passed as arrays; bad shapes are refused."""
    L, H, V, G, E, D, N, T = 2, 3, 16, 3, 4, 8, 40, 500
    rng = np.random.default_rng(32)
    store = vx.init_voxel_store(L, H, V, G, E, D, jnp.float32, batch=2)
    store, _ = vx.assign_slots(store, jnp.asarray(rng.integers(0, 30, (2, 20)).astype(np.int32)),
                               jnp.ones((2, 20), bool))
    slot = jnp.asarray(np.where(rng.random((2, L, H, N)) < 0.8, rng.integers(0, 14, (2, L, H, N)), -1).astype(np.int32))
    score = jnp.asarray(rng.normal(size=(2, L, H, N)).astype(np.float32))
    kt = jnp.asarray(rng.normal(size=(T, D)).astype(np.float32))
    vt = jnp.asarray(rng.normal(size=(T, D)).astype(np.float32))
    kt = kt.at[:20].set(kt[20])  # some rows alike, so one-to-one merges happen
    rows = jnp.asarray(rng.integers(0, T, (2, L, H, N)).astype(np.int32))
    got = vx.merge_token_rows(store, slot, kt, vt, rows, score, lam=0.6)
    want = vx.merge_tokens(store, slot, kt[rows], vt[rows], score, lam=0.6)
    assert int(np.asarray(want.n_g).sum()) > 0 and int(np.asarray(want.n_e).sum()) > 0
    for name, x, y in zip(vx.VoxelStore._fields, got, want):
        np.testing.assert_array_equal(x, y, err_msg=name)
    with pytest.raises(ValueError, match="rows"):
        vx.merge_token_rows(store, slot, kt, vt, rows[:, :, :, :-1], score)
    with pytest.raises(ValueError, match="batched"):
        vx.merge_token_rows(jax.tree.map(lambda x: x[0], store), slot[0], kt, vt, rows[0], score[0])
