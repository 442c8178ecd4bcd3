"""The jitted streaming step: (params, cache, chunk of frames) -> (outputs, cache).

One policy object per `CacheConfig` builds the cache pytree and updates it after the forward pass; the step
compiles once per (batch, chunk length, frame size) and everything that changes per step is an array.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from stac_jax.attention import AttentionImpl
from stac_jax.cache import frames as fr
from stac_jax.config import CacheConfig, CachePolicy, CameraCacheMode, ModelConfig
from stac_jax.model.aggregator import GlobalContext
from stac_jax.model.camera_head import CameraContext
from stac_jax.model.geometry import pose_encoding_to_extri_intri
from stac_jax.model.vggt import CausalVGGT


class StreamCache(NamedTuple):
    agg: fr.KVSlots  # aggregator global-attention cache
    cam: fr.CameraSlots  # camera-trunk cache
    frames_seen: jnp.ndarray  # [] int32 frames already processed
    extra: Any = None  # policy-specific state (STAC: scores, positions, voxel store)


class StepOut(NamedTuple):
    depth: jnp.ndarray  # [B, T, H, W]
    depth_conf: jnp.ndarray
    world_points: jnp.ndarray  # [B, T, H, W, 3]
    world_points_conf: jnp.ndarray
    pose_enc: jnp.ndarray  # [B, T, 9]
    extrinsic: jnp.ndarray  # [B, T, 3, 4]
    intrinsic: jnp.ndarray  # [B, T, 3, 3]
    stats: dict  # small arrays (policy counters)
    layers: list | None = None


@dataclasses.dataclass(frozen=True)
class StreamShape:
    """Static shape of a stream: what the step compiles for."""

    batch: int
    chunk: int
    height: int
    width: int


class FramePolicy:
    """`full` and `window`: every token of a cached frame is kept; frames map to slots (cache/frames.py)."""

    needs_colsum = False

    def __init__(self, model_cfg: ModelConfig, cache_cfg: CacheConfig, camera_mode: CameraCacheMode, dtype):
        self.m = model_cfg
        self.c = cache_cfg
        self.shared = camera_mode is CameraCacheMode.SHARED
        self.dtype = dtype
        if cache_cfg.policy is CachePolicy.FULL:
            self.window, self.slots = None, cache_cfg.max_frames
        elif cache_cfg.policy is CachePolicy.WINDOW:
            self.window, self.slots = cache_cfg.size, cache_cfg.size + 1
        else:
            raise ValueError(f"FramePolicy does not implement {cache_cfg.policy}")

    def check_chunk(self, chunk: int):
        if self.window is not None and chunk > self.window:
            raise ValueError(f"chunk_size {chunk} is larger than the window ({self.window} frames)")

    def capacity_frames(self) -> int | None:
        return self.slots if self.window is None else None

    def init(self, shape: StreamShape) -> StreamCache:
        m = self.m
        p = m.tokens_per_frame(shape.height, shape.width)
        agg = fr.init_kv_slots(m.depth, shape.batch, self.slots, p, m.num_heads, m.head_dim, self.dtype)
        it = 1 if self.shared else m.cam_iterations
        per_frame = m.cam_iterations if self.shared else 1
        cam = fr.init_camera_slots(it, m.cam_trunk_depth, shape.batch, self.slots * per_frame, m.cam_heads,
                                   2 * m.embed_dim // m.cam_heads)
        return StreamCache(agg, cam, jnp.zeros((), jnp.int32))

    def memory_stats(self, cache: StreamCache, stats: dict) -> dict:
        """Bytes of aggregator K and V held (occupied slots) and allocated."""
        m = self.m
        per_token = m.depth * m.num_heads * m.head_dim * 2 * jnp.dtype(self.dtype).itemsize
        return {"kv_bytes": int(stats["cached_tokens"]) * per_token,
                "kv_bytes_allocated": int(cache.agg.k.shape[2]) * per_token}

    def update(self, cache: StreamCache, out, frame_idx, frame_valid, shape: StreamShape) -> tuple[StreamCache, dict]:
        p = self.m.tokens_per_frame(shape.height, shape.width)
        slots = fr.frame_slot(frame_idx[0], self.window)
        agg = fr.write_frames(cache.agg, out.agg_k, out.agg_v, slots, p)
        cam = fr.write_camera(cache.cam, out.cam_k, out.cam_v, slots, self.shared)
        cached = jnp.sum(jnp.isfinite(agg.bias[0, 0, 0])).astype(jnp.int32)  # tokens cached per (layer, head)
        return cache._replace(agg=agg, cam=cam), {"cached_tokens": cached}


def make_policy(model_cfg, cache_cfg: CacheConfig, camera_mode: CameraCacheMode, dtype):
    if cache_cfg.policy in (CachePolicy.FULL, CachePolicy.WINDOW):
        return FramePolicy(model_cfg, cache_cfg, camera_mode, dtype)
    from stac_jax.cache.stac import StacPolicy

    return StacPolicy(model_cfg, cache_cfg, camera_mode, dtype)


def make_step(model_cfg: ModelConfig, policy, shape: StreamShape, dtype, camera_mode: CameraCacheMode,
              return_layers: bool = False, on_trace: Callable[[], None] | None = None,
              attention: AttentionImpl = AttentionImpl.AUTO):
    """Build the jitted step for one stream shape. `on_trace` is called each time the step is traced."""
    model = CausalVGGT(model_cfg, dtype, camera_mode is CameraCacheMode.SHARED, attention)

    def step(params, cache: StreamCache, frames):
        if on_trace is not None:
            on_trace()
        b, t = frames.shape[:2]
        frame_idx = jnp.broadcast_to(jnp.reshape(cache.frames_seen, (-1, 1)) + jnp.arange(t, dtype=jnp.int32),
                                     (b, t))  # [B, T]
        frame_valid = jnp.ones((b, t), jnp.bool_)
        is_first = frame_idx == 0
        agg_ctx = GlobalContext(cache.agg.k, cache.agg.v, cache.agg.bias)
        cam_ctx = CameraContext(cache.cam.k, cache.cam.v, cache.cam.bias)
        out = model.apply({"params": params}, frames, is_first, agg_ctx, cam_ctx,
                          need_colsum=policy.needs_colsum, return_layers=return_layers)
        new_cache, stats = policy.update(cache, out, frame_idx, frame_valid, shape)
        new_cache = new_cache._replace(frames_seen=cache.frames_seen + t)
        # same avals in and out (no weak types, no dtype drift), so the next call never retraces
        new_cache = jax.tree.map(lambda n, o: jax.lax.convert_element_type(n, o.dtype), new_cache, cache)
        extr, intr = pose_encoding_to_extri_intri(out.pose_enc, (shape.height, shape.width))
        res = StepOut(out.depth, out.depth_conf, out.world_points, out.world_points_conf, out.pose_enc, extr, intr,
                      stats, out.layers)
        return res, new_cache

    return jax.jit(step, donate_argnums=(1,))  # the old cache is consumed: updates happen in place
