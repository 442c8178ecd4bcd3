"""The one place that picks the Pallas GPU backend and hides JAX API differences.

Backend choice: **Triton-lowered Pallas** (`pl.pallas_call` + Triton compiler params).

- It runs on every NVIDIA GPU from Ampere on (A100, RTX 30xx/40xx, H100), which covers the GPUs
  the STAC authors used (RTX 3090, A100) and the H100 we benchmark on.
- The same kernel body runs on the CPU with `interpret=True`, so CI checks the exact code that
  runs on the GPU.
- Passing Triton compiler params to `pallas_call` pins the Triton lowering even where JAX's
  `jax_pallas_use_mosaic_gpu` flag would pick Mosaic GPU.
- Mosaic GPU (FA3-style, `wgmma`/TMA) is Hopper-only and bf16/f16-only; it would be faster on an
  H100 but is a separate kernel for later. Nothing outside this module names the backend.

API drift this module absorbs (oldest first):
  `jax.experimental.pallas.gpu.TritonCompilerParams`  (JAX ~0.4.31)
  `jax.experimental.pallas.triton.TritonCompilerParams`  (JAX ~0.4.36 - 0.5)
  `jax.experimental.pallas.triton.CompilerParams`  (JAX >= 0.6, including 0.10.x)
"""
from __future__ import annotations

import importlib
from typing import Any

import jax

BACKEND_NAME = "triton"

_CANDIDATES = (
    ("jax.experimental.pallas.triton", "CompilerParams"),
    ("jax.experimental.pallas.triton", "TritonCompilerParams"),
    ("jax.experimental.pallas.gpu", "TritonCompilerParams"),
)


def _find_params_class() -> Any:
    for module_name, attr in _CANDIDATES:
        try:
            module = importlib.import_module(module_name)
        except ImportError:
            continue
        cls = getattr(module, attr, None)
        if cls is not None:
            return cls
    return None


_PARAMS_CLASS = _find_params_class()


def compiler_params(num_warps: int, num_stages: int) -> Any:
    """Triton compiler params for `pl.pallas_call`, whatever this JAX version calls them."""
    if _PARAMS_CLASS is None:
        # Very old JAX took a nested dict instead of a params object.
        return dict(triton=dict(num_warps=num_warps, num_stages=num_stages))
    return _PARAMS_CLASS(num_warps=num_warps, num_stages=num_stages)


def gpu_available() -> bool:
    """True when JAX's default backend is a GPU (the only place the kernel runs natively)."""
    return jax.default_backend() == "gpu"
