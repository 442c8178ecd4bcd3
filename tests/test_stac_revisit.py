"""The STAC step's `revisit_tokens` stat: retrieved tokens whose voxel was first observed more than
`revisit_frames` frames before the chunk, on hand-built streams where every point lies in one of three voxels
far apart (A, B, C), so which voxel each retrieved token came from is known."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stac_jax
from stac_jax.cache.stac import StacPolicy, count_revisits, mark_first_seen
from stac_jax.config import CameraCacheMode, ModelConfig
from stac_jax.step import StreamShape
from tests.test_stac_policy import FakeOut  # the ModelOut fields the policy update reads

CFG = ModelConfig.tiny()
L, H, D = CFG.depth, CFG.num_heads, CFG.head_dim
HH, WW = 56, 70  # 4 x 5 patches
P = CFG.tokens_per_frame(HH, WW)
VOXEL = 0.5
A, B, C = (0.1, 0.1, 0.1), (3.1, 0.1, 0.1), (0.1, 3.1, 0.1)  # 6 voxels apart: outside each other's radius


def fake_out(cache, places, rng):
    """One frame whose top half of patches lies at places[0] and bottom half at places[1] (confident)."""
    k = jnp.asarray(rng.normal(size=(L, 1, P, H, D)).astype(np.float32))
    v = jnp.asarray(rng.normal(size=(L, 1, P, H, D)).astype(np.float32))
    c = cache.agg.k.shape[2]
    colsum = jnp.asarray(rng.uniform(size=(L, 1, H, c + P)).astype(np.float32))
    pts = np.zeros((1, 1, HH, WW, 3), np.float32)
    pts[:, :, : HH // 2] = places[0]
    pts[:, :, HH // 2:] = places[1]
    conf = jnp.full((1, 1, HH, WW), 5.0, jnp.float32)
    it, lc, hc, dc = CFG.cam_iterations, CFG.cam_trunk_depth, CFG.cam_heads, 2 * CFG.embed_dim // CFG.cam_heads
    cam = jnp.zeros((it, lc, 1, 1, hc, dc), jnp.float32)
    return FakeOut(agg_k=k, agg_v=v, agg_colsum=colsum, world_points=jnp.asarray(pts), world_points_conf=conf,
                   cam_k=cam, cam_v=cam)


def run(schedule, **opts):
    """Stream one frame per step (chunk 1), frame f at `schedule(f)` (two places); per step: the stats, the slot
    of each place's voxel and that voxel's entries summed over (layer, head) after the update."""
    opts = {**dict(window_frames=2, anchor_frames=0.4, voxel_size=VOXEL, max_voxels=8), **opts}
    policy = StacPolicy(CFG, stac_jax.CacheConfig.stac(**opts), CameraCacheMode.PER_ITERATION, jnp.float32)
    shape = StreamShape(1, 1, HH, WW)
    cache = policy.init(shape)
    update = jax.jit(lambda c, o, fi: policy.update(c, o, fi, jnp.ones(fi.shape, bool), shape))
    rng = np.random.default_rng(0)
    steps = []
    for f, places in enumerate(schedule):
        cache, stats = update(cache, fake_out(cache, places, rng), jnp.full((1, 1), f, jnp.int32))
        store = jax.tree.map(lambda x: np.asarray(x[0]), cache.extra.store)
        entries = store.g_valid.sum(axis=(0, 1, 3)) + store.e_valid.sum(axis=(0, 1, 3))  # [V] over (L, H)
        slot_of = {}
        for name, xyz in (("A", A), ("B", B), ("C", C)):
            code = int(vx_code(xyz))
            hit = np.flatnonzero(store.slot_code == code)
            slot_of[name] = int(hit[0]) if len(hit) else -1
        steps.append(dict(stats={k: int(np.asarray(x)[0]) for k, x in stats.items()}, slot=slot_of,
                          entries=entries, first_seen=np.asarray(cache.extra.first_seen[0])))
    return steps


def vx_code(xyz):
    from stac_jax.cache import voxel

    ijk = np.floor(np.asarray(xyz) / VOXEL).astype(np.int32)[None]
    return voxel.morton_encode(jnp.asarray(ijk))[0]


def expected(step, frame, first, revisit_frames=30):
    """Retrieved tokens (per (layer, head), integer mean as the stat) of the places' voxels first seen more than
    `revisit_frames` frames before `frame`: all of a voxel's entries are retrieved (the budget R = 2 frames holds
    two voxels' 2 x (G + E) entries), so they are its entries."""
    total = 0
    for name, f0 in first.items():
        s = step["slot"][name]
        if s >= 0 and frame - f0 > revisit_frames:
            total += int(step["entries"][s])
    return total // (L * H)


