"""The pure functional API, for use inside JAX programs (jit, lax.scan, sharding).

Shape legend: B streams (independent videos), T frames per chunk, H×W frame size in pixels (multiples of 14).

    cache = stac_jax.init_cache(model, CacheConfig.stac(), batch=B, chunk=T, height=H, width=W)
    out, cache = stac_jax.step(model.params, cache, frames, frame_valid)  # frames [B, T, H, W, 3] in [0, 1]

`step` is pure and jittable (`jax.jit(stac_jax.step, donate_argnums=1)`), and fits the body of `jax.lax.scan`
over chunks:

    def body(cache, chunk):                       # chunk [B, T, H, W, 3]
        out, cache = stac_jax.step(params, cache, chunk)
        return cache, out
    cache, outs = jax.lax.scan(body, cache, chunks)  # chunks [K, B, T, H, W, 3]

The static configuration (model config, cache policy, shape, dtype) travels in the cache's pytree structure
(`cache.spec`, no arrays), so the step takes only arrays besides it and compiles once per spec. Every output has
a leading stream axis; `out.stats` holds per-stream counters as [B] arrays, computed on the device (nothing in
the step waits for the host). A partial chunk or a finished stream is masked with `frame_valid [B, T]` (valid
frames first): masked frames change nothing in the cache and their outputs are don't-care.

Across devices: `init_cache(..., devices=n)` shards the streams over a 1-D mesh with axis "streams" (B a
multiple of n); `replicate(params, cache)` and `shard_streams(x, cache)` place the parameters and the frames to
match. Across hosts, call `jax.distributed.initialize()` first in every process (JAX's runtime; on a cluster its
arguments come from the environment) and pass `devices=jax.devices()`: the mesh then spans all hosts, and each
process builds its own streams' rows of the frames with `jax.make_array_from_process_local_data`.
"""
from __future__ import annotations

import functools
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from stac_jax.attention import AttentionImpl
from stac_jax.checkpoint import Model
from stac_jax.config import CacheConfig, CameraCacheMode, as_enum
from stac_jax.io import preprocess_frame
from stac_jax.model.stacking import is_stacked
from stac_jax.step import DTYPES, StepOut, StreamCache, StreamShape, StreamSpec, batch_axes, policy_for, run_step

STREAMS = "streams"  # the mesh axis the streams are sharded over


def check_config(model: Model, cache_config: CacheConfig | None, dtype: str) -> CacheConfig:
    """Type-check the model, the cache config (None: `CacheConfig.stac()`, the default) and the dtype."""
    if not isinstance(model, Model):
        raise TypeError("model must be a stac_jax.Model (use stac_jax.load)")
    cache_config = CacheConfig.stac() if cache_config is None else cache_config
    if not isinstance(cache_config, CacheConfig):
        raise TypeError(f"cache must be a stac_jax.CacheConfig (e.g. CacheConfig.stac()), got {cache_config!r}; "
                        "CacheConfig.parse('window:8') reads the command-line form")
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    return cache_config


def make_spec(model: Model, cache_config: CacheConfig | None, *, batch: int, chunk: int, height: int, width: int,
              dtype: str = "float32", camera_cache: str | CameraCacheMode = "per_iteration",
              attention: str | AttentionImpl = "auto") -> StreamSpec:
    """Check the arguments and build the static spec of a cache."""
    cache_config = check_config(model, cache_config, dtype)
    for name, v in (("batch", batch), ("chunk", chunk)):
        if int(v) < 1:
            raise ValueError(f"{name} must be >= 1, got {v}")
    patch = model.config.patch_size
    if height % patch or width % patch or height < patch or width < patch:
        raise ValueError(f"height and width must be positive multiples of {patch} (use stac_jax.preprocess), "
                         f"got {height}x{width}")
    spec = StreamSpec(model.config, cache_config, StreamShape(int(batch), int(chunk), int(height), int(width)),
                      dtype, as_enum(CameraCacheMode, camera_cache), as_enum(AttentionImpl, attention))
    policy_for(spec).check_chunk(spec.shape.chunk)
    return spec


def resolve_devices(devices) -> list | None:
    """None (default device, no sharding) | an int n (the first n of jax.devices()) | "all" | a device list."""
    if devices is None:
        return None
    available = jax.devices()
    if devices == "all":
        return list(available)
    if isinstance(devices, int):
        if not 1 <= devices <= len(available):
            raise ValueError(f"devices={devices}: {len(available)} device(s) available ({available[0].platform})")
        return list(available[:devices])
    devices = list(devices)
    if not devices or not all(isinstance(d, jax.Device) for d in devices):
        raise TypeError(f"devices must be None, an int, 'all' or a list of jax devices, got {devices!r}")
    return devices


