"""The STAC cache policy: working temporal cache + long-term voxel cache, updated after each forward pass.

Aggregator cache layout along the slot axis C (per layer and head; heads hold different anchors and retrieved
tokens in the same slot index, which is fine because attention is per head):

    [ reference: P | window: s*P (ring of s frame slots) | anchors: K | retrieved: R ]

One update, batched over all layers (vmapped over the batch), after the chunk's forward pass:

  1. scores   s ← γ·s + colsum for cached temporal tokens; the chunk's tokens start at their own column sum;
  2. voxels   the chunk's patch tokens get a voxel from their predicted world point (bilinear at the patch
              centre), when its confidence exceeds `conf_threshold`; special tokens get none;
  3. window   the chunk's frames take their ring slots; the tokens they displace leave the window;
  4. anchors  Top-K by score among (old anchors ∪ leaving tokens), per (layer, head); the rest are evicted;
  5. merge    evicted tokens with a voxel are merged into the voxel store (Algorithm 1); others are dropped;
  6. retrieve the voxels near the chunk's points (radius × voxel size) give up to R tokens for the NEXT step,
              with bias log n for merged representatives.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from stac_jax.cache import frames as fr
from stac_jax.cache import retrieval, temporal, voxel
from stac_jax.config import CacheConfig, CameraCacheMode, ModelConfig, StacOptions

NEG_INF = -jnp.inf


class StacState(NamedTuple):
    """Policy state besides the attended K/V/bias arrays (all with a leading batch axis B)."""

    scores: jnp.ndarray  # [B, L, H, Ct] decayed importance of the temporal slots (Ct = P + s*P + K)
    win_slot: jnp.ndarray  # [B, s*P] voxel slot of each window token (-1: none)
    anc_slot: jnp.ndarray  # [B, L, H, K] voxel slot of each anchor (-1: none)
    store: voxel.VoxelStore | None  # leading B on every leaf; None without the spatial cache
    rng: jnp.ndarray  # [B, 2] PRNG keys (random selection ablation)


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
            one = voxel.init_voxel_store(m.depth, m.num_heads, o.max_voxels, o.merged_per_voxel,
                                         o.buffered_per_voxel, m.head_dim, self.dtype)
            store = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), one)
        extra = StacState(
            scores=jnp.zeros((b, m.depth, m.num_heads, ct), jnp.float32),
            win_slot=jnp.full((b, s * p), -1, jnp.int32),
            anc_slot=jnp.full((b, m.depth, m.num_heads, k), -1, jnp.int32),
            store=store,
            rng=jax.random.split(jax.random.PRNGKey(o.seed), b),
        )
        return StreamCache(agg, cam, jnp.zeros((b,), jnp.int32), extra)

    # -- update ------------------------------------------------------------------------------------------------
    def update(self, cache, out, frame_idx, frame_valid=None, shape=None):
        # SHIM (helper A's worktree, replaced by helper S's masked update at merge): accepts the new interface
        # (frame_idx [B, T], frame_valid [B, T]) and the old call update(cache, out, frame_idx [T], shape).
        # frame_valid is honoured only for whole streams: a stream with no valid frame keeps its cache; a
        # partially valid chunk still updates as if every frame were valid.
        if shape is None:
            frame_valid, shape = None, frame_valid
        b = cache.agg.k.shape[1]
        frame_idx = jnp.broadcast_to(frame_idx, (b,) + frame_idx.shape[-1:])
        p, s, k, r = self.sizes(shape.height, shape.width)
        pts, conf = jax.vmap(lambda a, c: patch_points(a, c, self.m.patch_size))(out.world_points,
                                                                                 out.world_points_conf)
        one = jax.vmap(self._update_one, in_axes=(1, 1, 1, 0, 1, 1, 1, 0, 0, 0),
                       out_axes=(1, 1, 1, 0, 0))
        ext = cache.extra
        agg_k, agg_v, agg_bias, ext, stats = one(cache.agg.k, cache.agg.v, cache.agg.bias, ext, out.agg_k,
                                                 out.agg_v, out.agg_colsum, pts, conf, frame_idx)
        slots = fr.frame_slot(frame_idx, self.o.camera_frames)
        cam = fr.write_camera(cache.cam, out.cam_k, out.cam_v, slots, self.shared, frame_valid)
        new = cache._replace(agg=fr.KVSlots(agg_k, agg_v, agg_bias), cam=cam, extra=ext)
        if frame_valid is not None:  # SHIM: a stream with no valid frame keeps its old state
            from stac_jax.step import batch_axes

            live = jnp.any(frame_valid, axis=1)  # [B]

            def keep(n, o, axis):
                shape_b = [1] * n.ndim
                shape_b[axis] = b
                return jnp.where(live.reshape(shape_b), n, o)

            axes = batch_axes(cache) if cache.spec is not None else None
            if axes is not None:
                new = jax.tree.map(keep, new, cache, axes)
        return new, stats  # per-stream stats [B]

    def _update_one(self, kc, vc, bias, ext: StacState, k_new, v_new, colsum, pts, conf, frame_idx):
        """One stream. kc/vc [L, C, H, D], bias [L, H, C], k_new/v_new [L, N, H, D], colsum [L, H, C + N],
        pts [T, h*w, 3], conf [T, h*w], frame_idx [T]."""
        o = self.o
        p = self.m.patch_start_idx + pts.shape[1]  # tokens per frame
        s = o.window_frames
        ct = ext.scores.shape[-1]
        k_anc = ext.anc_slot.shape[-1]
        n_special = self.m.patch_start_idx
        t = frame_idx.shape[0]
        n = t * p
        kc = jnp.swapaxes(kc, 1, 2)  # [L, H, C, D]
        vc = jnp.swapaxes(vc, 1, 2)
        k_new = jnp.swapaxes(k_new, 1, 2).astype(kc.dtype)  # [L, H, N, D]
        v_new = jnp.swapaxes(v_new, 1, 2).astype(vc.dtype)
        valid = jnp.isfinite(bias[..., :ct])  # [L, H, Ct] temporal slots in use

        # 1. scores
        scores = jnp.where(valid, temporal.decay_scores(ext.scores, colsum[..., :ct], o.gamma), 0.0)
        s_new = colsum[..., -n:]  # [L, H, N]

        # 2. voxels of the chunk's tokens (special tokens and unconfident patches get none)
        tok_xyz = jnp.concatenate([jnp.zeros((t, n_special, 3), pts.dtype), pts], axis=1).reshape(n, 3)
        tok_ok = jnp.concatenate([jnp.zeros((t, n_special), bool), conf > o.conf_threshold], axis=1).reshape(n)
        store = ext.store
        tok_slot = jnp.full((n,), -1, jnp.int32)
        if store is not None:
            ijk, code, has = voxel.voxelize(tok_xyz, tok_ok, o.voxel_size)
            store, tok_slot = voxel.assign_slots(store, code, has, valid=tok_ok)

        # 3. window: destination of each chunk token, and the token it displaces
        f = jnp.repeat(frame_idx, p)  # [N] frame of each token
        tok = jnp.tile(jnp.arange(p, dtype=jnp.int32), t)
        win_pos = ((f - 1) % s) * p + tok  # position inside the window region
        is_ref = f == 0
        dest = jnp.where(is_ref, tok, p + win_pos)  # [N] slot index in the cache
        leave = p + win_pos  # displaced window slot (unused for the reference frame)
        leave_ok = valid[..., leave] & ~is_ref  # [L, H, N]
        leave_slot = jnp.broadcast_to(ext.win_slot[win_pos], leave_ok.shape)

        # 4. anchors among (old anchors ∪ leaving tokens)
        a0 = p + s * p
        cand_k = jnp.concatenate([kc[:, :, a0:ct], kc[:, :, leave]], axis=2)  # [L, H, K + N, D]
        cand_v = jnp.concatenate([vc[:, :, a0:ct], vc[:, :, leave]], axis=2)
        cand_s = jnp.concatenate([scores[..., a0:ct], scores[..., leave]], axis=-1)
        cand_ok = jnp.concatenate([valid[..., a0:ct], leave_ok], axis=-1)
        cand_slot = jnp.concatenate([ext.anc_slot, leave_slot], axis=-1)
        rng, sub = jax.random.split(ext.rng)
        if k_anc > 0:
            keep, keep_ok, ev, ev_ok = temporal.select_anchors(cand_s, cand_ok, k_anc, mode=o.selection, rng=sub)
        else:
            ev = jnp.broadcast_to(jnp.arange(cand_s.shape[-1], dtype=jnp.int32), cand_s.shape)
            ev_ok = cand_ok
        take = lambda x, i: jnp.take_along_axis(x, i, axis=2)  # noqa: E731
        take4 = lambda x, i: jnp.take_along_axis(x, i[..., None], axis=2)  # noqa: E731

        # 5. merge the evicted tokens into their voxels
        if store is not None:
            ev_slot = jnp.where(ev_ok, take(cand_slot, ev), -1)
            store = voxel.merge_tokens(store, ev_slot, take4(cand_k, ev), take4(cand_v, ev), take(cand_s, ev),
                                       lam=o.merge_threshold, weighting=o.weighting)

        # write: the chunk into the reference/window slots, the new anchors
        kc = kc.at[:, :, dest].set(k_new)
        vc = vc.at[:, :, dest].set(v_new)
        scores = scores.at[..., dest].set(s_new)
        valid = valid.at[..., dest].set(True)
        win_slot = ext.win_slot.at[jnp.where(is_ref, s * p, win_pos)].set(tok_slot, mode="drop")
        anc_slot = ext.anc_slot
        if k_anc > 0:
            kc = kc.at[:, :, a0:ct].set(take4(cand_k, keep))
            vc = vc.at[:, :, a0:ct].set(take4(cand_v, keep))
            scores = scores.at[..., a0:ct].set(jnp.where(keep_ok, take(cand_s, keep), 0.0))
            valid = valid.at[..., a0:ct].set(keep_ok)
            anc_slot = jnp.where(keep_ok, take(cand_slot, keep), -1)
        new_bias = jnp.where(valid, jnp.float32(0.0), jnp.float32(NEG_INF))

        # 6. retrieval for the next step, around the chunk's confident points
        stats = {"anchors": jnp.sum(valid[..., a0:ct]) // (valid.shape[0] * valid.shape[1]),
                 "evicted_tokens": jnp.sum(ev_ok) // (valid.shape[0] * valid.shape[1])}
        if store is not None:
            r = kc.shape[2] - ct
            sel = retrieval.neighbor_voxels(store, ijk, has, o.retrieval_radius)
            rk, rv, rbias, rok, n_ret = retrieval.retrieve(store, sel, r, count_bias=o.count_bias)
            kc = kc.at[:, :, ct:].set(rk.astype(kc.dtype))
            vc = vc.at[:, :, ct:].set(rv.astype(vc.dtype))
            new_bias = jnp.concatenate([new_bias, jnp.where(rok, rbias, NEG_INF)], axis=-1)
            n_g, n_e = voxel.store_occupancy(store)
            stats.update(retrieved_tokens=jnp.sum(rok) // (rok.shape[0] * rok.shape[1]),
                         active_voxels=voxel.active_voxels(store), merged_entries=n_g, buffered_entries=n_e,
                         dropped_tokens=store.dropped)
        stats["cached_temporal"] = jnp.sum(valid) // (valid.shape[0] * valid.shape[1])
        ext = StacState(scores, win_slot, anc_slot, store, rng)
        return jnp.swapaxes(kc, 1, 2), jnp.swapaxes(vc, 1, 2), new_bias, ext, stats

    # -- memory ------------------------------------------------------------------------------------------------
    def memory_stats(self, cache, stats: dict) -> dict:
        m = self.m
        item = jnp.dtype(self.dtype).itemsize
        per_token = m.depth * m.num_heads * m.head_dim * 2 * item  # K and V of one token in every layer/head
        runtime = int(cache.agg.k.shape[2]) * per_token
        out = {"kv_bytes_runtime": runtime}
        if cache.extra.store is not None:
            entry = m.head_dim * 2 * item  # one voxel entry (K and V) of one (layer, head)
            used = (int(stats["merged_entries"]) + int(stats["buffered_entries"])) * entry
            store = jax.tree.map(lambda x: x[0], cache.extra.store)
            out["voxel_bytes"] = used
            out["voxel_bytes_allocated"] = int(voxel.voxel_store_bytes(store))
        else:
            out["voxel_bytes"] = 0
            out["voxel_bytes_allocated"] = 0
        out["kv_bytes_total"] = runtime + out["voxel_bytes"]
        out["kv_bytes"] = out["kv_bytes_total"]
        out["kv_bytes_allocated"] = runtime + out["voxel_bytes_allocated"]
        return out
