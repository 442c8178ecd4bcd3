"""Pallas kernels for stac-jax (Triton-lowered; see `_backend.py` for why)."""
from pallas_kernels.biased_attention_kernel import BlockSizes, biased_attention
from pallas_kernels.reference import biased_attention_reference

__all__ = ["BlockSizes", "biased_attention", "biased_attention_reference"]