def init_cache(model: Model, cache_config: CacheConfig | None = None, *, batch: int, chunk: int, height: int,
               width: int, dtype: str = "float32", camera_cache: str | CameraCacheMode = "per_iteration",
               attention: str | AttentionImpl = "auto", devices=None) -> StreamCache:
    """An empty cache for B streams of [T, H, W] chunks. `devices` shards the streams (see `resolve_devices`)."""
    spec = make_spec(model, cache_config, batch=batch, chunk=chunk, height=height, width=width, dtype=dtype,
                     camera_cache=camera_cache, attention=attention)
    devs = resolve_devices(devices)
    if devs is not None and batch % len(devs):
        raise ValueError(f"batch {batch} is not a multiple of the {len(devs)} devices it is sharded over")
    return _initializer(spec, None if devs is None else Mesh(np.asarray(devs), (STREAMS,)))()


@functools.lru_cache(maxsize=64)
def _initializer(spec: StreamSpec, mesh: Mesh | None):
    """A jitted, argument-free cache constructor: one dispatch, every leaf its own buffer (the step donates the
    cache), created already sharded when a mesh is given."""
    def init():
        return policy_for(spec).init(spec.shape)._replace(spec=spec)

    if mesh is None:
        return jax.jit(init)
    return jax.jit(init, out_shardings=cache_shardings(jax.eval_shape(init), mesh))


def step(model_or_params, cache: StreamCache, frames, frame_valid=None, *,
         return_layers: bool = False) -> tuple[StepOut, StreamCache]:
    """One chunk for every stream: frames [B, T, H, W, 3] float in [0, 1], frame_valid [B, T] bool or None.

    Returns (StepOut, new cache); pure and jittable (pass `model.params` under jit: a `Model` is not a pytree).
    """
    if not isinstance(cache, StreamCache) or cache.spec is None:
        raise TypeError("cache must come from stac_jax.init_cache")
    params = model_or_params
    if isinstance(model_or_params, Model):
        if model_or_params.config != cache.spec.model:
            raise ValueError("the model's config differs from the one the cache was built for")
        params = model_or_params.params
    if not jnp.issubdtype(jnp.result_type(frames), jnp.floating):
        raise TypeError(f"frames must be float in [0, 1] (preprocessed, e.g. stac_jax.preprocess); got dtype "
                        f"{jnp.result_type(frames)}")
    if isinstance(params, Mapping) and not is_stacked(params):
        raise ValueError("params are in the per-layer layout of a checkpoint file; the model runs on layer-stacked "
                         "params: load them with stac_jax.load, or apply stac_jax.model.stacking.stack_layers")
    return run_step(cache.spec, policy_for(cache.spec), params, cache, frames, frame_valid, return_layers)


def preprocess(frame, mode: str = "crop") -> np.ndarray:
    """One [H, W, 3] frame (uint8, or float in [0, 1]) -> [H', W', 3] float32 in [0, 1] with sides multiples of 14
    (upstream resize/crop; frames already at such a size pass unchanged)."""
    return preprocess_frame(np.asarray(frame), mode)


# -- sharding ----------------------------------------------------------------------------------------------------
def mesh_of(cache: StreamCache) -> Mesh | None:
    """The "streams" mesh a cache is sharded over (None if it is not)."""
    sh = getattr(cache.frames_seen, "sharding", None)
    return sh.mesh if isinstance(sh, NamedSharding) else None


def cache_shardings(cache: StreamCache, mesh: Mesh):
    """NamedShardings splitting every cache leaf along its stream axis."""
    def spec(axis):
        return NamedSharding(mesh, PartitionSpec(*([None] * axis + [STREAMS])))

    return jax.tree.map(spec, batch_axes(cache))


def shard_streams(x, cache: StreamCache):
    """Place arrays with a leading stream axis (frames, frame_valid) like the cache's streams."""
    mesh = mesh_of(cache)
    return x if mesh is None else jax.device_put(x, NamedSharding(mesh, PartitionSpec(STREAMS)))


def replicate(params, cache: StreamCache):
    """Place the parameters on every device of the cache's mesh (a no-op for an unsharded cache)."""
    mesh = mesh_of(cache)
    return params if mesh is None else jax.device_put(params, NamedSharding(mesh, PartitionSpec()))

