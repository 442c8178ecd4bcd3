"""Alternating frame / global attention over per-frame tokens (architecture.md §1.3–1.6).

Global attention is frame-causal through the cache: the chunk's tokens attend to the cached keys (a
`GlobalContext` per layer: keys after qk-norm and RoPE, values, and a per-key bias) and bidirectionally to each
other. The caller owns the cache; this module only reads it and returns the chunk's own keys and values.
"""
from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax.numpy as jnp
import numpy as np
from jax import lax

from stac_jax.attention import AttentionImpl
from stac_jax.config import ModelConfig
from stac_jax.context_attention import CacheView, KVLayout
from stac_jax.model.encoder import DinoEncoder, normalize_images
from stac_jax.model.layers import F32, Block, block_index


class GlobalContext(NamedTuple):
    """What global layer l attends to besides the chunk itself."""

    k: jnp.ndarray  # [L, B, C, H, D] cached keys (post qk-norm + RoPE); [L, B, H, C, D] if head-major
    v: jnp.ndarray  # like k
    bias: jnp.ndarray  # [L, B, H, C] 0 plain, log n merged, -inf empty


class AggregatorOut(NamedTuple):
    layers: list  # per aggregator layer: [B, S, P, 2C] (frame ‖ global block output), None if not kept
    k: jnp.ndarray  # [L, B, S*P, H, D] the chunk's keys, to be cached
    v: jnp.ndarray  # [L, B, S*P, H, D]
    colsum: jnp.ndarray | None  # [L, B, H, C + S*P] softmax column sums (when asked)


def patch_positions(h: int, w: int, num_special: int):
    """[P, 2] int32 (y, x) RoPE positions of one frame: 0 for special tokens, 1 + grid index for patches."""
    ys, xs = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    grid = jnp.stack([ys.reshape(-1), xs.reshape(-1)], axis=-1) + 1
    return jnp.concatenate([jnp.zeros((num_special, 2), jnp.int32), grid.astype(jnp.int32)], axis=0)


class AggregatorLayer(nn.Module):
    """One aggregator layer (frame block, then global block over the chunk and the cache), as a scan step.

    carry: (tokens [B*S, P, C] f32, layer index [] int32, kept [K+1, B, S, P, 2C]: the outputs of the layers
    `keep` asks for; slot K collects the others); per-layer outputs: k, v [B, S*P, H, D], colsum or None."""

    cfg: ModelConfig
    dtype: jnp.dtype
    impl: AttentionImpl
    shape: tuple  # (B, S)
    keep: tuple  # layer indices whose outputs are kept
    need_colsum: bool = False
    kv_layout: KVLayout = KVLayout.TOKEN_MAJOR  # of the context's k, v

    @nn.compact
    def __call__(self, carry, pos, pos_global, context: GlobalContext, token_valid, own_mask):
        cfg = self.cfg
        b, s = self.shape
        c = cfg.embed_dim
        tokens, i, kept = carry
        p = tokens.shape[1]
        tokens, _, _ = Block(c, cfg.num_heads, cfg.mlp_ratio, 1e-5, True, cfg.rope_freq, self.dtype,
                             name="frame_blocks")(tokens, pos)
        frame_out = tokens.reshape(b, s, p, c)
        ctx = CacheView(context.k, context.v, context.bias, i, self.kv_layout)  # blocks read straight from [L, ...]
        g, (k, v), colsum = Block(c, cfg.num_heads, cfg.mlp_ratio, 1e-5, True, cfg.rope_freq, self.dtype, self.impl,
                                  name="global_blocks")(tokens.reshape(b, s * p, c), pos_global, ctx,
                                                        self.need_colsum, token_valid, own_mask)
        slot_of = np.full(cfg.depth, len(self.keep), np.int32)
        slot_of[list(self.keep)] = np.arange(len(self.keep), dtype=np.int32)
        out = jnp.concatenate([frame_out, g.reshape(b, s, p, c)], axis=-1)  # [B, S, P, 2C]
        kept = lax.dynamic_update_index_in_dim(kept, out.astype(kept.dtype), jnp.asarray(slot_of)[i], 0)
        return (g.reshape(b * s, p, c), i + 1, kept), (k, v, colsum)


