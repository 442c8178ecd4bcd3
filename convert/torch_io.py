"""Safe reading of torch checkpoints: `.pth` (torch.load with weights_only=True) and `.safetensors`."""
from __future__ import annotations

import os
from typing import Mapping

import numpy as np

PREFIXES = ("module.", "model.", "net.")


class CheckpointReadError(ValueError):
    """The file cannot be read as a state dict of tensors."""


def _to_numpy(key, value):
    try:
        import torch
    except ImportError as e:  # pragma: no cover - the convert extra is missing
        raise CheckpointReadError("reading .pth files needs torch: pip install 'stac-jax[convert]'") from e
    if not isinstance(value, torch.Tensor):
        raise CheckpointReadError(f"checkpoint entry {key!r} is a {type(value).__name__}, not a tensor")
    return value.detach().to("cpu").float().numpy() if value.is_floating_point() else value.numpy()


def _unwrap(obj, path: str) -> Mapping:
    if not isinstance(obj, Mapping):
        raise CheckpointReadError(f"{path}: top-level object is a {type(obj).__name__}, not a state dict")
    for nest in ("model", "state_dict"):
        if nest in obj and isinstance(obj[nest], Mapping):
            return obj[nest]
    return obj


def strip_prefixes(state: Mapping[str, object]) -> dict:
    """Strip a common `module.` / `model.` / `net.` prefix (repeatedly, e.g. `net.module.`)."""
    state = dict(state)
    changed = True
    while changed and state:
        changed = False
        for p in PREFIXES:
            if all(k.startswith(p) for k in state):
                state = {k[len(p):]: v for k, v in state.items()}
                changed = True
    return state


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a `.pth`/`.pt`/`.bin` (torch zip pickle) or `.safetensors` file into {key: float32/int numpy array}."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointReadError(f"checkpoint not found: {path}")
    if path.endswith(".safetensors"):
        try:
            from safetensors.numpy import load_file
        except ImportError as e:  # pragma: no cover
            raise CheckpointReadError("reading .safetensors needs safetensors: pip install safetensors") from e
        try:
            raw = load_file(path)
        except Exception as e:
            raise CheckpointReadError(f"{path}: not a readable safetensors file ({e})") from e
        state = {k: (v.astype(np.float32) if np.issubdtype(v.dtype, np.floating) else v) for k, v in raw.items()}
        return strip_prefixes(state)
    try:
        import torch
    except ImportError as e:
        raise CheckpointReadError("reading .pth files needs torch: pip install 'stac-jax[convert]'") from e
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointReadError(f"{path}: cannot be loaded with torch.load(weights_only=True): {e}") from e
    state = _unwrap(obj, path)
    for k in state:
        if not isinstance(k, str):
            raise CheckpointReadError(f"{path}: state dict key {k!r} is not a string")
    return strip_prefixes({k: _to_numpy(k, v) for k, v in state.items()})
