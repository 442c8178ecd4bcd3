"""stac-jax: STAC bounded-memory streaming 3D reconstruction (StreamVGGT / STream3R) in JAX.

Public surface: `load`, `stream`, `Session`, `CacheConfig`, `ModelConfig`, `load_images`.
"""
from stac_jax.checkpoint import Model, load
from stac_jax.config import CacheConfig, CameraCacheMode, ModelConfig, ModelKind
from stac_jax.io import load_images
from stac_jax.session import FrameResult, Session, stream

__all__ = ["load", "stream", "Session", "CacheConfig", "ModelConfig", "ModelKind", "CameraCacheMode",
           "load_images", "Model", "FrameResult"]
__version__ = "0.1.0"
