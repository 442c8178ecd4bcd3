"""The pure streaming step: (params, cache, chunk of frames, frame_valid) -> (outputs, cache).

Shape legend: B streams, T chunk frames, H×W frame size (pixels), P tokens per frame, L layers, C cache slots.
One policy object per `CacheConfig` builds the cache pytree and updates it after the forward pass. The step is a
pure function of arrays: it compiles once per `StreamSpec` (model, cache policy, [B, T, H, W], dtype) and
everything that changes per step (frame counters, masks) is an array. The static configuration travels in the
cache's pytree structure (`StreamCache.spec`, no arrays), so `step(params, cache, frames)` needs no other
argument, retraces for a new spec and never for a new step.
"""
from __future__ import annotations

import collections
import dataclasses
import functools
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

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


@dataclasses.dataclass(frozen=True)
class StreamShape:
    """Static shape of a batch of streams: what the step compiles for."""

    batch: int  # B streams advancing together
    chunk: int  # T frames per step
    height: int
    width: int


@dataclasses.dataclass(frozen=True)
class StreamSpec:
    """Everything static about a cache: hashable, no arrays (part of the cache's pytree structure)."""

    model: ModelConfig
    cache: CacheConfig
    shape: StreamShape
    dtype: str = "float32"  # "float32" | "bfloat16": the cache and the model's compute dtype
    camera_mode: CameraCacheMode = CameraCacheMode.PER_ITERATION
    attention: AttentionImpl = AttentionImpl.AUTO


@functools.partial(jax.tree_util.register_dataclass, data_fields=["agg", "cam", "frames_seen", "extra"],
                   meta_fields=["spec"])
@dataclasses.dataclass(frozen=True)
class StreamCache:
    """The state of B streams. Every array has a stream axis B (see `batch_axes`)."""

    agg: fr.KVSlots  # aggregator global-attention cache
    cam: fr.CameraSlots  # camera-trunk cache
    frames_seen: jnp.ndarray  # [B] int32 valid frames already processed, per stream
    extra: Any = None  # policy-specific state (STAC: scores, positions, voxel store)
    spec: StreamSpec | None = None  # static configuration (None: a policy's bare cache, see `make_step`)

    def _replace(self, **changes) -> "StreamCache":
        return dataclasses.replace(self, **changes)


class StepOut(NamedTuple):
    """Per-frame predictions of one step. Outputs of invalid frames are don't-care (finite)."""

    depth: jnp.ndarray  # [B, T, H, W]
    depth_conf: jnp.ndarray  # [B, T, H, W]
    world_points: jnp.ndarray  # [B, T, H, W, 3]
    world_points_conf: jnp.ndarray  # [B, T, H, W]
    pose_enc: jnp.ndarray  # [B, T, 9]
    extrinsic: jnp.ndarray  # [B, T, 3, 4]
    intrinsic: jnp.ndarray  # [B, T, 3, 3]
    stats: dict  # per-stream counters, each [B] (policy stats, `frames_valid`, `frames_seen`)
    frame_idx: jnp.ndarray  # [B, T] int32 stream index of each frame
    frame_valid: jnp.ndarray  # [B, T] bool
    layers: list | None = None  # aggregator layer outputs [B, T, P, 2C], when asked


