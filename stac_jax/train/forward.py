"""The training-time forward: a whole S-frame sequence, frame-causal, as the streaming model computes it.

The model's global attention takes its past as a `GlobalContext` (cached keys after qk-norm and RoPE, values,
a per-key bias). A sequence is run as the stream runs it: a `lax.scan` over its S/T chunks of T frames, each
chunk attending to a full cache of every earlier chunk (empty slots biased −inf) and bidirectionally to
itself, the chunk's keys and values written into the cache for the next. Gradients flow through the cached
keys and values, so this is exactly block-causal attention (StreamVGGT / STream3R training with T = 1), and a
trained model's `Session` output with `CacheConfig.full` and `chunk_size=T` equals this forward.

No model change is needed: the cache layout is the `full` policy's (frame f in slots [f·P, (f+1)·P)).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from stac_jax.config import ModelConfig
from stac_jax.model.aggregator import GlobalContext
from stac_jax.model.camera_head import CameraContext
from stac_jax.model.vggt import CausalVGGT

NEG_INF = -jnp.inf
F32 = jnp.float32


class SequenceOut(NamedTuple):
    depth: jnp.ndarray  # [B, S, H, W]
    depth_conf: jnp.ndarray  # [B, S, H, W]
    world_points: jnp.ndarray  # [B, S, H, W, 3]
    world_points_conf: jnp.ndarray  # [B, S, H, W]
    pose_enc: jnp.ndarray  # [B, S, 9]


def _empty_contexts(cfg: ModelConfig, b: int, s: int, p: int, dtype):
    """Full caches for S frames: aggregator [L, B, S·P, H, D], camera [It, Lc, B, S, Hc, Dc], all slots empty."""
    agg_shape = (cfg.depth, b, s * p, cfg.num_heads, cfg.head_dim)
    agg = GlobalContext(jnp.zeros(agg_shape, dtype), jnp.zeros(agg_shape, dtype),
                        jnp.full((cfg.depth, b, cfg.num_heads, s * p), NEG_INF, jnp.float32))
    cam_shape = (cfg.cam_iterations, cfg.cam_trunk_depth, b, s, cfg.cam_heads, 2 * cfg.embed_dim // cfg.cam_heads)
    cam = CameraContext(jnp.zeros(cam_shape, jnp.float32), jnp.zeros(cam_shape, jnp.float32),
                        jnp.full((cfg.cam_iterations, b, s), NEG_INF, jnp.float32))
    return agg, cam


def _write(ctx, k_new, v_new, start, axis: int, bias_axis: int):
    """Write a chunk's keys/values at `start` along the slot axis and mark those slots visible (bias 0)."""
    k = jax.lax.dynamic_update_slice_in_dim(ctx.k, k_new.astype(ctx.k.dtype), start, axis)
    v = jax.lax.dynamic_update_slice_in_dim(ctx.v, v_new.astype(ctx.v.dtype), start, axis)
    zeros = jnp.zeros(ctx.bias.shape[:bias_axis] + (k_new.shape[axis],) + ctx.bias.shape[bias_axis + 1:], F32)
    return type(ctx)(k, v, jax.lax.dynamic_update_slice_in_dim(ctx.bias, zeros, start, bias_axis))



def causal_forward(model: CausalVGGT, params, images, chunk: int = 1, remat: bool = False) -> SequenceOut:
    """images [B, S, H, W, 3] in [0, 1], S a multiple of `chunk` -> predictions for every frame.

    Chunk i (frames [i·T, (i+1)·T)) attends to frames < i·T through the cache and to its own frames.
    `remat` recomputes each chunk's activations in the backward pass (less memory, ~1.3x the time).
    """
    cfg = model.cfg
    b, s, hh, ww, _ = images.shape
    if chunk < 1 or s % chunk:
        raise ValueError(f"the sequence length {s} must be a positive multiple of the chunk {chunk}")
    p = cfg.tokens_per_frame(hh, ww)
    n = s // chunk
    agg0, cam0 = _empty_contexts(cfg, b, s, p, model.dtype)
    chunks = jnp.moveaxis(images.reshape(b, n, chunk, hh, ww, 3), 1, 0)  # [n, B, T, H, W, 3]

    def body(carry, xs):
        agg, cam = carry
        i, imgs = xs
        is_first = jnp.broadcast_to((i * chunk + jnp.arange(chunk)) == 0, (b, chunk))
        out = model.apply({"params": params}, imgs, is_first, agg, cam)
        agg = _write(agg, out.agg_k, out.agg_v, i * chunk * p, axis=2, bias_axis=3)
        cam = _write(cam, out.cam_k, out.cam_v, i * chunk, axis=3, bias_axis=2)
        preds = SequenceOut(out.depth, out.depth_conf, out.world_points, out.world_points_conf, out.pose_enc)
        return (agg, cam), preds

    if remat:
        body = jax.checkpoint(body)
    _, preds = jax.lax.scan(body, (agg0, cam0), (jnp.arange(n), chunks))

    def merge(x):  # [n, B, T, ...] -> [B, S, ...]
        x = jnp.moveaxis(x, 0, 1)
        return x.reshape((b, s) + x.shape[3:])

    return SequenceOut(*(merge(x) for x in preds))
