"""Push-style streaming `Session` and the lazy `stream()` generator over it.

A session owns the cache pytree and one jitted step per chunk length. `push(frame)` buffers frames until a chunk
is full, runs the step, and returns the finished frames' results (numpy, on the host); `flush()` runs a partial
last chunk (which compiles a step for that shorter length once).
"""
from __future__ import annotations

import dataclasses
import time
from typing import Iterable, Iterator

import jax
import jax.numpy as jnp
import numpy as np

from stac_jax.attention import AttentionImpl
from stac_jax.checkpoint import Model
from stac_jax.config import CacheConfig, CameraCacheMode, as_enum
from stac_jax.io import preprocess_frame
from stac_jax.step import StreamShape, make_policy, make_step

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}

# Jitted steps shared by every Session with the same static configuration, so a new stream of the same shape
# (the next sequence of an evaluation, say) does not compile again. Key -> (jitted step, [trace count]).
_STEP_CACHE: dict = {}


def clear_step_cache() -> None:
    """Forget the shared compiled steps (the next Session compiles afresh)."""
    _STEP_CACHE.clear()


def _shared_step(model_cfg, cache_cfg, policy, shape, dtype, camera_mode, attention):
    key = (model_cfg, cache_cfg, shape, jnp.dtype(dtype).name, camera_mode, attention)
    if key not in _STEP_CACHE:
        counter = [0]

        def count():
            counter[0] += 1

        _STEP_CACHE[key] = (make_step(model_cfg, policy, shape, dtype, camera_mode, on_trace=count,
                                       attention=attention), counter)
    return _STEP_CACHE[key]


@dataclasses.dataclass
class FrameResult:
    """Predictions for one frame (numpy arrays on the host)."""

    index: int
    depth: np.ndarray  # [H, W]
    depth_conf: np.ndarray  # [H, W]
    world_points: np.ndarray  # [H, W, 3] in the first camera's frame
    world_points_conf: np.ndarray  # [H, W]
    pose_enc: np.ndarray  # [9] absT_quaR_FoV
    extrinsic: np.ndarray  # [3, 4] world-to-camera (OpenCV)
    intrinsic: np.ndarray  # [3, 3]
    image: np.ndarray  # [H, W, 3] float32 in [0, 1], the frame as the model saw it
    stats: dict


def _check_frame(frame) -> np.ndarray:
    arr = np.asarray(frame)
    if arr.ndim != 3:
        raise ValueError(f"a frame must be [H, W, 3]; got an array of rank {arr.ndim} with shape {arr.shape}")
    if arr.shape[-1] != 3:
        raise ValueError(f"a frame must have 3 channels (RGB) in the last axis; got shape {arr.shape}")
    if arr.dtype != np.uint8 and not np.issubdtype(arr.dtype, np.floating):
        raise TypeError(f"frame dtype {arr.dtype} not supported: use uint8 or float in [0, 1]")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)):
            raise ValueError("frame contains NaN or inf")
        if arr.min() < 0.0 or arr.max() > 1.0:
            raise ValueError(f"float frames must be in [0, 1]; got range [{arr.min():.3g}, {arr.max():.3g}]")
    return arr


