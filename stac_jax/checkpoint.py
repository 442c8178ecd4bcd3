"""Converted checkpoints on disk: an orbax param tree plus `stac_jax.json` (format, model kind, config).

    OUT/
      stac_jax.json   {"format": "stac-jax-checkpoint", "version": 1, "model": "stream3r", "config": {...}}
      params/         orbax StandardCheckpointer directory
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stac_jax.config import ModelConfig, ModelKind, as_enum
from stac_jax.model.stacking import stack_layers, unstack_layers

FORMAT = "stac-jax-checkpoint"
VERSION = 1
META = "stac_jax.json"


class CheckpointError(ValueError):
    """A directory is not a readable stac-jax checkpoint."""


@dataclasses.dataclass(frozen=True)
class Model:
    """A loaded model: params (a Flax param tree of jax arrays), its config and which checkpoint family."""

    params: Any
    config: ModelConfig
    kind: ModelKind = ModelKind.STREAM3R
    source: str = ""


def param_shapes(cfg: ModelConfig, stacked: bool = False):
    """The param tree as ShapeDtypeStructs, without allocating weights (jax.eval_shape): the stored per-layer
    layout the converter writes (default), or the model's layer-stacked layout (model/stacking.py)."""
    from stac_jax.cache.frames import init_camera_slots, init_kv_slots
    from stac_jax.model.aggregator import GlobalContext
    from stac_jax.model.camera_head import CameraContext
    from stac_jax.model.vggt import CausalVGGT

    p = cfg.patch_size
    hh, ww = 2 * p, 2 * p
    tokens = cfg.tokens_per_frame(hh, ww)

    def init():
        agg = init_kv_slots(cfg.depth, 1, 1, tokens, cfg.num_heads, cfg.head_dim, jnp.float32)
        cam = init_camera_slots(cfg.cam_iterations, cfg.cam_trunk_depth, 1, 1, cfg.cam_heads,
                                2 * cfg.embed_dim // cfg.cam_heads)
        return CausalVGGT(cfg).init(jax.random.PRNGKey(0), jnp.zeros((1, 1, hh, ww, 3)), jnp.ones((1, 1), bool),
                                    GlobalContext(*agg), CameraContext(*cam))["params"]

    shapes = jax.eval_shape(init)
    return shapes if stacked else unstack_layers(shapes)


def _describe_mismatch(got, want, limit: int = 5) -> str:
    """Name the params whose (shape, dtype) differ between the restored tree and the config's tree."""
    flat_got = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(
        got, is_leaf=lambda x: isinstance(x, tuple))[0]}
    flat_want = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(
        want, is_leaf=lambda x: isinstance(x, tuple))[0]}
    bad = [f"{k} is {flat_got.get(k, 'absent')} in params/, the config wants {flat_want.get(k, 'none')}"
           for k in sorted(set(flat_got) | set(flat_want)) if flat_got.get(k) != flat_want.get(k)]
    more = f" (and {len(bad) - limit} more)" if len(bad) > limit else ""
    return "; ".join(bad[:limit]) + more


def save(path, params, cfg: ModelConfig, kind: ModelKind, *, extra: dict | None = None, overwrite: bool = False):
    """Write a checkpoint directory (per-layer layout; model-layout params are unstacked first). Refuses to
    touch an existing path unless overwrite=True."""
    import orbax.checkpoint as ocp

    params = unstack_layers(params)
    path = os.path.abspath(os.fspath(path))
    if os.path.exists(path):
        if not overwrite:
            raise FileExistsError(f"{path} already exists; pass overwrite=True (--force) to replace it")
        if not os.path.isfile(os.path.join(path, META)):
            raise CheckpointError(f"refusing to overwrite {path}: it is not a stac-jax checkpoint directory")
        import shutil

        shutil.rmtree(path)
    os.makedirs(path)
    meta = {"format": FORMAT, "version": VERSION, "model": kind.value, "config": cfg.to_dict(), **(extra or {})}
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(os.path.join(path, "params"), jax.tree.map(np.asarray, params))
        ckptr.wait_until_finished()
    with open(os.path.join(path, META), "w") as f:
        json.dump(meta, f, indent=1)


def read_meta(path) -> dict:
    path = os.fspath(path)
    if not os.path.isdir(path):
        raise CheckpointError(f"checkpoint directory not found: {path}")
    meta_path = os.path.join(path, META)
    if not os.path.isfile(meta_path):
        raise CheckpointError(f"{path} is not a stac-jax checkpoint (no {META}); convert one with `python -m convert`")
    try:
        with open(meta_path) as f:
            meta = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{meta_path} is unreadable: {e}") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{meta_path} is not a stac-jax checkpoint description")
    if meta.get("version") != VERSION:
        raise CheckpointError(f"{meta_path}: unsupported checkpoint version {meta.get('version')!r}")
    return meta


def load(path) -> Model:
    """Load a converted checkpoint directory into a `Model` (params on the default device, in the model's
    layer-stacked layout; the directory holds the converter's per-layer layout)."""
    import orbax.checkpoint as ocp

    meta = read_meta(path)
    try:
        cfg = ModelConfig.from_dict(meta["config"])
        kind = as_enum(ModelKind, meta["model"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: bad model description in {META}: {e}") from e
    target = param_shapes(cfg)
    params_dir = os.path.join(os.path.abspath(os.fspath(path)), "params")
    if not os.path.isdir(params_dir):
        raise CheckpointError(f"{path}: the params/ directory is missing")
    try:
        with ocp.StandardCheckpointer() as ckptr:
            params = ckptr.restore(params_dir, target)
    except Exception as e:
        raise CheckpointError(f"{path}: params do not restore against the model config: {e}") from e
    got = jax.tree.map(lambda x: (tuple(x.shape), str(x.dtype)), params)
    want = jax.tree.map(lambda x: (tuple(x.shape), str(x.dtype)), target)
    if jax.tree.structure(got) != jax.tree.structure(want) or got != want:
        raise CheckpointError(f"{path}: restored params do not match the model config in {META}: "
                              + _describe_mismatch(got, want))
    for leaf in jax.tree.leaves(params):
        if not np.isfinite(np.asarray(leaf)).all():  # numpy: a jnp check compiles once per leaf shape (~8 s)
            raise CheckpointError(f"{path}: params contain NaN or inf")
    params = jax.tree.map(jnp.asarray, stack_layers(params))
    return Model(params, cfg, kind, os.fspath(path))
