"""The correspondence loss (train/matching.py): its targets against a per-pixel projection loop, its recomputed
keys against the model's own, its value against a plain softmax, and a training step that uses it."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stac_jax.attention import AttentionImpl
from stac_jax.model.aggregator import patch_positions
from stac_jax.model.vggt import CausalVGGT
from stac_jax.train.data import DataConfig, make_batch, normalise, to_device
from stac_jax.train.forward import causal_forward
from stac_jax.train.loop import TrainConfig, fresh_state, init_params, train_step_for
from stac_jax.train.losses import LossConfig
from stac_jax.train.matching import contrast_loss, flow_loss, global_projections, match_loss, match_targets, patch_index
from stac_jax.train.sizes import ModelSize, model_config
from stac_jax.eval.synthetic.training import make_sequence

S, RES, PATCH = 3, 56, 14
DATA = DataConfig(frames=S, height=RES, width=RES, max_step_deg=15.0, matches=True)
MICRO = model_config(ModelSize.MICRO, img_size=RES)


def _plain_targets(depth, points, valid, ext, k) -> np.ndarray:
    """One query patch and one earlier frame at a time: project the centre point, look it up, compare depths."""
    g = RES // PATCH
    out = np.zeros((S * g * g, S * g * g), bool)
    for i in range(S):
        for m in range(g * g):
            y, x = (m // g) * PATCH + PATCH // 2, (m % g) * PATCH + PATCH // 2
            if not valid[i, y, x]:
                continue
            for j in range(i):
                cam = ext[j, :, :3].astype(np.float64) @ points[i, y, x] + ext[j, :, 3]
                if cam[2] <= 1e-6:
                    continue
                u = k[j, 0, 0] * cam[0] / cam[2] + k[j, 0, 2]
                v = k[j, 1, 1] * cam[1] / cam[2] + k[j, 1, 2]
                if not (0 <= u < RES and 0 <= v < RES):
                    continue
                ui, vi = int(u), int(v)
                if valid[j, vi, ui] and abs(cam[2] - depth[j, vi, ui]) <= 0.05 * depth[j, vi, ui]:
                    out[i * g * g + m, j * g * g + (vi // PATCH) * g + ui // PATCH] = True
    return out


def test_match_targets_equal_a_plain_projection_loop_and_respect_time():
    seq = make_sequence(17, S, RES, RES, 15.0)
    depth, points, ext, _ = normalise(seq)
    got = match_targets(depth, points, seq.valid, ext, seq.intrinsic, PATCH)
    np.testing.assert_array_equal(got, _plain_targets(depth, points, seq.valid, ext, seq.intrinsic))
    assert got.sum() > 10  # small steps: most patches are seen again
    frame = np.repeat(np.arange(S), (RES // PATCH) ** 2)
    assert not got[frame[:, None] <= frame[None, :]].any()  # only earlier frames are targets
    assert np.array_equal(make_batch(DATA, 0).matches.shape, (1, S * 16, S * 16))
    assert make_batch(dataclasses.replace(DATA, matches=False), 0).matches is None


def test_recomputed_keys_equal_the_models_and_the_loss_is_a_plain_softmax_cross_entropy():
    params = init_params(MICRO, 3)
    batch = to_device(make_batch(DATA, 1))
    out = causal_forward(CausalVGGT(MICRO, attention=AttentionImpl.XLA_DENSE), params, batch.images, 1,
                         return_layers=True)
    p = out.layers[0].shape[2]
    pos = jnp.tile(patch_positions(RES // PATCH, RES // PATCH, MICRO.patch_start_idx), (S, 1))
    for layer in range(MICRO.depth):
        tokens = out.layers[layer][..., : MICRO.embed_dim].reshape(1, S * p, -1)
        q, k = global_projections(params, MICRO, layer, tokens, pos)
        np.testing.assert_allclose(k, out.agg_k[layer], atol=1e-5)
    layer, head = 1, 1
    q, _ = global_projections(params, MICRO, layer, out.layers[layer][..., : MICRO.embed_dim].reshape(1, S * p, -1),
                              pos)
    idx = patch_index(MICRO, S, p)
    qh, kh, t = np.asarray(q[0, idx, head]), np.asarray(out.agg_k[layer][0, idx, head]), np.asarray(batch.matches[0])
    m = len(idx) // S
    losses, hits, moved = [], [], []
    for a in range(len(idx)):
        if not t[a].any():
            continue
        keys = np.arange((a // m) * m)  # the earlier frames' patches
        logits = kh[keys] @ qh[a] / np.sqrt(qh.shape[-1])
        prob = np.exp(logits - logits.max()) / np.exp(logits - logits.max()).sum()
        losses.append(-np.log(prob[t[a, keys]].sum()))
        hits.append(t[a, keys[np.argmax(logits)]])
        moved.append(not any(t[a, j * m + a % m] for j in range(a // m)))  # no match at its own grid position
    grid = (RES // PATCH, RES // PATCH)
    ce, hit = match_loss(params, MICRO, layer, head, out.layers[layer], out.agg_k[layer], batch.matches, grid)
    assert float(ce) == pytest.approx(np.mean(losses), rel=1e-4)
    assert float(hit) == pytest.approx(np.mean(hits))
    moved = np.asarray(moved)
    assert 0 < moved.sum() < len(moved)  # the batch has both kinds, so the filter is tested
    ce, hit = match_loss(params, MICRO, layer, head, out.layers[layer], out.agg_k[layer], batch.matches, grid,
                         moved_only=True)
    assert float(ce) == pytest.approx(np.mean(np.asarray(losses)[moved]), rel=1e-4)
    assert float(hit) == pytest.approx(np.mean(np.asarray(hits)[moved]))
    g, radius = RES // PATCH, 1
    near_losses, near_hits = [], []
    for a in range(len(idx)):
        keys = np.array([b for b in range((a // m) * m)
                         if abs(b % m // g - a % m // g) <= radius and abs(b % m % g - a % m % g) <= radius], int)
        if not t[a, keys].any():
            continue
        logits = kh[keys] @ qh[a] / np.sqrt(qh.shape[-1])
        prob = np.exp(logits - logits.max()) / np.exp(logits - logits.max()).sum()
        near_losses.append(-np.log(prob[t[a, keys]].sum()))
        near_hits.append(t[a, keys[np.argmax(logits)]])
    assert 0 < len(near_losses) <= len(losses) and np.mean(near_losses) < np.mean(losses)  # fewer rivals
    ce, hit = match_loss(params, MICRO, layer, head, out.layers[layer], out.agg_k[layer], batch.matches, grid,
                         radius=radius)
    assert float(ce) == pytest.approx(np.mean(near_losses), rel=1e-4)
    assert float(hit) == pytest.approx(np.mean(near_hits))


def test_a_step_with_the_match_loss_lowers_it_and_bad_settings_are_refused():
    cfg = TrainConfig(size=ModelSize.MICRO, data=DATA, steps=10,
                      loss=LossConfig(match_weight=1.0, match_layer=1, camera_weight=0.0, depth_weight=0.0,
                                      point_weight=0.0))
    _, step = train_step_for(cfg)
    params, opt = fresh_state(cfg)
    batch = to_device(make_batch(DATA, 2))
    history = []
    for _ in range(6):
        params, opt, metrics = step(params, opt, batch)
        history.append(float(metrics["match_ce"]))
    assert history[-1] < history[0] - 0.05, history
    with pytest.raises(ValueError, match="need data.matches=True"):
        TrainConfig(size=ModelSize.MICRO, data=dataclasses.replace(DATA, matches=False),
                    loss=LossConfig(match_weight=1.0))
    with pytest.raises(ValueError, match=r"match_layer must be in \[0, 2\)"):
        TrainConfig(size=ModelSize.MICRO, data=DATA, loss=LossConfig(match_weight=1.0, match_layer=2))
    with pytest.raises(ValueError, match="match_weight must be a finite number"):
        LossConfig(match_weight=-1.0)


def test_flow_targets_and_flow_loss_against_plain_loops():
    batch = make_batch(DATA, 4)
    g = RES // PATCH
    matches, flow, has = batch.matches[0], batch.flow[0], batch.flow_valid[0]
    for a in range(S * g * g):
        i, here = divmod(a, g * g)
        prev = [b for b in range(g * g) if i > 0 and matches[a, (i - 1) * g * g + b]]
        assert has[a] == bool(prev)
        if prev:
            assert tuple(flow[a]) == (prev[0] // g - here // g, prev[0] % g - here % g)
        else:
            assert tuple(flow[a]) == (0, 0)
    assert has.sum() > 5 and not has[: g * g].any()  # frame 0 has no previous frame
    rng = np.random.default_rng(0)
    p = MICRO.patch_start_idx + g * g
    tokens = rng.standard_normal((1, S, p, 2 * MICRO.embed_dim)).astype(np.float32)
    got = tokens[0, :, MICRO.patch_start_idx:, MICRO.embed_dim:MICRO.embed_dim + 2].reshape(-1, 2)
    expect = np.mean(np.sum((got - flow) ** 2, axis=-1)[has])
    assert float(flow_loss(jnp.asarray(tokens), jnp.asarray(batch.flow), jnp.asarray(batch.flow_valid), MICRO)) \
        == pytest.approx(expect, rel=1e-5)


def test_the_flow_loss_reads_the_layer_it_is_given():
    batch = to_device(make_batch(DATA, 5))
    cfg = TrainConfig(size=ModelSize.MICRO, data=DATA, steps=10,
                      loss=LossConfig(flow_weight=1.0, match_layer=0, flow_layer=1))
    assert cfg.loss.flow_at == 1 and LossConfig(match_layer=1).flow_at == 1
    params, opt = fresh_state(cfg)
    out = causal_forward(CausalVGGT(MICRO, attention=AttentionImpl.XLA_DENSE), params, batch.images, 1,
                         return_layers=True)
    want = [float(flow_loss(out.layers[layer], batch.flow, batch.flow_valid, MICRO)) for layer in (0, 1)]
    assert abs(want[0] - want[1]) > 1e-3  # the two layers' losses differ, so the check below can tell them apart
    _, step = train_step_for(cfg)
    _, _, metrics = step(params, opt, batch)
    assert float(metrics["flow_mse"]) == pytest.approx(want[1], rel=1e-5)
    with pytest.raises(ValueError, match=r"flow_layer must be in \[0, 2\) or -1, got 2"):
        TrainConfig(size=ModelSize.MICRO, data=DATA, loss=LossConfig(flow_weight=1.0, flow_layer=2))
    with pytest.raises(ValueError, match="flow_layer must be a layer index or -1"):
        LossConfig(flow_layer=-2)


def test_contrast_loss_is_a_plain_cosine_softmax_and_a_step_lowers_it():
    params = init_params(MICRO, 4)
    batch = to_device(make_batch(DATA, 3))
    out = causal_forward(CausalVGGT(MICRO, attention=AttentionImpl.XLA_DENSE), params, batch.images, 1,
                         return_layers=True)
    layer, tau = 1, 0.2
    tokens = np.asarray(out.layers[layer][0, :, MICRO.patch_start_idx:, : MICRO.embed_dim], np.float64)
    z = tokens.reshape(-1, MICRO.embed_dim)
    z = z - z.mean(axis=1, keepdims=True)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    t, m = np.asarray(batch.matches[0]), z.shape[0] // S
    losses, hits = [], []
    for a in range(len(z)):
        if not t[a].any():
            continue
        keys = np.arange((a // m) * m)
        logits = z[keys] @ z[a] / tau
        prob = np.exp(logits - logits.max()) / np.exp(logits - logits.max()).sum()
        losses.append(-np.log(prob[t[a, keys]].sum()))
        hits.append(t[a, keys[np.argmax(logits)]])
    ce, hit = contrast_loss(out.layers[layer], batch.matches, MICRO, tau)
    assert float(ce) == pytest.approx(np.mean(losses), rel=1e-4)
    assert float(hit) == pytest.approx(np.mean(hits))
    cfg = TrainConfig(size=ModelSize.MICRO, data=DATA, steps=10,
                      loss=LossConfig(contrast_weight=1.0, match_layer=layer, camera_weight=0.0, depth_weight=0.0,
                                      point_weight=0.0))
    _, step = train_step_for(cfg)
    state = fresh_state(cfg)
    history = []
    for _ in range(6):
        *state, metrics = step(*state, batch)
        history.append(float(metrics["contrast_ce"]))
    assert history[-1] < history[0] - 0.05, history
    with pytest.raises(ValueError, match="contrast_temperature must be a positive finite number"):
        LossConfig(contrast_weight=1.0, contrast_temperature=0.0)
    with pytest.raises(ValueError, match="need data.matches=True"):
        TrainConfig(size=ModelSize.MICRO, data=dataclasses.replace(DATA, matches=False),
                    loss=LossConfig(contrast_weight=1.0))
