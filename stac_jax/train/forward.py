"""The training-time forward: a whole S-frame sequence, frame-causal, as the streaming model computes it.

Two ways to compute the same thing (`method`):

* "masked" (the default, ~Nx faster on a CPU, bench/train_step_time.py --compare): ONE model call over all S
  frames with `causal_block=T`: every global-attention and camera-trunk attention gets a dense block-causal mask
  (a token of frame f sees the tokens of the frames of its own and earlier chunks of T frames), the encoder, the
  frame attention and the two DPT heads run once over all S frames as a batch.
* "scan": the stream itself: a `lax.scan` over the S/T chunks, each chunk attending to a full cache of every
  earlier chunk (empty slots biased −inf) and bidirectionally to itself, the chunk's keys and values written
  into the cache for the next; gradients flow through the cached keys and values.

Both are block-causal attention (StreamVGGT / STream3R training with T = 1), and a trained model's `Session`
output with `CacheConfig.full` and `chunk_size=T` equals either (tests/test_train.py). No model change is
needed: the cache layout is the `full` policy's (frame f in slots [f·P, (f+1)·P)), the parameters are the same.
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
    pose_iters: jnp.ndarray  # [It, B, S, 9] pre-activation pose after each camera iteration (losses.camera_loss)
    layers: list | None = None  # aggregator layer outputs [B, S, P, 2C] (return_layers, masked only)
    agg_k: jnp.ndarray | None = None  # [L, B, S·P, H, D] global keys (return_layers, masked only)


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



METHODS = ("masked", "scan")


def causal_forward(model: CausalVGGT, params, images, chunk: int = 1, remat: bool = False,
                   method: str = "masked", head_frames=None, return_layers: bool = False) -> SequenceOut:
    """images [B, S, H, W, 3] in [0, 1], S a multiple of `chunk` -> predictions for every frame.

    Chunk i (frames [i·T, (i+1)·T)) attends to frames < i·T and to its own frames (module docstring).
    `remat` (scan only) recomputes each chunk's activations in the backward pass (less memory, ~1.3x the time).
    `head_frames` (masked only) [K] int: the depth/point heads run on these frames only ([B, K, ...] outputs).
    `return_layers` (masked only): also return every aggregator layer's output and global keys (the match loss).
    """
    cfg = model.cfg
    b, s, hh, ww, _ = images.shape
    if chunk < 1 or s % chunk:
        raise ValueError(f"the sequence length {s} must be a positive multiple of the chunk {chunk}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    p = cfg.tokens_per_frame(hh, ww)
    if head_frames is not None and method != "masked":
        raise ValueError("head_frames applies to the masked forward only")
    if return_layers and method != "masked":
        raise ValueError("return_layers applies to the masked forward only")
    if method == "masked":
        if remat:
            raise ValueError("remat applies to the scan forward only")
        agg0, cam0 = _empty_contexts(cfg, b, 0, p, model.dtype)  # nothing before the sequence
        is_first = jnp.broadcast_to(jnp.arange(s) == 0, (b, s))
        out = model.apply({"params": params}, images, is_first, agg0, cam0, causal_block=chunk,
                          head_frames=head_frames, return_layers=return_layers)
        return SequenceOut(out.depth, out.depth_conf, out.world_points, out.world_points_conf, out.pose_enc,
                           out.pose_iters, out.layers, out.agg_k if return_layers else None)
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
        preds = SequenceOut(out.depth, out.depth_conf, out.world_points, out.world_points_conf, out.pose_enc,
                            jnp.moveaxis(out.pose_iters, 0, 2))  # [B, T, It, 9] so every field is [B, T, ...]
        return (agg, cam), preds

    if remat:
        body = jax.checkpoint(body)
    _, preds = jax.lax.scan(body, (agg0, cam0), (jnp.arange(n), chunks))

    def merge(x):  # [n, B, T, ...] -> [B, S, ...]
        x = jnp.moveaxis(x, 0, 1)
        return x.reshape((b, s) + x.shape[3:])

    merged = SequenceOut(*(None if x is None else merge(x) for x in preds))
    return merged._replace(pose_iters=jnp.moveaxis(merged.pose_iters, 2, 0))  # [It, B, S, 9]
