"""Correspondence supervision of one global-attention head (an auxiliary training loss, `--match-weight`).

A model trained from scratch here has no DINO features to match frames with, and its camera head collapses to a
constant (docs/TRAINING.md, "Why the camera is not learnt"). This loss tells one head of one global-attention
layer where each patch of frame i is in the earlier frames: the ground truth gives, for a patch's centre pixel, its
3D point, and the patches of frames j < i that see it (projected inside the frame, not occluded). The loss is the
cross-entropy of the head's attention restricted to earlier frames' patches against that set,

    −log Σ_{b ∈ M(a)} softmax_b(q_a · k_b / √D)      over patches a with M(a) ≠ ∅,

so the head's output at a is (mostly) the value of the matching tokens: what a relative pose can be read from.
`contrast_loss` is the same cross-entropy on the cosine of the tokens themselves (the layer's input), a matcher
with no attention, RoPE or parameter of its own. No model or parameter change: the queries are recomputed from the layer's input (`ModelOut.layers`, the frame
block's output) with the layer's own params, the keys are the model's (`ModelOut.agg_k`, post-norm, post-RoPE);
`tests/test_train_matching.py` checks the recomputed keys equal the model's.

Shape letters: `B` batch, `S` frames, `P` tokens per frame, `M` patches per frame, `H` heads, `D` head dim.
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from stac_jax.config import ModelConfig
from stac_jax.model.aggregator import patch_positions
from stac_jax.model.layers import rope_2d

F32 = jnp.float32
OCCLUSION_TOLERANCE = 0.05  # a projected point is visible where its depth is within 5% of the frame's depth there


def match_targets(depth, world_points, valid, extrinsic, intrinsic, patch: int) -> np.ndarray:
    """One normalised sequence -> [S·M, S·M] bool: target[a, b] is True where patch b (of an earlier frame) holds
    the projection of patch a's centre point and sees it. depth [S, H, W], world_points [S, H, W, 3] (the
    frame the extrinsics map from), valid [S, H, W], extrinsic [S, 3, 4] w2c, intrinsic [S, 3, 3]."""
    s, h, w = depth.shape
    gh, gw = h // patch, w // patch
    cy, cx = np.arange(gh) * patch + patch // 2, np.arange(gw) * patch + patch // 2
    centre = world_points[:, cy][:, :, cx].reshape(s, gh * gw, 3).astype(np.float64)  # [S, M, 3]
    centre_ok = valid[:, cy][:, :, cx].reshape(s, gh * gw)
    target = np.zeros((s, gh * gw, s, gh * gw), bool)
    for j in range(s - 1):  # key frame j, query frames i > j
        cam = centre[j + 1:] @ extrinsic[j, :, :3].T.astype(np.float64) + extrinsic[j, :, 3]  # [S-j-1, M, 3]
        z = cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = intrinsic[j, 0, 0] * cam[..., 0] / z + intrinsic[j, 0, 2]
            v = intrinsic[j, 1, 1] * cam[..., 1] / z + intrinsic[j, 1, 2]
        inside = centre_ok[j + 1:] & (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        ui, vi = np.clip(np.nan_to_num(u), 0, w - 1).astype(int), np.clip(np.nan_to_num(v), 0, h - 1).astype(int)
        seen = depth[j][vi, ui]
        visible = inside & valid[j][vi, ui] & (np.abs(z - seen) <= OCCLUSION_TOLERANCE * seen)
        cell = (vi // patch) * gw + ui // patch  # [S-j-1, M]
        qi, qm = np.nonzero(visible)
        target[qi + j + 1, qm, j, cell[qi, qm]] = True
    return target.reshape(s * gh * gw, s * gh * gw)


def flow_targets(matches: np.ndarray, frames: int, grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """[S·M, S·M] match targets -> (flow [S·M, 2] float32, has [S·M] bool): for each patch with a match in the
    previous frame, where its centre point is there minus where it is here, in patches (row, column; the first
    match in raster order); 0 and False elsewhere (frame 0, unmatched patches)."""
    m = grid[0] * grid[1]
    flow, has = np.zeros((frames * m, 2), np.float32), np.zeros(frames * m, bool)
    for a in range(m, frames * m):
        prev = (a // m - 1) * m
        hits = np.flatnonzero(matches[a, prev:prev + m])
        if len(hits):
            here, there = a % m, hits[0]
            flow[a] = (there // grid[1] - here // grid[1], there % grid[1] - here % grid[1])
            has[a] = True
    return flow, has


def contrast_loss(layer_tokens, targets, cfg: ModelConfig, temperature: float):
    """A contrastive correspondence loss on the patch tokens themselves (no attention, no RoPE, no parameter):
    layer_tokens [B, S, P, 2C] (the first C channels: a layer's frame-block output, the global attention's input),
    targets [B, S·M, S·M] -> (loss, hit rate): for each patch with a match, the cross-entropy of the softmax over
    the earlier frames' patches of cos(z_a, z_b) / temperature against its matches (z: the centred, unit-norm
    token), and how often its most similar earlier patch is a match."""
    b, s, p, _ = layer_tokens.shape
    z = layer_tokens[:, :, cfg.patch_start_idx:, : cfg.embed_dim].reshape(b, s * (p - cfg.patch_start_idx), -1)
    z = z - jnp.mean(z, axis=-1, keepdims=True)
    z = z * jax.lax.rsqrt(jnp.sum(jnp.square(z), axis=-1, keepdims=True) + 1e-12)
    logits = jnp.einsum("bqc,bkc->bqk", z, z) / temperature  # [B, S·M, S·M]
    frame = np.repeat(np.arange(s), p - cfg.patch_start_idx)
    earlier = jnp.asarray(frame[None, :] < frame[:, None])
    has = jnp.any(targets, axis=-1)
    log_all = jax.nn.logsumexp(jnp.where(earlier, logits, -jnp.inf), axis=-1)
    log_match = jax.nn.logsumexp(jnp.where(targets, logits, -jnp.inf), axis=-1)
    count = jnp.maximum(jnp.sum(has), 1)
    best = jnp.argmax(jnp.where(earlier, logits, -jnp.inf), axis=-1)
    hit = jnp.take_along_axis(targets, best[..., None], axis=-1)[..., 0] & has
    return jnp.sum(jnp.where(has, log_all - jnp.where(has, log_match, 0.0), 0.0)) / count, jnp.sum(hit) / count


def flow_loss(layer_tokens, flow, has, cfg: ModelConfig):
    """Mean squared error between the first two channels of the global attention block's output at each patch
    (layer_tokens [B, S, P, 2C], channels C, C+1) and its flow [B, S·M, 2] where has [B, S·M]: a readable flow."""
    b, s, p, _ = layer_tokens.shape
    got = layer_tokens[:, :, cfg.patch_start_idx:, cfg.embed_dim:cfg.embed_dim + 2].reshape(b, -1, 2)
    err = jnp.sum(jnp.square(got - flow), axis=-1)
    return jnp.sum(jnp.where(has, err, 0.0)) / jnp.maximum(jnp.sum(has), 1)


def global_projections(params, cfg: ModelConfig, layer: int, tokens, pos):
    """Layer `layer`'s global-attention queries and keys, recomputed: tokens [B, N, C] (its frame block's output),
    pos [N, 2] -> (q, k) [B, N, H, D] (LayerNorm, the qkv projection, q/k-norm, RoPE: what `layers.Attention`
    does; the keys equal the model's own, tested)."""
    block = jax.tree.map(lambda x: x[layer], params["aggregator"]["layers"]["global_blocks"])
    b, n, c = tokens.shape
    x = nn.LayerNorm(epsilon=1e-5, dtype=F32).apply({"params": block["norm1"]}, tokens)
    qkv = x @ block["attn"]["qkv"]["kernel"] + block["attn"]["qkv"]["bias"]
    qkv = qkv.reshape(b, n, 3, cfg.num_heads, c // cfg.num_heads)
    q, k = (nn.LayerNorm(epsilon=1e-5, dtype=F32).apply({"params": block["attn"][name]}, qkv[:, :, i])
            for i, name in ((0, "q_norm"), (1, "k_norm")))
    return rope_2d(q, pos, cfg.rope_freq), rope_2d(k, pos, cfg.rope_freq)


def patch_index(cfg: ModelConfig, frames: int, tokens_per_frame: int) -> np.ndarray:
    """[S·M] the token index of each patch (frame-major), skipping every frame's camera and register tokens."""
    m = tokens_per_frame - cfg.patch_start_idx
    return (np.arange(frames)[:, None] * tokens_per_frame + cfg.patch_start_idx + np.arange(m)[None]).reshape(-1)


def match_logits(params, cfg: ModelConfig, layer: int, head: int, layer_tokens, keys, grid: tuple[int, int]):
    """layer_tokens [B, S, P, 2C] (ModelOut.layers[layer]), keys [B, S·P, H, D] (ModelOut.agg_k[layer]) ->
    (logits [B, S·M, S·M] of the head between patches, earlier [S·M, S·M] bool: key frame before query frame)."""
    b, s, p, _ = layer_tokens.shape
    pos = jnp.tile(patch_positions(*grid, cfg.patch_start_idx), (s, 1))  # [S·P, 2]
    q, _ = global_projections(params, cfg, layer, layer_tokens[..., : cfg.embed_dim].reshape(b, s * p, -1), pos)
    idx = patch_index(cfg, s, p)
    qh, kh = q[:, idx, head], keys[:, idx, head]  # [B, S·M, D]
    logits = jnp.einsum("bqd,bkd->bqk", qh, kh.astype(F32)) / np.sqrt(qh.shape[-1])
    frame = np.repeat(np.arange(s), len(idx) // s)
    return logits, jnp.asarray(frame[None, :] < frame[:, None])


def moved(targets, grid: tuple[int, int]):
    """targets [B, S·M, S·M] -> [B, S·M] bool: the patch has a match and none at its own grid position of an
    earlier frame (attending by position alone, RoPE's easy prior, cannot find it)."""
    m = grid[0] * grid[1]
    cell = np.arange(targets.shape[-1]) % m
    same = jnp.asarray(cell[:, None] == cell[None, :])  # [S·M, S·M] same grid position
    return jnp.any(targets, axis=-1) & ~jnp.any(targets & same, axis=-1)


def near(frames: int, grid: tuple[int, int], radius: int) -> np.ndarray:
    """[S·M, S·M] bool: the key patch is within `radius` patches (each axis) of the query's grid position."""
    cell = np.arange(frames * grid[0] * grid[1]) % (grid[0] * grid[1])
    row, col = cell // grid[1], cell % grid[1]
    return (np.abs(row[:, None] - row[None]) <= radius) & (np.abs(col[:, None] - col[None]) <= radius)


def match_loss(params, cfg: ModelConfig, layer: int, head: int, layer_tokens, keys, targets, grid: tuple[int, int],
               moved_only: bool = False, radius: int = 0):
    """layer_tokens [B, S, P, 2C] (ModelOut.layers[layer]), keys [B, S·P, H, D] (ModelOut.agg_k[layer]), targets
    [B, S·M, S·M] bool, grid (h, w) patches -> (loss, fraction of queries whose best earlier key is a target).
    `moved_only`: only the patches whose match moved off their grid position (`moved`) count. `radius` > 0: the
    softmax runs over the earlier keys within that many patches of the query's position (`near`), and only the
    targets there count, so that attending to the neighbourhood by position alone earns nothing: only content
    tells the match from its neighbours."""
    logits, earlier = match_logits(params, cfg, layer, head, layer_tokens, keys, grid)
    if radius > 0:
        earlier = earlier & jnp.asarray(near(layer_tokens.shape[1], grid, radius))
        targets = targets & earlier
    has = moved(targets, grid) if moved_only else jnp.any(targets, axis=-1)  # [B, S·M]
    log_all = jax.nn.logsumexp(jnp.where(earlier, logits, -jnp.inf), axis=-1)
    log_match = jax.nn.logsumexp(jnp.where(targets, logits, -jnp.inf), axis=-1)
    per_query = jnp.where(has, log_all - jnp.where(has, log_match, 0.0), 0.0)
    count = jnp.maximum(jnp.sum(has), 1)
    best = jnp.argmax(jnp.where(earlier, logits, -jnp.inf), axis=-1)
    hit = jnp.take_along_axis(targets, best[..., None], axis=-1)[..., 0] & has
    return jnp.sum(per_query) / count, jnp.sum(hit) / count