class Aggregator(nn.Module):
    cfg: ModelConfig
    dtype: jnp.dtype = F32
    impl: AttentionImpl = AttentionImpl.AUTO
    kv_layout: KVLayout = KVLayout.TOKEN_MAJOR  # of the context's k, v (the cache's, cache/frames.py)

    @nn.compact
    def __call__(self, images, is_first, context: GlobalContext, need_colsum: bool = False,
                 frame_valid=None, keep_layers: tuple | None = None, causal_block: int | None = None) -> AggregatorOut:
        """images [B, S, H, W, 3] in [0, 1]; is_first [B, S] bool: frame uses the first-frame token slot;
        frame_valid [B, S] bool or None: invalid frames are masked out as global keys and colsum queries;
        keep_layers: the layer indices whose outputs `layers` holds (None: all); the others are None there;
        causal_block: None (the chunk's frames see each other) or T: the chunk is cut into blocks of T frames and
        a frame's global attention sees its own block and earlier ones only (besides the context), as if the
        blocks had been streamed one after another (the training forward, train/forward.py).

        The layers run as one `nn.scan` over params stacked along L (model/stacking.py), so the compiled step
        holds one layer whatever the depth."""
        cfg = self.cfg
        b, s, hh, ww, _ = images.shape
        h, w = hh // cfg.patch_size, ww // cfg.patch_size
        c = cfg.embed_dim
        r = cfg.num_register_tokens
        keep = tuple(range(cfg.depth)) if keep_layers is None else tuple(sorted(set(keep_layers)))
        camera_token = self.param("camera_token", nn.initializers.normal(1e-6), (1, 2, 1, c), F32)
        register_token = self.param("register_token", nn.initializers.normal(1e-6), (1, 2, r, c), F32)

        x = normalize_images(images).reshape(b * s, hh, ww, 3)
        patches = DinoEncoder(c, cfg.enc_depth, cfg.enc_heads, r, cfg.img_size, cfg.patch_size, cfg.mlp_ratio,
                              self.dtype, name="patch_embed")(x)  # [B*S, h*w, C]
        first = is_first.reshape(b * s, 1, 1)
        cam = jnp.where(first, camera_token[0, 0][None], camera_token[0, 1][None])  # [B*S, 1, C]
        reg = jnp.where(first, register_token[0, 0][None], register_token[0, 1][None])  # [B*S, r, C]
        tokens = jnp.concatenate([cam, reg, patches.astype(F32)], axis=1)  # [B*S, P, C]
        p = tokens.shape[1]
        pos = patch_positions(h, w, cfg.patch_start_idx)  # [P, 2]
        pos_global = jnp.tile(pos, (s, 1))  # [S*P, 2]: no temporal position
        token_valid = None if frame_valid is None else jnp.repeat(frame_valid.astype(bool), p, axis=1)  # [B, S*P]
        own_mask = None
        if causal_block is not None:
            block = np.repeat(block_index(s, causal_block), p)  # [S*P] causal block of each token
            own_mask = jnp.asarray(block[None, :] <= block[:, None])  # [S*P, S*P] query sees key

        scan = nn.scan(AggregatorLayer, variable_axes={"params": 0}, split_rngs={"params": True},
                       in_axes=(nn.broadcast,) * 5, length=cfg.depth)
        kept = jnp.zeros((len(keep) + 1, b, s, p, 2 * c), F32)
        (_, _, kept), (k, v, colsum) = scan(cfg, self.dtype, self.impl, (b, s), keep, need_colsum, self.kv_layout,
                                                  name="layers")(
            (tokens, jnp.zeros((), jnp.int32), kept), pos, pos_global, context, token_valid, own_mask)
        layers = [None] * cfg.depth
        for j, layer in enumerate(keep):
            layers[layer] = kept[j]
        return AggregatorOut(layers, k, v, colsum if need_colsum else None)
