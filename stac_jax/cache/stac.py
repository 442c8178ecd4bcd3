"""The STAC cache policy: working temporal cache + long-term voxel cache, updated after each forward pass.

Aggregator cache layout along the slot axis C (per layer and head; heads hold different anchors and retrieved
tokens in the same slot index, which is fine because attention is per head):

    [ reference: P | window: s*P (ring of s frame slots) | anchors: K | retrieved: R ]

One update, for B streams and all layers at once, after the chunk's forward pass (`update(cache, out, frame_idx
[B, T], frame_valid [B, T], shape)`; invalid frames change nothing):

  1. scores   s ← γ·s + colsum for cached temporal tokens; the chunk's tokens start at their own column sum;
  2. voxels   the chunk's valid patch tokens get a voxel from their predicted world point (bilinear at the patch
              centre), when its confidence exceeds `conf_threshold`; special tokens get none. A full table evicts
              its least recently used voxels (`when_full`);
  3. window   the chunk's valid frames take their ring slots; the tokens they displace leave the window;
  4. anchors  Top-K by score among (old anchors ∪ leaving tokens), per (layer, head); the rest are evicted;
  5. merge    evicted tokens whose voxel is still in the store are merged into it (Algorithm 1); others are dropped;
  6. retrieve the voxels near the chunk's points (radius × voxel size) give up to R tokens for the NEXT step,
              with bias log n for merged representatives. Stat `revisit_tokens`: how many of them come from
              voxels first observed more than `revisit_frames` frames before the chunk's first frame
              (`first_seen`, the frame each voxel slot's current voxel was first observed in).

Every step takes the batch natively: B is an index axis of the gathers and scatters (steps 1, 3, 4 in
`_temporal`, no vmap; 2, 5, 6 in voxel.py, retrieval.py, their loops over the row axis R = B·L·H).

The K/V cache is written in place, once everything has read it: steps 1-4 only decide where tokens go, the merge
reads the evicted tokens from the old cache's slots, then `write_temporal` gathers the new anchors and writes them
and the chunk's frames over the old slots (each write consuming the one before, the first ordered after the
merge), and the retrieved tokens go over [Ct, C) last, so a donated cache is updated without a copy.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from stac_jax.cache import frames as fr
from stac_jax.cache import retrieval, temporal, voxel
from stac_jax.config import CacheConfig, CameraCacheMode, ModelConfig, StacOptions

NEG_INF = -jnp.inf


class StacState(NamedTuple):
    """Policy state besides the attended K/V/bias arrays (all with a leading batch axis B)."""

    scores: jnp.ndarray  # [B, L, H, Ct] decayed importance of the temporal slots (Ct = P + s*P + K)
    win_slot: jnp.ndarray  # [B, s*P] voxel slot of each window token (-1: none)
    win_code: jnp.ndarray  # [B, s*P] its voxel's code (a slot is only used while it still holds that code)
    anc_slot: jnp.ndarray  # [B, L, H, K] voxel slot of each anchor (-1: none)
    anc_code: jnp.ndarray  # [B, L, H, K] its voxel's code
    store: voxel.VoxelStore | None  # leading B on every leaf; None without the spatial cache
    rng: jnp.ndarray  # [B, 2] PRNG keys (random selection ablation)
    first_seen: jnp.ndarray | None = None  # [B, V] frame each slot's voxel was first observed (-1: never); None
    # without the spatial cache. Beside the store (not in it): set when a slot takes a new voxel


class _Temporal(NamedTuple):
    """Result of the temporal update of B streams, before any K/V is written (anc_at [L, B, ...]; every other
    field B first). `write_temporal` then writes the cache in place."""

    anc_at: jnp.ndarray | None  # [L, B, K, H] old cache slot of each new anchor (None without anchors)
    frame_at: jnp.ndarray  # [B, T] first cache slot of each chunk frame (-1: invalid frame, written nowhere)
    scores: jnp.ndarray  # [B, L, H, Ct]
    valid: jnp.ndarray  # [B, L, H, Ct] temporal slots in use
    win_slot: jnp.ndarray
    win_code: jnp.ndarray
    anc_slot: jnp.ndarray
    anc_code: jnp.ndarray
    rng: jnp.ndarray
    ev_row: jnp.ndarray  # [B, L, H, Nev] evicted tokens (Nev = K + N), valid ones first in arrival order, as
    # rows of the OLD cache k/v [L, B, C, H, D] read as [L*B*C*H, D] tables (the tokens are not copied out)
    ev_score: jnp.ndarray  # [B, L, H, Nev]
    ev_slot: jnp.ndarray  # [B, L, H, Nev] voxel slot (-1: none or not evicted)
    ev_code: jnp.ndarray  # [B, L, H, Nev]


def patch_points(points, conf, patch: int):
    """Per-patch world point and confidence by bilinear sampling at the patch centre.

    points [T, H, W, 3], conf [T, H, W] -> ([T, h*w, 3], [T, h*w]). The centre of patch (i, j) is pixel
    (14 i + 6.5, 14 j + 6.5), so the bilinear sample is the mean of the central 2×2 pixels.
    """
    t, hh, ww = conf.shape
    h, w = hh // patch, ww // patch
    c0 = (patch - 1) // 2
    pts = points[:, : h * patch, : w * patch].reshape(t, h, patch, w, patch, 3)[:, :, c0:c0 + 2, :, c0:c0 + 2]
    cf = conf[:, : h * patch, : w * patch].reshape(t, h, patch, w, patch)[:, :, c0:c0 + 2, :, c0:c0 + 2]
    return pts.mean(axis=(2, 4)).reshape(t, h * w, 3), cf.mean(axis=(2, 4)).reshape(t, h * w)


class StacPolicy:
    needs_colsum = True

    def __init__(self, model_cfg: ModelConfig, cache_cfg: CacheConfig, camera_mode: CameraCacheMode, dtype):
        self.m = model_cfg
        self.o: StacOptions = cache_cfg.stac_options
        self.shared = camera_mode is CameraCacheMode.SHARED
        self.dtype = dtype

    # -- sizes -------------------------------------------------------------------------------------------------
    def sizes(self, height: int, width: int):
        p = self.m.tokens_per_frame(height, width)
        s = self.o.window_frames
        k = self.o.anchor_tokens(p)
        r = self.o.retrieved_tokens(p)
        if self.o.use_spatial and r < 1:
            raise ValueError(f"retrieval_frames={self.o.retrieval_frames} leaves no retrieval slot at {p} tokens per "
                             "frame; raise it, or turn the spatial cache off with use_spatial=False")
        return p, s, k, r

    def check_chunk(self, chunk: int):
        if chunk > self.o.window_frames:
            raise ValueError(f"chunk_size {chunk} is larger than the STAC window ({self.o.window_frames} frames)")

    def capacity_frames(self):
        return None

    # -- state -------------------------------------------------------------------------------------------------
    def voxel_slots(self) -> int:
        m = self.m
        return self.o.voxel_slots(m.depth, m.num_heads, m.head_dim, self.dtype)

    def init(self, shape) -> "StreamCache":
        from stac_jax.step import StreamCache

        m, o = self.m, self.o
        b = shape.batch
        p, s, k, r = self.sizes(shape.height, shape.width)
        ct = p + s * p + k
        agg = fr.init_kv_slots(m.depth, b, 1, ct + r, m.num_heads, m.head_dim, self.dtype)
        it = 1 if self.shared else m.cam_iterations
        per_frame = m.cam_iterations if self.shared else 1
        cam = fr.init_camera_slots(it, m.cam_trunk_depth, b, (o.camera_frames + 1) * per_frame, m.cam_heads,
                                   2 * m.embed_dim // m.cam_heads)
        store = None
        if o.use_spatial:
            store = voxel.init_voxel_store(m.depth, m.num_heads, self.voxel_slots(), o.merged_per_voxel,
                                           o.buffered_per_voxel, m.head_dim, self.dtype, batch=b)
        none = lambda shp: jnp.full(shp, -1, jnp.int32)  # noqa: E731
        extra = StacState(
            scores=jnp.zeros((b, m.depth, m.num_heads, ct), jnp.float32),
            win_slot=none((b, s * p)), win_code=none((b, s * p)),
            anc_slot=none((b, m.depth, m.num_heads, k)), anc_code=none((b, m.depth, m.num_heads, k)),
            store=store,
            rng=jax.random.split(jax.random.PRNGKey(o.seed), b),
            first_seen=None if store is None else none((b, self.voxel_slots())),
        )
        return StreamCache(agg, cam, jnp.zeros((b,), jnp.int32), extra)

    # -- update ------------------------------------------------------------------------------------------------
    def update(self, cache, out, frame_idx, frame_valid, shape):
        """One STAC update after the forward pass of a chunk, for B streams at once.

        frame_idx [B, T] int32, frame_valid [B, T] bool (False: padding / finished stream; such frames change
        nothing). Returns (cache, stats): every stat a [B] array computed here (no host sync)."""
        o = self.o
        p, s, k_anc, r = self.sizes(shape.height, shape.width)
        b, t = frame_idx.shape
        n = t * p
        ct = p + s * p + k_anc
        lh = self.m.depth * self.m.num_heads
        ext = cache.extra
        stream_ok = jnp.any(frame_valid, axis=1)  # [B] streams with a valid frame in this chunk
        now = jnp.max(jnp.where(frame_valid, frame_idx, -1), axis=1)  # [B] last valid frame (LRU clock)
        store, first_seen = ext.store, ext.first_seen
        tok_slot = tok_code = jnp.full((b, n), -1, jnp.int32)
        if store is not None:
            held_before = store.slot_code
            store, tok_slot, tok_code, ijk, has = self._chunk_voxels(store, out, frame_valid, now)
            first_seen = mark_first_seen(first_seen, held_before, store.slot_code, tok_slot, frame_idx, p)

        tmp = self._temporal(cache, out, frame_idx, frame_valid, stream_ok, tok_slot, tok_code)
        new_bias = jnp.where(tmp.valid, jnp.float32(0.0), jnp.float32(NEG_INF))  # [B, L, H, Ct]
        per_lh = lambda x: jnp.sum(x, axis=tuple(range(1, x.ndim)), dtype=jnp.int32) // lh  # noqa: E731
        stats = {"anchors": per_lh(tmp.valid[..., p + s * p:ct]), "evicted_tokens": per_lh(jnp.isfinite(tmp.ev_score))}
        if store is not None:
            store, retrieved, n_ret, overflow = self._spatial(store, tmp, ijk, has, stream_ok, now, r,
                                                              cache.agg.k, cache.agg.v)
        # The merge has read the evicted tokens from the old cache: now the chunk and the anchors are written
        # into it in place (ordered after the merge by `store.n_g`, which the merge computes last).
        after = None if store is None else store.n_g
        kc = write_temporal(cache.agg.k, out.agg_k, tmp.anc_at, tmp.frame_at, p + s * p, after)  # [L, B, C, H, D]
        vc = write_temporal(cache.agg.v, out.agg_v, tmp.anc_at, tmp.frame_at, p + s * p, after)
        if store is not None:
            rk, rv, rbias, source = retrieved
            first = jnp.min(jnp.where(frame_valid, frame_idx, jnp.iinfo(jnp.int32).max), axis=1)  # [B]
            n_revisit = count_revisits(first_seen, source, first - o.revisit_frames)
            old = lambda x: x[:, :, ct:]  # noqa: E731
            keep = stream_ok[None, :, None, None, None]
            kc = kc.at[:, :, ct:].set(jnp.where(keep, jnp.moveaxis(rk, 3, 2).swapaxes(0, 1), old(kc)))
            vc = vc.at[:, :, ct:].set(jnp.where(keep, jnp.moveaxis(rv, 3, 2).swapaxes(0, 1), old(vc)))
            rbias = jnp.where(stream_ok[:, None, None, None], rbias,
                              jnp.swapaxes(cache.agg.bias[..., ct:], 0, 1))  # [B, L, H, R]
            new_bias = jnp.concatenate([new_bias, rbias], axis=-1)
            stats.update(retrieved_tokens=n_ret // lh, revisit_tokens=n_revisit // lh,
                         active_voxels=voxel.active_voxels(store),
                         merged_entries=store.n_g, buffered_entries=store.n_e, dropped_tokens=store.dropped,
                         evicted_voxels=store.evicted, retrieval_overflow=overflow)
        stats["cached_temporal"] = per_lh(tmp.valid)
        slots = jnp.where(frame_valid, fr.frame_slot(frame_idx, o.camera_frames), cache.cam.bias.shape[-1])
        # slots [B, T] are out of range for invalid frames: their writes drop (no vmap: no whole-cache transposes)
        cam = fr.write_camera(cache.cam, out.cam_k, out.cam_v, slots, self.shared)
        ext = StacState(tmp.scores, tmp.win_slot, tmp.win_code, tmp.anc_slot, tmp.anc_code, store, tmp.rng,
                        first_seen)
        agg = fr.KVSlots(kc, vc, jnp.swapaxes(new_bias, 0, 1))
        return cache._replace(agg=agg, cam=cam, extra=ext), stats

    def _chunk_voxels(self, store, out, frame_valid, now):
        """Voxels of the chunk's valid patch tokens (special tokens and unconfident patches get none), assigned
        table slots. Returns (store, slot [B, N], code [B, N] (-1 where no slot), ijk [B, N, 3], has [B, N])."""
        o = self.o
        b, t = frame_valid.shape
        pts, conf = jax.vmap(lambda a, c: patch_points(a, c, self.m.patch_size))(out.world_points,
                                                                                 out.world_points_conf)
        n_special = self.m.patch_start_idx
        n = t * (n_special + pts.shape[2])
        tok_xyz = jnp.concatenate([jnp.zeros((b, t, n_special, 3), pts.dtype), pts], axis=2).reshape(b, n, 3)
        tok_ok = jnp.concatenate([jnp.zeros((b, t, n_special), bool), conf > o.conf_threshold], axis=2)
        tok_ok = (tok_ok & frame_valid[:, :, None]).reshape(b, n)
        ijk, tok_code, has = jax.vmap(voxel._voxelize, in_axes=(0, 0, None))(
            tok_xyz, tok_ok, jnp.float32(o.voxel_size))
        store, tok_slot = voxel.assign_slots(store, tok_code, has, valid=tok_ok, now=now, when_full=o.when_full)
        return store, tok_slot, jnp.where(tok_slot >= 0, tok_code, -1), ijk, has

    def _temporal(self, cache, out, frame_idx, frame_valid, stream_ok, tok_slot, tok_code) -> _Temporal:
        """Scores, window ring, anchors and eviction of B streams at once (no vmap: the batch is an index axis
        of every gather and scatter). Writes no K/V: it says where the chunk's frames and the new anchors go
        (`frame_at`, `anc_at`) and which old slots are evicted (`ev_row`); candidates and evicted tokens are
        addressed as slots of the old cache (no copy of them). Invalid frames write nothing and displace
        nothing."""
        o = self.o
        bias, ext = cache.agg.bias, cache.extra
        lyr, b, c, hd = cache.agg.k.shape[:4]
        t = frame_idx.shape[1]
        n = tok_slot.shape[1]
        p = n // t  # tokens per frame
        s = o.window_frames
        ct = ext.scores.shape[-1]
        k_anc = ext.anc_slot.shape[-1]
        a0 = p + s * p
        ok = stream_ok
        ok4 = ok[:, None, None, None]
        valid = jnp.isfinite(jnp.swapaxes(bias[..., :ct], 0, 1))  # [B, L, H, Ct] temporal slots in use
        colsum = jnp.swapaxes(out.agg_colsum, 0, 1)  # [B, L, H, C + N]

        # 1. scores (a chunk without a valid frame changes nothing)
        gamma = jnp.repeat(temporal.step_decay(o.gamma, o.score_decay, frame_valid), lyr)[:, None, None]  # [B*L,1,1]
        decayed = temporal.decay_scores(ext.scores.reshape(b * lyr, hd, ct),
                                        colsum[..., :ct].reshape(b * lyr, hd, ct), gamma).reshape(valid.shape)
        scores = jnp.where(ok4, jnp.where(valid, decayed, 0.0), ext.scores)
        s_new = colsum[..., -n:]  # [B, L, H, N]

        # 2. window: destination of each valid chunk token, and the token it displaces
        f = jnp.repeat(frame_idx, p, axis=1)  # [B, N] frame of each token
        fv = jnp.repeat(frame_valid, p, axis=1)  # [B, N]
        tok = jnp.tile(jnp.arange(p, dtype=jnp.int32), t)[None, :]  # [1, N]
        win_pos = ((f - 1) % s) * p + tok  # [B, N] position inside the window region
        is_ref = f == 0
        dest = jnp.where(fv, jnp.where(is_ref, tok, p + win_pos), c)  # [B, N] cache slot (c: dropped)
        leave = p + win_pos  # displaced window slot (unused for the reference frame)
        at_b = lambda x, i: jnp.take_along_axis(x, jnp.broadcast_to(i[:, None, None, :], x.shape[:3] + i.shape[-1:]),
                                                axis=3)  # noqa: E731  [B, L, H, X] at per-stream slots i [B, M]
        leave_ok = at_b(valid, leave) & (~is_ref & fv)[:, None, None, :]  # [B, L, H, N]
        bc = lambda x: jnp.broadcast_to(x[:, None, None, :], leave_ok.shape)  # noqa: E731
        leave_slot = bc(jnp.take_along_axis(ext.win_slot, win_pos, axis=1))
        leave_code = bc(jnp.take_along_axis(ext.win_code, win_pos, axis=1))

        # 3. anchors among (old anchors ∪ leaving tokens), per (layer, head): candidates [B, L, H, K + N]
        cand_at = jnp.concatenate([jnp.broadcast_to(jnp.arange(a0, ct, dtype=jnp.int32), (b, k_anc)), leave],
                                  axis=1)  # [B, K + N] cache slot of each candidate
        cand_s = jnp.concatenate([scores[..., a0:ct], at_b(scores, leave)], axis=-1)
        cand_ok = jnp.concatenate([valid[..., a0:ct], leave_ok], axis=-1)
        cand_slot = jnp.concatenate([ext.anc_slot, leave_slot], axis=-1)
        cand_code = jnp.concatenate([ext.anc_code, leave_code], axis=-1)
        split = jax.vmap(jax.random.split)(ext.rng)  # [B, 2, 2] (the key split only, per stream)
        rng, sub = split[:, 0], split[:, 1]
        m_all = cand_s.shape[-1]
        if k_anc > 0:
            keep, keep_ok, ev, ev_ok = temporal.select_anchors_batched(cand_s, cand_ok, k_anc, mode=o.selection,
                                                                       rngs=sub)
            same = jnp.broadcast_to(jnp.arange(k_anc, dtype=jnp.int32), keep.shape)  # no valid frame: keep as is
            keep = jnp.where(ok4, keep, same)
            keep_ok = jnp.where(ok4, keep_ok, valid[..., a0:ct])
        else:
            ev = jnp.broadcast_to(jnp.arange(m_all, dtype=jnp.int32), cand_s.shape)
            ev_ok = cand_ok
        ev_ok = ev_ok & ok4
        take = lambda x, i: jnp.take_along_axis(x, i, axis=3)  # noqa: E731
        ev_slot = jnp.where(ev_ok, take(cand_slot, ev), -1)
        ev_code = jnp.where(ev_ok, take(cand_code, ev), -1)
        ev_score = jnp.where(ev_ok, take(cand_s, ev), -jnp.inf)
        cand_bc = jnp.broadcast_to(cand_at[:, None, None, :], cand_s.shape)
        li = jnp.arange(lyr)[:, None, None, None]
        bi = jnp.arange(b)[:, None, None, None]
        hi = jnp.arange(hd)[None, :, None]

        ev_at = take(cand_bc, ev)  # [B, L, H, Nev] cache slots of the evicted tokens
        ev_row = ((li.reshape(1, lyr, 1, 1) * b + bi) * c + ev_at) * hd + hi.reshape(1, 1, hd, 1)

        # Where the K/V go (written in place by `write_temporal`, after every read of the old cache): each valid
        # chunk frame to its reference/ring slots, each anchor slot from its chosen candidate's old slot.
        b2 = jnp.arange(b)[:, None]
        first_dest = dest[:, ::p]  # [B, T] slot of each frame's first token (c: invalid frame)
        frame_at = jnp.where(first_dest < c, first_dest, -1)
        anc_at = None
        if k_anc > 0:
            anc_at = jnp.transpose(take(cand_bc, keep), (1, 0, 3, 2))  # [L, B, K, H] cache slots of the anchors
        scores = scores.at[b2, :, :, dest].set(jnp.transpose(s_new, (0, 3, 1, 2)), mode="drop")
        valid = valid.at[b2, :, :, dest].set(True, mode="drop")
        win_dst = jnp.where(is_ref | ~fv, s * p, win_pos)
        win_slot = ext.win_slot.at[b2, win_dst].set(tok_slot, mode="drop")
        win_code = ext.win_code.at[b2, win_dst].set(tok_code, mode="drop")
        anc_slot, anc_code = ext.anc_slot, ext.anc_code
        if k_anc > 0:
            scores = scores.at[..., a0:ct].set(jnp.where(keep_ok, take(cand_s, keep), 0.0))
            valid = valid.at[..., a0:ct].set(keep_ok)
            anc_slot = jnp.where(keep_ok, take(cand_slot, keep), -1)
            anc_code = jnp.where(keep_ok, take(cand_code, keep), -1)
        rng = jnp.where(ok[:, None], rng, ext.rng)
        return _Temporal(anc_at, frame_at, scores, valid, win_slot, win_code, anc_slot, anc_code, rng,
                         ev_row, ev_score, ev_slot, ev_code)

    def _spatial(self, store, tmp: _Temporal, ijk, has, stream_ok, now, r, old_k, old_v):
        """Merge the evicted tokens into their voxels, then retrieve around the chunk's points (batched).
        old_k/old_v: the cache's k/v before this update (the evicted tokens are read from them)."""
        store = self._merge_evicted(store, tmp, old_k, old_v)
        return self._retrieve(store, ijk, has, now, r)

    def _merge_evicted(self, store, tmp: _Temporal, old_k, old_v):
        """Algorithm 1 for the evicted tokens whose voxel is still the one they were assigned to (read from the
        cache's k/v before the update, old_k/old_v [L, B, C, H, D], by `tmp.ev_row`)."""
        o = self.o
        b = store.codes.shape[0]
        bi = jnp.arange(b)[:, None, None, None]
        # a token's voxel may have been evicted (and its slot reused) while the token sat in the cache
        held = store.slot_code[bi, jnp.clip(tmp.ev_slot, 0, None)]  # [B, L, H, Nev]
        ev_slot = jnp.where((tmp.ev_slot >= 0) & (held == tmp.ev_code), tmp.ev_slot, -1)
        lost = jnp.sum((tmp.ev_slot >= 0) & (ev_slot < 0), axis=(1, 2, 3), dtype=jnp.int32)
        store = store._replace(dropped=store.dropped + lost // (ev_slot.shape[1] * ev_slot.shape[2]))
        d = old_k.shape[-1]
        store = voxel.merge_token_rows(store, ev_slot, old_k.reshape(-1, d), old_v.reshape(-1, d), tmp.ev_row,
                                       tmp.ev_score, lam=o.merge_threshold, weighting=o.weighting)
        return store

    def _retrieve(self, store, ijk, has, now, r):
        """The neighbour voxels of the chunk's points give up to r tokens per (layer, head) for the next step."""
        o = self.o
        n_query = ijk.shape[1] * len(retrieval.ball_offsets(o.retrieval_radius))
        s_max = min(o.retrieval_voxels, store.codes.shape[1], n_query)
        slots, slots_ok, overflow = retrieval.neighbor_slots(store, ijk, has, o.retrieval_radius, s_max)
        store = voxel.touch(store, slots, slots_ok, now)
        rk, rv, rbias, rok, n_ret, source = retrieval.retrieve_slots(store, slots, slots_ok, r,
                                                                     count_bias=o.count_bias, with_source=True,
                                                                     value_dtype=self.dtype)
        rbias = jnp.where(rok, rbias, NEG_INF)
        return store, (rk, rv, rbias, source), n_ret, overflow

    # -- memory ------------------------------------------------------------------------------------------------
    def entry_bytes(self) -> int:
        """K + V bytes of one voxel entry of one (layer, head) (static)."""
        return self.m.head_dim * 2 * jnp.dtype(self.dtype).itemsize

    def memory_stats(self, cache, stats: dict) -> dict:
        """Byte counts of one stream from the step's per-stream counts times static sizes (no device reads).

        kv_bytes_runtime: K+V of every attended slot; voxel_bytes: K+V of the occupied voxel entries;
        kv_bytes_total = runtime + voxel_bytes; device_bytes: this stream's share of every allocated cache array."""
        m = self.m
        item = jnp.dtype(self.dtype).itemsize
        per_token = m.depth * m.num_heads * m.head_dim * 2 * item  # K and V of one token in every layer/head
        runtime = int(cache.agg.k.shape[2]) * per_token
        out = {"kv_bytes_runtime": runtime}
        if cache.extra.store is not None:
            used = (np.asarray(stats["merged_entries"]) + np.asarray(stats["buffered_entries"])) * self.entry_bytes()
            out["voxel_bytes"] = int(used) if used.ndim == 0 else used  # per stream
            b = int(cache.extra.store.n_used.shape[0])
            out["voxel_bytes_allocated"] = voxel.voxel_store_bytes(cache.extra.store) // b  # per stream
        else:
            out["voxel_bytes"] = 0
            out["voxel_bytes_allocated"] = 0
        out["kv_bytes_total"] = runtime + out["voxel_bytes"]
        out["kv_bytes"] = out["kv_bytes_total"]
        out["kv_bytes_allocated"] = runtime + out["voxel_bytes_allocated"]
        out["device_bytes"] = cache_device_bytes(cache) // int(cache.frames_seen.shape[0])  # this stream's share
        return out


def _ordered_after(x, after):
    """x, unchanged, but computed after `after` (a [B] count that is never negative) in XLA's order: the
    data dependency lets XLA write the cache in place after every read of the old one instead of copying it."""
    if after is None:
        return x
    return jnp.where(jnp.any(after < 0), jnp.zeros((), x.dtype), x)


def write_temporal(kv, new, anc_at, frame_at, a0: int, after=None):
    """The temporal region of one cache array after the step, written IN PLACE (a donated cache is not copied).

    kv [L, B, C, H, D] the cache before the step; new [L, B, N, H, D] the chunk's K or V (N = T * P); anc_at
    [L, B, K, H] the old slot each anchor slot [a0, a0 + K) takes (None: no anchors); frame_at [B, T] the first
    slot of each chunk frame's P slots (-1: the frame is not written); after: see `_ordered_after` (None when
    nothing else reads the old cache). The anchors are gathered first, then every write consumes the previous
    one, so XLA orders the reads before the writes."""
    lyr, b, _, hd, _ = kv.shape
    t = frame_at.shape[1]
    p = new.shape[2] // t
    if anc_at is not None:
        li = jnp.arange(lyr)[:, None, None, None]
        bi = jnp.arange(b)[None, :, None, None]
        hi = jnp.arange(hd)[None, None, None, :]
        anchors = _ordered_after(kv[li, bi, anc_at, hi], after)  # [L, B, K, H, D]
        kv = jax.lax.dynamic_update_slice_in_dim(kv, anchors, a0, axis=2)
        after = None
    for bj in range(b):
        for ti in range(t):
            start = frame_at[bj, ti]
            at = (0, bj, jnp.maximum(start, 0), 0, 0)
            frame = _ordered_after(new[:, bj:bj + 1, ti * p:(ti + 1) * p].astype(kv.dtype), after)
            after = None
            kept = jax.lax.dynamic_slice(kv, at, frame.shape)
            kv = jax.lax.dynamic_update_slice(kv, jnp.where(start >= 0, frame, kept), at)
    return kv


def mark_first_seen(first_seen, code_before, code_after, tok_slot, frame_idx, p: int):
    """first_seen [B, V] after `assign_slots`: a slot whose code changed took a new voxel in this call and gets the
    earliest frame of the tokens placed in it; the other slots keep theirs. code_before/after [B, V] (the store's
    `slot_code`), tok_slot [B, N] (-1: no voxel), frame_idx [B, T] with N = T * p."""
    b, v = first_seen.shape
    tok_frame = jnp.repeat(frame_idx.astype(jnp.int32), p, axis=1)  # [B, N]
    bi = jnp.arange(b)[:, None]
    earliest = jnp.full((b, v), jnp.iinfo(jnp.int32).max, jnp.int32).at[
        bi, jnp.where(tok_slot >= 0, tok_slot, v)].min(tok_frame, mode="drop")
    return jnp.where((code_after != code_before) & (code_after >= 0), earliest, first_seen)


def count_revisits(first_seen, source, before) -> jnp.ndarray:
    """[B] int32: retrieved entries (source [B, L, H, R] store slots, -1 padding) whose voxel was first observed
    before frame `before` [B], summed over layers and heads."""
    b = source.shape[0]
    seen = jnp.take_along_axis(first_seen, jnp.clip(source, 0, None).reshape(b, -1), axis=1).reshape(source.shape)
    old = (source >= 0) & (seen < before.reshape((b,) + (1,) * (source.ndim - 1)))
    return jnp.sum(old, axis=tuple(range(1, source.ndim)), dtype=jnp.int32)


def cache_device_bytes(cache) -> int:
    """Bytes of every array of a cache pytree, from shapes and dtypes (all streams)."""
    return int(sum(math.prod(x.shape) * jnp.dtype(x.dtype).itemsize for x in jax.tree.leaves(cache)))
