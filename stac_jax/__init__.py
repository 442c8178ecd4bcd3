"""stac-jax: STAC bounded-memory streaming 3D reconstruction (StreamVGGT / STream3R) in JAX.

Host side: `load`, `stream`, `stream_many`, `Session`, `CacheConfig`, `ModelConfig`, `load_images`.
Inside JAX programs (jit, lax.scan, sharding): `init_cache`, `step`, `preprocess` (see stac_jax/api.py).
"""
from stac_jax.step import StepOut, StreamCache  # noqa: I001  (before `step`: the function shadows the module)
from stac_jax.api import init_cache, preprocess, step
from stac_jax.checkpoint import Model, load
from stac_jax.config import CacheConfig, CameraCacheMode, ModelConfig, ModelKind
from stac_jax.io import load_images
from stac_jax.session import FrameResult, Session, stream, stream_many

__all__ = ["load", "stream", "stream_many", "Session", "CacheConfig", "ModelConfig", "ModelKind",
           "CameraCacheMode", "load_images", "Model", "FrameResult", "init_cache", "step", "preprocess",
           "StepOut", "StreamCache"]
__version__ = "0.1.0"
