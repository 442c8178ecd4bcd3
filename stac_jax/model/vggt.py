"""The Causal-VGGT model: encoder + aggregator + camera head + DPT depth and point heads, as one Flax module.

`CausalVGGT(cfg)(images, is_first, agg_ctx, cam_ctx)` runs one chunk of frames against the caches' contexts
and returns the predictions plus the chunk's own keys/values for the caller to cache.
"""
from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax.numpy as jnp

from stac_jax.attention import AttentionImpl
from stac_jax.config import ModelConfig
from stac_jax.context_attention import KVLayout
from stac_jax.model.aggregator import Aggregator, GlobalContext
from stac_jax.model.camera_head import CameraContext, CameraHead
from stac_jax.model.dpt_head import DPTHead
from stac_jax.model.encoder import normalize_images
from stac_jax.model.layers import F32


class ModelOut(NamedTuple):
    depth: jnp.ndarray  # [B, S, H, W]
    depth_conf: jnp.ndarray  # [B, S, H, W]
    world_points: jnp.ndarray  # [B, S, H, W, 3]
    world_points_conf: jnp.ndarray  # [B, S, H, W]
    pose_enc: jnp.ndarray  # [B, S, 9]
    agg_k: jnp.ndarray  # [L, B, S*P, H, D]
    agg_v: jnp.ndarray  # [L, B, S*P, H, D]
    agg_colsum: jnp.ndarray | None  # [L, B, H, C + S*P]
    cam_k: jnp.ndarray  # [It, Lc, B, S, Hc, Dc]
    cam_v: jnp.ndarray
    layers: list | None  # aggregator layer outputs [B, S, P, 2C], when asked
    pose_iters: jnp.ndarray | None = None  # [It, B, S, 9] pre-activation pose after each camera iteration


class CausalVGGT(nn.Module):
    cfg: ModelConfig
    dtype: jnp.dtype = F32
    shared_camera_cache: bool = False
    attention: AttentionImpl = AttentionImpl.AUTO  # the cache attention: Pallas kernel on GPU, XLA elsewhere
    kv_layout: KVLayout = KVLayout.TOKEN_MAJOR  # of agg_ctx's k, v (cache/frames.py)

    def setup(self):
        cfg = self.cfg
        self.aggregator = Aggregator(cfg, self.dtype, self.attention, self.kv_layout)
        self.camera_head = CameraHead(2 * cfg.embed_dim, cfg.cam_heads, cfg.cam_trunk_depth, cfg.cam_iterations,
                                      self.shared_camera_cache, self.attention)
        dpt = dict(features=cfg.dpt_features, out_channels=cfg.dpt_out_channels, layers=cfg.dpt_layers,
                   patch=cfg.patch_size, patch_start_idx=cfg.patch_start_idx)
        self.point_head = DPTHead(output_dim=4, activation="inv_log", **dpt)
        self.depth_head = DPTHead(output_dim=2, activation="exp", **dpt)

    def __call__(self, images, is_first, agg_ctx: GlobalContext, cam_ctx: CameraContext,
                 need_colsum: bool = False, return_layers: bool = False, frame_valid=None,
                 causal_block: int | None = None, head_frames=None) -> ModelOut:
        """images [B, S, H, W, 3] in [0, 1]; is_first [B, S] bool (first frame of the stream);
        frame_valid [B, S] bool or None (all valid): invalid frames (padding of a partial chunk, a finished
        stream) are masked out as keys of every global and camera-trunk attention and their queries add nothing
        to the column sums, so valid frames' outputs equal those of a chunk without them; their own outputs are
        don't-care (finite). causal_block None or T (needs AttentionImpl.XLA_DENSE): the chunk is run as S/T
        blocks of T frames, each attending to the context, itself and the earlier blocks only, which equals
        streaming the blocks one after another (the whole-sequence training forward, train/forward.py).
        head_frames [K] int or None (all S): the depth and point heads run on these frames only (training), so
        depth/points and their confidences are [B, K, ...]; the camera head and the caches cover every frame."""
        b, s, hh, ww, _ = images.shape
        if frame_valid is not None and tuple(frame_valid.shape) != (b, s):
            raise ValueError(f"frame_valid must have shape [B, S] = {(b, s)}, got {tuple(frame_valid.shape)}")
        keep = None if return_layers else tuple(self.cfg.dpt_layers) + (self.cfg.depth - 1,)
        agg = self.aggregator(images, is_first, agg_ctx, need_colsum, frame_valid, keep, causal_block)
        layers = [None if x is None else x.astype(F32) for x in agg.layers]  # heads run in float32, as upstream
        cam = self.camera_head(layers[-1][:, :, 0], cam_ctx, frame_valid, causal_block)
        head_layers = layers if head_frames is None else [
            None if x is None else jnp.take(x, head_frames, axis=1) for x in layers]  # [B, K, T, C] each
        pts, pts_conf = self.point_head(head_layers, hh, ww)
        dep, dep_conf = self.depth_head(head_layers, hh, ww)
        shp = (b, s if head_frames is None else head_frames.shape[0], hh, ww)
        return ModelOut(dep.reshape(shp), dep_conf.reshape(shp), pts.reshape(shp + (3,)), pts_conf.reshape(shp),
                        cam.pose_enc, agg.k, agg.v, agg.colsum, cam.k, cam.v, layers if return_layers else None,
                        cam.pose_iters)


def encoder_tokens(params, cfg: ModelConfig, images):
    """DINOv2 `x_norm_patchtokens` of images [N, H, W, 3] in [0, 1] -> [N, h*w, C]."""
    from stac_jax.model.encoder import DinoEncoder

    enc = DinoEncoder(cfg.embed_dim, cfg.enc_depth, cfg.enc_heads, cfg.num_register_tokens, cfg.img_size,
                      cfg.patch_size, cfg.mlp_ratio)
    return enc.apply({"params": params["aggregator"]["patch_embed"]}, normalize_images(images))
