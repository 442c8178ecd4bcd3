"""Camera head: iterative pose refinement over the frames' camera tokens, with its own cache (§1.7)."""
from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax.numpy as jnp

from stac_jax.attention import AttentionImpl
from stac_jax.model.layers import F32, Block, Mlp, block_index, layer_norm


class CameraContext(NamedTuple):
    """Cached camera-trunk keys and values. I = iterations (per_iteration) or 1 (shared)."""

    k: jnp.ndarray  # [I, Lc, B, Cc, Hc, Dc]
    v: jnp.ndarray  # [I, Lc, B, Cc, Hc, Dc]
    bias: jnp.ndarray  # [I, B, Cc] 0 valid, -inf empty


class CameraOut(NamedTuple):
    pose_enc: jnp.ndarray  # [B, S, 9] activated pose encoding of the last iteration
    k: jnp.ndarray  # [It, Lc, B, S, Hc, Dc] the chunk's keys per iteration and layer
    v: jnp.ndarray
    pose_iters: jnp.ndarray  # [It, B, S, 9] pre-activation encoding after each iteration (the training loss's)


def activate_pose(pred):
    """absT_quaR_FoV: translation and quaternion linear, FoV through ReLU."""
    return jnp.concatenate([pred[..., :7], jnp.maximum(pred[..., 7:9], 0.0)], axis=-1)


class CameraHead(nn.Module):
    dim: int  # 2C
    num_heads: int
    trunk_depth: int
    iterations: int = 4
    shared_cache: bool = False  # upstream StreamVGGT.inference: all iterations append to one cache per layer
    impl: AttentionImpl = AttentionImpl.AUTO

    @nn.compact
    def __call__(self, cam_tokens, context: CameraContext, frame_valid=None,
                 causal_block: int | None = None) -> CameraOut:
        """cam_tokens [B, S, 2C] (camera token of each frame, last aggregator layer); frame_valid [B, S] bool or
        None: invalid frames are masked out as keys of the trunk attention; causal_block None or T: a frame's
        trunk attention sees only its own and earlier blocks of T frames of the chunk (besides the context)."""
        b, s, _ = cam_tokens.shape
        own_mask = None
        if causal_block is not None:
            if self.shared_cache:
                raise ValueError("causal_block is the training forward's; it has no shared camera cache")
            blk = block_index(s, causal_block)
            own_mask = jnp.asarray(blk[None, :] <= blk[:, None])  # [S, S] query frame sees key frame
        own_bias = (jnp.zeros((b, s), F32) if frame_valid is None
                    else jnp.where(frame_valid, 0.0, -jnp.inf).astype(F32))  # [B, S] the chunk's own keys
        hc = self.num_heads
        empty = self.param("empty_pose_tokens", nn.initializers.zeros, (1, 1, 9), F32)
        embed_pose = nn.Dense(self.dim, param_dtype=F32, name="embed_pose")
        modulation = nn.Dense(3 * self.dim, param_dtype=F32, name="poseLN_modulation_1")
        adaln = layer_norm(1e-6, "adaln_norm", affine=False)
        trunk = [Block(self.dim, hc, 4.0, 1e-5, impl=self.impl, name=f"trunk_{i}") for i in range(self.trunk_depth)]
        trunk_norm = layer_norm(1e-5, "trunk_norm")
        pose_branch = Mlp(self.dim // 2, 9, name="pose_branch")

        t = layer_norm(1e-5, "token_norm")(cam_tokens.astype(F32))
        pred = None
        all_k, all_v, preds = [], [], []
        for it in range(self.iterations):
            inp = embed_pose(jnp.broadcast_to(empty, (b, s, 9)) if it == 0 else pred)
            shift, scale, gate = jnp.split(modulation(nn.silu(inp)), 3, axis=-1)
            x = gate * (adaln(t) * (1 + scale) + shift) + t
            it_k, it_v = [], []
            for l, block in enumerate(trunk):
                if self.shared_cache:
                    ck, cv, cb = context.k[0, l], context.v[0, l], context.bias[0]
                    if it:  # earlier iterations of this chunk were appended to the same cache
                        ck = jnp.concatenate([ck] + [all_k[j][l] for j in range(it)], axis=1)
                        cv = jnp.concatenate([cv] + [all_v[j][l] for j in range(it)], axis=1)
                        cb = jnp.concatenate([cb] + [own_bias] * it, axis=1)
                else:
                    ck, cv, cb = context.k[it, l], context.v[it, l], context.bias[it]
                bias = jnp.broadcast_to(cb[:, None, :], (b, hc, cb.shape[-1]))
                x, (k, v), _ = block(x, None, (ck, cv, bias), token_valid=frame_valid, own_mask=own_mask)
                it_k.append(k)
                it_v.append(v)
            all_k.append(it_k)
            all_v.append(it_v)
            delta = pose_branch(trunk_norm(x))
            pred = delta if pred is None else pred + delta
            preds.append(pred)
        k = jnp.stack([jnp.stack(ks) for ks in all_k])  # [It, Lc, B, S, Hc, Dc]
        v = jnp.stack([jnp.stack(vs) for vs in all_v])
        return CameraOut(activate_pose(pred), k, v, jnp.stack(preds))
