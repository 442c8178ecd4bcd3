"""Two layouts of the same params: per layer on disk (the converter's names), stacked along L in the model.

The model runs its aggregator layers and its encoder blocks as a scan over stacked params, so one block is
compiled once whatever the depth. Checkpoints keep the per-layer names the converter writes:

    stored (per layer)                         model (stacked, leading axis L)
    aggregator/frame_blocks_{i}/...            aggregator/layers/frame_blocks/...[i]
    aggregator/global_blocks_{i}/...           aggregator/layers/global_blocks/...[i]
    aggregator/patch_embed/blocks_{i}/...      aggregator/patch_embed/blocks/...[i]

`stack_layers` maps stored -> model (at load time, on the host); `unstack_layers` maps model -> stored (for the
restore target and for saving). Both work on arrays and on ShapeDtypeStructs.
"""
from __future__ import annotations

import re

import jax
import numpy as np

# (parent path, per-layer prefix, stacked path below the parent)
GROUPS = (
    (("aggregator",), "frame_blocks_", ("layers", "frame_blocks")),
    (("aggregator",), "global_blocks_", ("layers", "global_blocks")),
    (("aggregator", "patch_embed"), "blocks_", ("blocks",)),
)


def _node(tree, path):
    for key in path:
        tree = tree[key]
    return tree


def _stack(leaves):
    first = leaves[0]
    if isinstance(first, jax.ShapeDtypeStruct):
        return jax.ShapeDtypeStruct((len(leaves),) + tuple(first.shape), first.dtype)
    return np.stack([np.asarray(x) for x in leaves])


def _unstack(leaf, n: int):
    if isinstance(leaf, jax.ShapeDtypeStruct):
        return [jax.ShapeDtypeStruct(tuple(leaf.shape[1:]), leaf.dtype)] * n
    arr = np.asarray(leaf)
    return [arr[i] for i in range(n)]


def is_stacked(tree) -> bool:
    """True when the tree holds the model's stacked layout (checked on the aggregator's layers)."""
    return "layers" in tree.get("aggregator", {})


def stack_layers(tree) -> dict:
    """Stored (per-layer) params -> the model's stacked layout. Other entries are passed through unchanged."""
    out = _copy(tree)
    for parent, prefix, stacked in GROUPS:
        node = _node(out, parent)
        rx = re.compile(re.escape(prefix) + r"(\d+)\Z")
        idx = sorted(int(m.group(1)) for k in node if (m := rx.match(k)))
        if not idx:
            continue
        if idx != list(range(len(idx))):
            raise ValueError(f"{'/'.join(parent)}/{prefix}*: layers {idx} are not numbered 0..{len(idx) - 1}")
        layers = [node.pop(f"{prefix}{i}") for i in idx]
        target = node
        for key in stacked[:-1]:
            target = target.setdefault(key, {})
        target[stacked[-1]] = jax.tree.map(lambda *xs: _stack(xs), *layers,
                                           is_leaf=lambda x: isinstance(x, jax.ShapeDtypeStruct))
    return out


def unstack_layers(tree) -> dict:
    """The model's stacked params -> the stored per-layer layout (a tree already per layer is returned as is)."""
    if not is_stacked(tree):
        return tree
    out = _copy(tree)
    for parent, prefix, stacked in GROUPS:
        node = _node(out, parent)
        holder = _node(node, stacked[:-1]) if len(stacked) > 1 else node
        group = holder.pop(stacked[-1])
        leaves, treedef = jax.tree.flatten(group, is_leaf=lambda x: isinstance(x, jax.ShapeDtypeStruct))
        n = int(leaves[0].shape[0])
        per_leaf = [_unstack(x, n) for x in leaves]
        for i in range(n):
            node[f"{prefix}{i}"] = jax.tree.unflatten(treedef, [p[i] for p in per_leaf])
        if len(stacked) > 1 and not holder:
            node.pop(stacked[0])
    return out


def _copy(tree):
    """A copy of the dict structure (leaves shared), so the caller's tree is never modified."""
    if isinstance(tree, dict) or hasattr(tree, "items"):
        return {k: _copy(v) for k, v in tree.items()}
    return tree
