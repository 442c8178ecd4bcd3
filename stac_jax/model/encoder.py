"""DINOv2 ViT/14 with registers: the per-frame patch encoder (architecture.md §1.2)."""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from stac_jax.model.layers import F32, Block, layer_norm

RESNET_MEAN = (0.485, 0.456, 0.406)
RESNET_STD = (0.229, 0.224, 0.225)


def interpolate_pos_embed(pos_embed, h: int, w: int):
    """Resize the patch part of a [1, 1 + M*M, C] position table to an h×w grid (bicubic, antialiased, f32).

    Returns [1, 1 + h*w, C]. The table is returned unchanged for a square grid of the original size.
    """
    n = pos_embed.shape[1] - 1
    m = int(round(n ** 0.5))
    if m * m != n:
        raise ValueError(f"position table has {n} patch rows, not a square grid")
    if h * w == n and h == w:
        return pos_embed
    c = pos_embed.shape[-1]
    grid = pos_embed[0, 1:].astype(F32).reshape(m, m, c)  # rows = y
    grid = jax.image.resize(grid, (h, w, c), method="cubic", antialias=True)
    return jnp.concatenate([pos_embed[:, :1].astype(F32), grid.reshape(1, h * w, c)], axis=1)


class PatchEmbed(nn.Module):
    dim: int
    patch: int
    dtype: jnp.dtype = F32

    @nn.compact
    def __call__(self, x):  # [N, H, W, 3] -> [N, h*w, C]
        x = nn.Conv(self.dim, (self.patch, self.patch), strides=(self.patch, self.patch), padding="VALID",
                    dtype=self.dtype, param_dtype=F32, name="proj")(x)
        return x.reshape(x.shape[0], -1, self.dim)


class DinoEncoder(nn.Module):
    """Returns the normalised patch tokens `x_norm_patchtokens` [N, h*w, C] of normalised images [N, H, W, 3]."""

    dim: int
    depth: int
    num_heads: int
    num_registers: int
    img_size: int
    patch: int
    mlp_ratio: float = 4.0
    dtype: jnp.dtype = F32

    @nn.compact
    def __call__(self, x):
        n, hh, ww, _ = x.shape
        h, w = hh // self.patch, ww // self.patch
        m = self.img_size // self.patch
        cls = self.param("cls_token", nn.initializers.zeros, (1, 1, self.dim), F32)
        pos_embed = self.param("pos_embed", nn.initializers.zeros, (1, 1 + m * m, self.dim), F32)
        registers = self.param("register_tokens", nn.initializers.zeros, (1, self.num_registers, self.dim), F32)
        self.param("mask_token", nn.initializers.zeros, (1, self.dim), F32)  # kept for strict conversion; unused
        tokens = PatchEmbed(self.dim, self.patch, self.dtype, name="patch_embed")(x).astype(F32)
        tokens = jnp.concatenate([jnp.broadcast_to(cls, (n, 1, self.dim)), tokens], axis=1)
        tokens = tokens + interpolate_pos_embed(pos_embed, h, w)
        tokens = jnp.concatenate(
            [tokens[:, :1], jnp.broadcast_to(registers, (n, self.num_registers, self.dim)), tokens[:, 1:]], axis=1)
        # one block, scanned over its params stacked along the depth (model/stacking.py)
        blocks = nn.scan(lambda block, x, _: (block(x)[0], None), variable_axes={"params": 0},
                         split_rngs={"params": True}, length=self.depth)
        tokens, _ = blocks(Block(self.dim, self.num_heads, self.mlp_ratio, norm_eps=1e-6, dtype=self.dtype,
                                 name="blocks"), tokens, None)
        tokens = layer_norm(1e-6, "norm")(tokens)
        return tokens[:, 1 + self.num_registers:]


def normalize_images(images):
    """[..., H, W, 3] in [0, 1] -> ResNet-normalised (done inside the aggregator upstream)."""
    mean = jnp.asarray(RESNET_MEAN, F32)
    std = jnp.asarray(RESNET_STD, F32)
    return (images.astype(F32) - mean) / std
