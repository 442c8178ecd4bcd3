"""The torch state-dict key → Flax param path table, and the strict conversion that uses it.

Each rule is (regex on the torch key, Flax path template, transform). A torch key must match exactly one rule;
every Flax param must be filled exactly once; every shape must agree. Anything else stops the conversion with a
message naming the offending tensors.
"""
from __future__ import annotations

import re
from typing import Callable, Mapping

import numpy as np

IGNORED_PREFIXES = ("track_head.",)  # the track head is out of scope (architecture.md §1.10)


# Transforms return views; convert_state_dict makes the real arrays contiguous (shapes_only never copies).
def _linear(w):  # torch Linear (out, in) -> Dense kernel (in, out)
    return w.T


def _conv(w):  # torch Conv2d OIHW -> HWIO
    return w.transpose(2, 3, 1, 0)


def _conv_transpose(w):  # torch ConvTranspose2d (in, out, kh, kw) -> (kh, kw, in, out), see dpt_head.ConvTranspose
    return w.transpose(2, 3, 0, 1)


def _same(w):
    return w


# Leaves of a transformer Block (encoder, aggregator, camera trunk), relative to the block.
_BLOCK = [
    (r"norm(1|2)\.weight", r"norm\1/scale", _same),
    (r"norm(1|2)\.bias", r"norm\1/bias", _same),
    (r"attn\.(qkv|proj)\.weight", r"attn/\1/kernel", _linear),
    (r"attn\.(qkv|proj)\.bias", r"attn/\1/bias", _same),
    (r"attn\.(q_norm|k_norm)\.weight", r"attn/\1/scale", _same),
    (r"attn\.(q_norm|k_norm)\.bias", r"attn/\1/bias", _same),
    (r"ls(1|2)\.gamma", r"ls\1/gamma", _same),
    (r"mlp\.(fc1|fc2)\.weight", r"mlp/\1/kernel", _linear),
    (r"mlp\.(fc1|fc2)\.bias", r"mlp/\1/bias", _same),
]

_DPT = [
    (r"norm\.weight", r"norm/scale", _same),
    (r"norm\.bias", r"norm/bias", _same),
    (r"projects\.(\d)\.weight", r"projects_\1/kernel", _conv),
    (r"projects\.(\d)\.bias", r"projects_\1/bias", _same),
    (r"resize_layers\.([01])\.weight", r"resize_layers_\1/kernel", _conv_transpose),
    (r"resize_layers\.([01])\.bias", r"resize_layers_\1/bias", _same),
    (r"resize_layers\.3\.weight", r"resize_layers_3/kernel", _conv),
    (r"resize_layers\.3\.bias", r"resize_layers_3/bias", _same),
    (r"scratch\.(layer\d_rn)\.weight", r"scratch/\1/kernel", _conv),
    (r"scratch\.(refinenet\d)\.out_conv\.weight", r"scratch/\1/out_conv/kernel", _conv),
    (r"scratch\.(refinenet\d)\.out_conv\.bias", r"scratch/\1/out_conv/bias", _same),
    (r"scratch\.(refinenet\d)\.(resConfUnit\d)\.(conv\d)\.weight", r"scratch/\1/\2/\3/kernel", _conv),
    (r"scratch\.(refinenet\d)\.(resConfUnit\d)\.(conv\d)\.bias", r"scratch/\1/\2/\3/bias", _same),
    (r"scratch\.output_conv1\.weight", r"scratch/output_conv1/kernel", _conv),
    (r"scratch\.output_conv1\.bias", r"scratch/output_conv1/bias", _same),
    (r"scratch\.output_conv2\.([02])\.weight", r"output_conv2_\1/kernel", _conv),
    (r"scratch\.output_conv2\.([02])\.bias", r"output_conv2_\1/bias", _same),
]


def _nest(prefix_re: str, prefix_out: str, leaves):
    """Prefix every leaf rule; leaf group references are shifted past the prefix's own groups."""
    offset = re.compile(prefix_re).groups

    def shift(template: str) -> str:
        return re.sub(r"\\(\d)", lambda m: rf"\g<{int(m.group(1)) + offset}>", template)

    return [(prefix_re + lr, prefix_out + shift(lo), t) for lr, lo, t in leaves]