class Session:
    """Streaming reconstruction of one video (batch 1) with a fixed-capacity cache."""

    def __init__(self, model: Model, cache: CacheConfig | None = None, chunk_size: int | None = None,
                 camera_cache: str | CameraCacheMode = "per_iteration", dtype: str = "float32",
                 preprocess_mode: str = "crop", attention: str | AttentionImpl = "auto"):
        if not isinstance(model, Model):
            raise TypeError("model must be a stac_jax.Model (use stac_jax.load)")
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
        self.cache_config = cache if cache is not None else CacheConfig.full()
        if not isinstance(self.cache_config, CacheConfig):
            raise TypeError(f"cache must be a stac_jax.CacheConfig (e.g. CacheConfig.stac()), got {cache!r}; "
                            "CacheConfig.parse('window:8') reads the command-line form")
        if chunk_size is None:
            chunk_size = self.cache_config.default_chunk_size()
        if int(chunk_size) < 1:
            raise ValueError("chunk_size must be >= 1")
        if preprocess_mode not in ("crop", "pad"):
            raise ValueError(f"preprocess_mode must be 'crop' or 'pad', got {preprocess_mode!r}")
        self.model = model
        self.chunk_size = int(chunk_size)
        self.camera_mode = as_enum(CameraCacheMode, camera_cache)
        self.dtype = DTYPES[dtype]
        self.preprocess_mode = preprocess_mode
        self.attention = as_enum(AttentionImpl, attention)
        self.policy = make_policy(model.config, self.cache_config, self.camera_mode, self.dtype)
        self.policy.check_chunk(self.chunk_size)
        self.traces = 0  # how many times this session's calls traced (= compiled) a step
        self._pending: list[np.ndarray] = []
        self._hw: tuple[int, int] | None = None
        self._cache = None
        self._next_index = 0
        self._params = jax.tree.map(lambda x: jnp.asarray(x), model.params)

    # -- public ----------------------------------------------------------------------------------------------
    def push(self, frame) -> list[FrameResult]:
        """Add one [H, W, 3] frame; returns the results completed by it (a whole chunk, or nothing)."""
        cap = self.policy.capacity_frames()
        if cap is not None and self._next_index + len(self._pending) + 1 > cap:
            raise ValueError(f"the full cache holds {cap} frames and frame {self._next_index + len(self._pending)} "
                             "would exceed it; use CacheConfig.full(max_frames=...) with a larger capacity, "
                             "or a window/stac cache")
        img = preprocess_frame(_check_frame(frame), self.preprocess_mode)
        if self._hw is None:
            self._hw = img.shape[:2]
        elif img.shape[:2] != self._hw:
            raise ValueError(f"frame size changed mid-stream: {img.shape[:2]} after {self._hw} "
                             "(start a new Session for a new size)")
        self._pending.append(img)
        if len(self._pending) == self.chunk_size:
            return self._run()
        return []

    def flush(self) -> list[FrameResult]:
        """Run the buffered frames of a partial last chunk."""
        return self._run() if self._pending else []

    @property
    def frames_seen(self) -> int:
        return self._next_index

    @property
    def cache(self):
        """The current cache pytree (read-only use)."""
        return self._cache

    # -- internals -------------------------------------------------------------------------------------------
    def _step_for(self, t: int):
        return _shared_step(self.model.config, self.cache_config, self.policy, StreamShape(1, t, *self._hw),
                            self.dtype, self.camera_mode, self.attention)

    def _run(self) -> list[FrameResult]:
        frames = np.stack(self._pending)[None]  # [1, T, H, W, 3]
        t = frames.shape[1]  # capacity was checked frame by frame in push()
        if self._cache is None:
            cache = self.policy.init(StreamShape(1, self.chunk_size, *self._hw))
            # the step donates the cache: every leaf must own its buffer (init may share zero arrays)
            self._cache = jax.tree.map(lambda x: jnp.array(x, copy=True), cache)
        step, counter = self._step_for(t)
        before = counter[0]
        start = time.perf_counter()
        out, self._cache = step(self._params, self._cache, jnp.asarray(frames))
        out = jax.tree.map(np.asarray, out)  # blocks until the step is done
        step_ms = (time.perf_counter() - start) * 1000.0
        self.traces += counter[0] - before
        stats = {k: (v.item() if np.ndim(v) == 0 else v) for k, v in out.stats.items()}
        stats = {k: (v[0].item() if np.ndim(v) == 1 and len(v) == 1 else v) for k, v in stats.items()}  # [B=1]
        stats.update(self.policy.memory_stats(self._cache, stats))
        stats["step_ms"] = step_ms
        stats["frames_in_step"] = t
        results = []
        for j in range(t):
            results.append(FrameResult(
                index=self._next_index + j, depth=out.depth[0, j], depth_conf=out.depth_conf[0, j],
                world_points=out.world_points[0, j], world_points_conf=out.world_points_conf[0, j],
                pose_enc=out.pose_enc[0, j], extrinsic=out.extrinsic[0, j], intrinsic=out.intrinsic[0, j],
                image=self._pending[j], stats=dict(stats)))
        self._next_index += t
        self._pending = []
        return results


def stream(frames: Iterable, model: Model, cache: CacheConfig | None = None, chunk_size: int | None = None,
           camera_cache: str | CameraCacheMode = "per_iteration", dtype: str = "float32",
           preprocess_mode: str = "crop", attention: str | AttentionImpl = "auto") -> Iterator[FrameResult]:
    """Lazily stream an iterable of [H, W, 3] frames through a `Session`, yielding one `FrameResult` per frame.

    Arguments are checked when `stream` is called; frames are pulled one chunk at a time. `chunk_size=None` means
    the policy's default: 4 frames for STAC (the paper's setting), 1 (plain causal streaming) otherwise.
    """
    session = Session(model, cache, chunk_size, camera_cache, dtype, preprocess_mode, attention)

    def results():
        for frame in frames:
            yield from session.push(frame)
        yield from session.flush()

    return results()