SCHEDULE = [(A, A)] * 3 + [(C, C)] * 22 + [(A, B)] * 16  # A at 0-2, C at 3-24, A and B (B new) from 25 to 40


def test_revisit_count_on_a_hand_built_stream():
    steps = run(SCHEDULE)
    first = {"A": 0, "B": 25, "C": 3}
    for f, st in enumerate(steps):
        places = {n for n, xyz in (("A", A), ("B", B), ("C", C)) if xyz in SCHEDULE[f]}
        visible = {n: first[n] for n in places}  # retrieval reads the voxels the frame's points are near
        assert st["stats"]["revisit_tokens"] == expected(st, f, visible), f
        for n in places:  # the voxel's first observation as the step records it
            assert st["first_seen"][st["slot"][n]] == first[n]
    got = [st["stats"]["revisit_tokens"] for st in steps]
    # A (first seen at frame 0) is back from frame 25: 30 frames old at frame 30 (not counted), 31 at frame 31
    assert got[30] == 0 and got[31] > 0
    assert all(g == 0 for g in got[:31])
    assert all(g > 0 for g in got[31:])
    # B is new at 25 and never 30 frames old here: the count is A's entries only, less than all retrieved
    assert all(steps[f]["stats"]["revisit_tokens"] < steps[f]["stats"]["retrieved_tokens"] for f in range(31, 41))


def test_revisit_frames_option_moves_the_threshold():
    steps = run(SCHEDULE, revisit_frames=10)
    got = [st["stats"]["revisit_tokens"] for st in steps]
    assert got[13] == 0 and got[14] > 0  # C: first seen at 3, 11 frames old at frame 14
    assert got[25] > 0  # A (25 frames old) counts at once when it comes back
    with pytest.raises(ValueError, match="revisit_frames must be >= 0"):
        stac_jax.CacheConfig.stac(revisit_frames=-1)


def test_a_reused_slot_restarts_first_seen():
    """With one voxel slot, C evicts A; when A comes back it is a new voxel (first seen then): no revisit."""
    schedule = [(A, A)] * 3 + [(C, C)] * 40 + [(A, A)] * 4
    steps = run(schedule, max_voxels=1)
    assert [st["stats"]["revisit_tokens"] for st in steps[43:]] == [0, 0, 0, 0]
    assert steps[-1]["first_seen"][0] == 43 and steps[-1]["slot"]["A"] == 0
    assert steps[-1]["stats"]["retrieved_tokens"] > 0
    # the same stream with room for both: A's old voxel is retrieved, and those are revisits
    roomy = run(schedule, max_voxels=8)
    assert all(st["stats"]["revisit_tokens"] > 0 for st in roomy[43:])


def test_mark_first_seen_and_count_revisits_plain():
    """The two helpers on arrays: a slot gets the earliest frame of the tokens that created it."""
    first = jnp.array([[-1, 5, -1, -1]], jnp.int32)
    before = jnp.array([[-1, 7, -1, -1]], jnp.int32)
    after = jnp.array([[9, 7, 4, -1]], jnp.int32)  # slots 0 and 2 take new voxels, 1 keeps its voxel
    tok_slot = jnp.array([[2, 0, 1, -1, 2, 0]], jnp.int32)  # 3 tokens per frame, frames 12 and 13
    got = mark_first_seen(first, before, after, tok_slot, jnp.array([[12, 13]], jnp.int32), 3)
    np.testing.assert_array_equal(got, [[12, 5, 12, -1]])
    got = mark_first_seen(first, before, after, jnp.array([[-1, -1, 1, 2, 0, 0]], jnp.int32),
                          jnp.array([[12, 13]], jnp.int32), 3)
    np.testing.assert_array_equal(got, [[13, 5, 13, -1]])
    source = jnp.array([[[[0, 1, 2, -1]]]], jnp.int32)  # [B, L, H, R]
    seen = jnp.array([[3, 10, 20, 0]], jnp.int32)
    assert int(count_revisits(seen, source, jnp.array([11]))[0]) == 2  # slots 0 and 1; padding never counts
    assert int(count_revisits(seen, source, jnp.array([3]))[0]) == 0