RULES: list[tuple[str, str, Callable]] = [
    (r"aggregator\.(camera_token|register_token)", r"aggregator/\1", _same),
    (r"aggregator\.patch_embed\.(cls_token|pos_embed|register_tokens|mask_token)", r"aggregator/patch_embed/\1", _same),
    (r"aggregator\.patch_embed\.patch_embed\.proj\.weight", r"aggregator/patch_embed/patch_embed/proj/kernel", _conv),
    (r"aggregator\.patch_embed\.patch_embed\.proj\.bias", r"aggregator/patch_embed/patch_embed/proj/bias", _same),
    (r"aggregator\.patch_embed\.norm\.weight", r"aggregator/patch_embed/norm/scale", _same),
    (r"aggregator\.patch_embed\.norm\.bias", r"aggregator/patch_embed/norm/bias", _same),
    *_nest(r"aggregator\.patch_embed\.blocks\.(?P<i>\d+)\.", r"aggregator/patch_embed/blocks_\g<i>/", _BLOCK),
    *_nest(r"aggregator\.(?P<kind>frame|global)_blocks\.(?P<i>\d+)\.", r"aggregator/\g<kind>_blocks_\g<i>/", _BLOCK),
    (r"camera_head\.empty_pose_tokens", r"camera_head/empty_pose_tokens", _same),
    *_nest(r"camera_head\.trunk\.(?P<i>\d+)\.", r"camera_head/trunk_\g<i>/", _BLOCK),
    (r"camera_head\.(token_norm|trunk_norm)\.weight", r"camera_head/\1/scale", _same),
    (r"camera_head\.(token_norm|trunk_norm)\.bias", r"camera_head/\1/bias", _same),
    (r"camera_head\.embed_pose\.weight", r"camera_head/embed_pose/kernel", _linear),
    (r"camera_head\.embed_pose\.bias", r"camera_head/embed_pose/bias", _same),
    (r"camera_head\.poseLN_modulation\.1\.weight", r"camera_head/poseLN_modulation_1/kernel", _linear),
    (r"camera_head\.poseLN_modulation\.1\.bias", r"camera_head/poseLN_modulation_1/bias", _same),
    (r"camera_head\.pose_branch\.(fc1|fc2)\.weight", r"camera_head/pose_branch/\1/kernel", _linear),
    (r"camera_head\.pose_branch\.(fc1|fc2)\.bias", r"camera_head/pose_branch/\1/bias", _same),
    *_nest(r"(?P<head>point_head|depth_head)\.", r"\g<head>/", _DPT),
]
_COMPILED = [(re.compile(r + r"\Z"), out, t) for r, out, t in RULES]


class ConversionError(ValueError):
    """A checkpoint does not match the model: names every unmapped, unfilled or mismatched tensor."""


def map_key(key: str) -> tuple[str, Callable] | None:
    """torch key -> (Flax path 'a/b/c', transform), or None if no rule matches."""
    hits = [(m, out, t) for rx, out, t in _COMPILED if (m := rx.match(key))]
    if len(hits) > 1:
        raise ConversionError(f"torch key {key!r} matches {len(hits)} rules (table bug)")
    if not hits:
        return None
    m, out, t = hits[0]
    return m.expand(out), t


def flatten_params(tree: Mapping, prefix: str = "") -> dict:
    flat = {}
    for k, v in tree.items():
        path = f"{prefix}/{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            flat.update(flatten_params(v, path))
        else:
            flat[path] = v
    return flat


def unflatten_params(flat: Mapping) -> dict:
    tree: dict = {}
    for path, v in flat.items():
        node = tree
        parts = path.split("/")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = v
    return tree


def convert_state_dict(state: Mapping[str, np.ndarray], target: Mapping, *, shapes_only: bool = False):
    """Map a torch state dict onto a Flax param tree `target` (arrays or ShapeDtypeStructs).

    Returns (params, ignored_keys). Raises ConversionError naming every problem found.
    With shapes_only=True the values of `state` may be anything with `.shape`; the result holds None leaves.
    """
    target_flat = flatten_params(target)
    filled: dict[str, object] = {}
    unmapped, mismatched, duplicate, ignored = [], [], [], []
    for key in sorted(state):
        if key.startswith(IGNORED_PREFIXES):
            ignored.append(key)
            continue
        hit = map_key(key)
        if hit is None or hit[0] not in target_flat:
            unmapped.append(key if hit is None else f"{key} -> {hit[0]} (no such model param)")
            continue
        path, transform = hit
        if path in filled:
            duplicate.append(f"{key} -> {path}")
            continue
        value = state[key]
        want = tuple(target_flat[path].shape)
        if shapes_only:
            got = tuple(transform(np.empty(tuple(value.shape), np.uint8)).shape) if value.shape else ()
            converted = None
        else:
            arr = np.asarray(value)
            if not np.issubdtype(arr.dtype, np.floating):
                mismatched.append(f"{key}: dtype {arr.dtype} is not floating point")
                continue
            converted = np.ascontiguousarray(transform(arr.astype(np.float32)))
            got = tuple(converted.shape)
        if got != want:
            mismatched.append(f"{key} -> {path}: checkpoint shape {tuple(value.shape)} gives {got}, model wants {want}")
            continue
        filled[path] = converted
    unfilled = sorted(set(target_flat) - set(filled))
    problems = []
    if unmapped:
        problems.append(f"{len(unmapped)} unknown checkpoint tensor(s): " + ", ".join(unmapped[:20]))
    if unfilled:
        problems.append(f"{len(unfilled)} model param(s) missing from the checkpoint: " + ", ".join(unfilled[:20]))
    if mismatched:
        problems.append(f"{len(mismatched)} shape/dtype mismatch(es): " + "; ".join(mismatched[:20]))
    if duplicate:
        problems.append("tensors mapped twice: " + ", ".join(duplicate[:20]))
    if problems:
        raise ConversionError("checkpoint does not match the model config:\n  " + "\n  ".join(problems))
    return unflatten_params(filled), ignored
