"""The aggregator layers and encoder blocks run as a scan over layer-stacked params (issue 12 part 5).

The compiled program must not grow with depth: the lowered StableHLO of the tiny model at depth 2 and at depth 8
(encoder 2 and 8 blocks) differ by less than 5% in size (the unrolled model of before grew 1.7x: 0.56 -> 0.97 MB). The stored per-layer layout
and the model's stacked layout convert into each other exactly.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from stac_jax.cache.frames import init_camera_slots, init_kv_slots
from stac_jax.checkpoint import param_shapes
from stac_jax.config import ModelConfig
from stac_jax.model.aggregator import GlobalContext
from stac_jax.model.camera_head import CameraContext
from stac_jax.model.stacking import is_stacked, stack_layers, unstack_layers
from stac_jax.model.vggt import CausalVGGT


def lowered_size(cfg: ModelConfig) -> int:
    hh, ww = 28, 42
    p = cfg.tokens_per_frame(hh, ww)
    params = param_shapes(cfg, stacked=True)
    agg = init_kv_slots(cfg.depth, 1, 3, p, cfg.num_heads, cfg.head_dim, jnp.float32)
    cam = init_camera_slots(cfg.cam_iterations, cfg.cam_trunk_depth, 1, 3, cfg.cam_heads,
                            2 * cfg.embed_dim // cfg.cam_heads)
    model = CausalVGGT(cfg)
    fn = jax.jit(lambda prm, img: model.apply({"params": prm}, img, jnp.zeros((1, 1), bool), GlobalContext(*agg),
                                              CameraContext(*cam), need_colsum=True))
    return len(fn.lower(params, jax.ShapeDtypeStruct((1, 1, hh, ww, 3), jnp.float32)).as_text())


def test_program_size_does_not_grow_with_depth():
    base = ModelConfig.tiny()
    shallow = dataclasses.replace(base, depth=2, enc_depth=2, dpt_layers=(0, 1, 1, 1))
    deep = dataclasses.replace(base, depth=8, enc_depth=8, dpt_layers=(1, 3, 5, 7))
    small, big = lowered_size(shallow), lowered_size(deep)
    assert big <= 1.05 * small, (small, big)


def test_stacked_and_per_layer_layouts_round_trip():
    cfg = ModelConfig.tiny()
    stored = param_shapes(cfg)
    assert "frame_blocks_3" in stored["aggregator"] and not is_stacked(stored)
    stacked = param_shapes(cfg, stacked=True)
    assert stacked["aggregator"]["layers"]["global_blocks"]["attn"]["qkv"]["kernel"].shape[0] == cfg.depth
    assert stacked["aggregator"]["patch_embed"]["blocks"]["norm1"]["scale"].shape == (cfg.enc_depth, cfg.embed_dim)
    assert jax.tree.structure(stack_layers(stored)) == jax.tree.structure(stacked)
    assert jax.tree.structure(unstack_layers(stacked)) == jax.tree.structure(stored)
    # values: a per-layer tree with distinct numbers survives stack -> unstack unchanged
    leaves, treedef = jax.tree.flatten(stored)
    values = jax.tree.unflatten(treedef, [np.full(x.shape, i, np.float32) for i, x in enumerate(leaves)])
    again = unstack_layers(stack_layers(values))
    for a, b in zip(jax.tree.leaves(values), jax.tree.leaves(again)):
        np.testing.assert_array_equal(a, b)
    # the stacked leaf of layer i holds layer i's values
    st = stack_layers(values)
    np.testing.assert_array_equal(st["aggregator"]["layers"]["frame_blocks"]["ls1"]["gamma"][2],
                                  values["aggregator"]["frame_blocks_2"]["ls1"]["gamma"])