class FramePolicy:
    """`full` and `window`: every token of a cached frame is kept; frames map to slots (cache/frames.py)."""

    needs_colsum = False
    kv_layout = fr.KVLayout.HEAD_MAJOR  # [L, B, H, C, D]: key blocks of every head read without transposes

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
        agg = fr.init_kv_slots(m.depth, shape.batch, self.slots, p, m.num_heads, m.head_dim, self.dtype,
                               self.kv_layout)
        it = 1 if self.shared else m.cam_iterations
        per_frame = m.cam_iterations if self.shared else 1
        cam = fr.init_camera_slots(it, m.cam_trunk_depth, shape.batch, self.slots * per_frame, m.cam_heads,
                                   2 * m.embed_dim // m.cam_heads)
        return StreamCache(agg, cam, jnp.zeros((shape.batch,), jnp.int32))

    def memory_stats(self, cache: StreamCache, stats: dict) -> dict:
        """Host side, one stream (`stats` holds that stream's numbers): bytes of aggregator K and V held
        (occupied slots) and allocated; static per-token sizes times the step's counts."""
        m = self.m
        per_token = m.depth * m.num_heads * m.head_dim * 2 * jnp.dtype(self.dtype).itemsize
        held = int(stats["cached_tokens"]) * per_token
        return {"kv_bytes": held, "kv_bytes_total": held,
                "kv_bytes_allocated": int(cache.agg.bias.shape[-1]) * per_token}

    def update(self, cache: StreamCache, out, frame_idx, frame_valid, shape: StreamShape):
        """frame_idx [B, T] int32, frame_valid [B, T] bool: invalid frames write nothing."""
        p = self.m.tokens_per_frame(shape.height, shape.width)
        slots = fr.frame_slot(frame_idx, self.window)  # [B, T]
        agg = fr.write_frames(cache.agg, out.agg_k, out.agg_v, slots, p, frame_valid, self.kv_layout)
        cam = fr.write_camera(cache.cam, out.cam_k, out.cam_v, slots, self.shared, frame_valid)
        cached = jnp.sum(jnp.isfinite(agg.bias[0, :, 0]), axis=-1).astype(jnp.int32)  # [B] per (layer, head)
        return cache._replace(agg=agg, cam=cam), {"cached_tokens": cached}


def make_policy(model_cfg, cache_cfg: CacheConfig, camera_mode: CameraCacheMode, dtype):
    if cache_cfg.policy in (CachePolicy.FULL, CachePolicy.WINDOW):
        return FramePolicy(model_cfg, cache_cfg, camera_mode, dtype)
    from stac_jax.cache.stac import StacPolicy

    return StacPolicy(model_cfg, cache_cfg, camera_mode, dtype)


@functools.lru_cache(maxsize=64)
def policy_for(spec: StreamSpec):
    """The policy object of a spec (policies hold only static configuration)."""
    return make_policy(spec.model, spec.cache, spec.camera_mode, DTYPES[spec.dtype])


TRACES: collections.Counter = collections.Counter()  # StreamSpec -> times a step for it was traced


def run_step(spec: StreamSpec, policy, params, cache: StreamCache, frames, frame_valid=None,
             return_layers: bool = False):
    """The step body. frames [B, T, H, W, 3] float in [0, 1]; frame_valid [B, T] bool or None (all valid).

    Frame f of stream b gets index frames_seen[b] + f; valid frames must come first in each stream's chunk.
    Invalid frames change nothing in the cache and do not advance `frames_seen`; their outputs are don't-care.
    """
    TRACES[spec] += 1  # Python side effect: runs once per trace
    shape = spec.shape
    want = (shape.batch, shape.chunk, shape.height, shape.width, 3)
    if tuple(frames.shape) != want:
        raise ValueError(f"frames must be [B, T, H, W, 3] = {want} for this cache, got {tuple(frames.shape)}")
    b, t = want[:2]
    if frame_valid is None:
        frame_valid = jnp.ones((b, t), bool)
    elif tuple(frame_valid.shape) != (b, t):
        raise ValueError(f"frame_valid must be [B, T] = {(b, t)}, got {tuple(frame_valid.shape)}")
    frame_valid = frame_valid.astype(bool)
    frame_idx = cache.frames_seen[:, None] + jnp.arange(t, dtype=jnp.int32)  # [B, T]
    model = CausalVGGT(spec.model, DTYPES[spec.dtype], spec.camera_mode is CameraCacheMode.SHARED, spec.attention,
                       getattr(policy, "kv_layout", fr.KVLayout.TOKEN_MAJOR))
    out = model.apply({"params": params}, frames, frame_idx == 0,
                      GlobalContext(cache.agg.k, cache.agg.v, cache.agg.bias),
                      CameraContext(cache.cam.k, cache.cam.v, cache.cam.bias),
                      need_colsum=policy.needs_colsum, return_layers=return_layers, frame_valid=frame_valid)
    new_cache, stats = policy.update(cache, out, frame_idx, frame_valid, shape)
    n_valid = jnp.sum(frame_valid, axis=1, dtype=jnp.int32)  # [B]
    new_cache = new_cache._replace(frames_seen=cache.frames_seen + n_valid, spec=cache.spec)
    # same avals in and out (no weak types, no dtype drift), so the next call never retraces
    new_cache = jax.tree.map(lambda n, o: jax.lax.convert_element_type(n, o.dtype), new_cache, cache)
    stats = dict(stats, frames_valid=n_valid, frames_seen=new_cache.frames_seen)
    extr, intr = pose_encoding_to_extri_intri(out.pose_enc, (shape.height, shape.width))
    res = StepOut(out.depth, out.depth_conf, out.world_points, out.world_points_conf, out.pose_enc, extr, intr,
                  stats, frame_idx, frame_valid, out.layers)
    return res, new_cache


def make_step(model_cfg: ModelConfig, policy, shape: StreamShape, dtype, camera_mode: CameraCacheMode,
              return_layers: bool = False, on_trace: Callable[[], None] | None = None,
              attention: AttentionImpl = AttentionImpl.AUTO):
    """A jitted step over a policy's bare cache (`policy.init(shape)`): fn(params, cache, frames, frame_valid)."""
    spec = StreamSpec(model_cfg, policy_config(policy), shape, jnp.dtype(dtype).name, camera_mode,
                      attention)

    def step(params, cache: StreamCache, frames, frame_valid=None):
        if on_trace is not None:
            on_trace()
        return run_step(spec, policy, params, cache, frames, frame_valid, return_layers)

    return jax.jit(step, donate_argnums=(1,))  # the old cache is consumed: updates happen in place


def policy_config(policy) -> CacheConfig | None:
    """The CacheConfig a policy was built from (None if it does not say)."""
    return getattr(policy, "c", None) or getattr(policy, "cache_config", None)


def batch_axes(cache: StreamCache):
    """The stream axis of every cache leaf (a pytree of ints like the cache), found from the shapes of the
    cache at B and B + 1 streams, so it holds for any policy's layout."""
    spec = cache.spec
    policy = policy_for(spec)

    def shapes(b):
        return jax.eval_shape(lambda: policy.init(dataclasses.replace(spec.shape, batch=b)))

    def axis(x, y):
        diff = [i for i, (m, n) in enumerate(zip(x.shape, y.shape)) if m != n]
        if len(diff) != 1:
            raise ValueError(f"cannot find the stream axis of a cache leaf of shape {x.shape}")
        return diff[0]

    return jax.tree.map(axis, shapes(1), shapes(2))._replace(spec=spec)


def cache_device_bytes(cache: StreamCache) -> int:
    """Bytes of all cache arrays as allocated (from shapes and dtypes; all B streams)."""
    return int(sum(x.size * jnp.dtype(x.dtype).itemsize for x in jax.tree.leaves(cache)))
