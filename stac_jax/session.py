"""Host wrappers over the pure step (api.py): push-style `Session`, the lazy `stream()` and `stream_many()`.

Frames are checked and preprocessed on the host (numpy), batched into [B, T, H, W, 3] chunks, and run through one
jitted step shared by every wrapper with the same static spec. A partial last chunk or a finished stream runs in
the same compiled step with its missing frames masked (`frame_valid`), so a stream shape compiles once.
`stream`/`stream_many` are pipelined: chunk k+1 is read, preprocessed and dispatched (JAX's async dispatch)
before chunk k's outputs are copied to the host, so the host work overlaps the device step.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Iterable, Iterator, Sequence

import jax
import numpy as np

from stac_jax import api
from stac_jax.attention import AttentionImpl
from stac_jax.checkpoint import Model
from stac_jax.config import CacheConfig, CameraCacheMode
from stac_jax.inputs import as_frames
from stac_jax.io import preprocess_frame
from stac_jax.memcheck import check_cache_fits
from stac_jax.step import TRACES, StreamCache, StreamShape, cache_device_bytes

# Jitted steps shared by every wrapper, per mesh (None: unsharded), so a new stream of the same spec (the next
# sequence of an evaluation, say) does not compile again.
_STEP_CACHE: dict = {}


def clear_step_cache() -> None:
    """Forget the shared compiled steps (the next Session compiles afresh)."""
    _STEP_CACHE.clear()


def _jitted_step(cache: StreamCache):
    mesh = api.mesh_of(cache)
    # a sharded step pins its outputs to this cache's shardings (and treedef, spec included): one per spec
    key = None if mesh is None else (mesh.devices.tobytes(), mesh.axis_names, cache.spec)
    if key not in _STEP_CACHE:
        def fresh_step(params, cache, frames, frame_valid):  # a new function: jit caches per function
            return api.step(params, cache, frames, frame_valid)

        if mesh is None:
            fn = jax.jit(fresh_step, donate_argnums=(1,))
        else:  # keep the new cache on the old cache's shardings, outputs split by stream
            rows = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(api.STREAMS))
            fn = jax.jit(fresh_step, donate_argnums=(1,), out_shardings=(rows, api.cache_shardings(cache, mesh)))
        _STEP_CACHE[key] = fn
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


@dataclasses.dataclass
class _Chunk:
    """One host chunk: what the step gets and what the results need."""

    frames: np.ndarray  # [B, T, H, W, 3] float32 (zeros where invalid)
    valid: np.ndarray  # [B, T] bool, valid frames first
    images: list  # per stream: its valid frames as the model sees them
    first: list  # per stream: index of its first frame in this chunk


class _Engine:
    """B streams' cache and the shared compiled step; `dispatch` is asynchronous, `collect` copies to the host."""

    def __init__(self, model: Model, cache, chunk_size, camera_cache, dtype, preprocess_mode, attention, devices):
        self.cache_config = api.check_config(model, cache, dtype)
        if chunk_size is None:
            chunk_size = self.cache_config.default_chunk_size()
        if int(chunk_size) < 1:
            raise ValueError("chunk_size must be >= 1")
        if preprocess_mode not in ("crop", "pad"):
            raise ValueError(f"preprocess_mode must be 'crop' or 'pad', got {preprocess_mode!r}")
        self.model, self.chunk_size, self.dtype, self.preprocess_mode = model, int(chunk_size), dtype, preprocess_mode
        self.devices = api.resolve_devices(devices)
        # validate the rest (camera mode, attention, chunk against the window) before any frame arrives
        self.spec_args = dict(dtype=dtype, camera_cache=camera_cache, attention=attention)
        probe = api.make_spec(model, self.cache_config, batch=1, chunk=self.chunk_size, height=model.config.patch_size,
                              width=model.config.patch_size, **self.spec_args)
        self.policy = api.policy_for(probe)
        self.camera_mode = probe.camera_mode
        self.traces = 0  # steps this engine's calls traced (= compiled)
        self.cache: StreamCache | None = None
        self.hw: tuple[int, int] | None = None
        self.seen: list[int] = []  # per stream: frames taken (host counter)

    def start(self, streams: int, hw):
        n = 1 if self.devices is None else len(self.devices)
        batch = -(-streams // n) * n  # streams padded to a multiple of the devices (the extra rows stay masked)
        check_cache_fits(self.policy, StreamShape(batch // n, self.chunk_size, *hw))  # what one device holds
        self.cache = api.init_cache(self.model, self.cache_config, batch=batch, chunk=self.chunk_size,
                                    height=hw[0], width=hw[1], devices=self.devices, **self.spec_args)
        self.params = api.replicate(jax.tree.map(jax.numpy.asarray, self.model.params), self.cache)
        self.hw, self.seen = hw, [0] * streams

    def check_capacity(self, taken: int, label: str = ""):
        cap = self.policy.capacity_frames()
        if cap is not None and taken + 1 > cap:
            raise ValueError(f"{label}the full cache holds {cap} frames and frame {taken} would exceed it; use "
                             "CacheConfig.full(max_frames=...) with a larger capacity, or a window/stac cache")

    def prepare(self, frame, label: str = "") -> np.ndarray:
        img = preprocess_frame(_check_frame(frame), self.preprocess_mode)
        if self.hw is not None and img.shape[:2] != self.hw:
            raise ValueError(f"{label}frame size changed mid-stream: {img.shape[:2]} after {self.hw} "
                             "(start a new Session for a new size)")
        return img

    def chunk(self, images: list[list[np.ndarray]]) -> _Chunk:
        """Per-stream lists of at most T prepared frames -> a padded, masked chunk."""
        if self.cache is None:
            self.start(len(images), next(im for ims in images for im in ims).shape[:2])
        b, t = self.cache.spec.shape.batch, self.chunk_size
        frames = np.zeros((b, t) + self.hw + (3,), np.float32)
        valid = np.zeros((b, t), bool)
        for i, ims in enumerate(images):
            if ims:
                frames[i, : len(ims)] = np.stack(ims)
                valid[i, : len(ims)] = True
        first = list(self.seen)
        self.seen = [s + len(ims) for s, ims in zip(self.seen, images)]
        return _Chunk(frames, valid, images, first)

    def dispatch(self, chunk: _Chunk):
        """Start the step on the device (returns at once); -> (chunk, device outputs, start time)."""
        fn = _jitted_step(self.cache)
        spec = self.cache.spec
        before = TRACES[spec]
        start = time.perf_counter()
        out, self.cache = fn(self.params, self.cache, api.shard_streams(chunk.frames, self.cache),
                             api.shard_streams(chunk.valid, self.cache))
        self.traces += TRACES[spec] - before
        return chunk, out, start

    def collect(self, pending) -> list[list[FrameResult]]:
        """Wait for a dispatched step and convert its outputs: per stream, its valid frames' results."""
        chunk, out, start = pending
        out = jax.tree.map(np.asarray, out)  # blocks until the step is done
        step_ms = (time.perf_counter() - start) * 1000.0
        device_bytes = cache_device_bytes(self.cache) // self.cache.spec.shape.batch
        results = []
        for i, ims in enumerate(chunk.images):
            stats = {k: np.asarray(v)[i].item() for k, v in out.stats.items()}
            stats.update(self.policy.memory_stats(self.cache, stats))
            stats.setdefault("kv_bytes_total", stats["kv_bytes"])
            stats.setdefault("device_bytes", device_bytes)
            stats.update(step_ms=step_ms, frames_in_step=len(ims))
            results.append([FrameResult(
                index=chunk.first[i] + j, depth=out.depth[i, j], depth_conf=out.depth_conf[i, j],
                world_points=out.world_points[i, j], world_points_conf=out.world_points_conf[i, j],
                pose_enc=out.pose_enc[i, j], extrinsic=out.extrinsic[i, j], intrinsic=out.intrinsic[i, j],
                image=im, stats=dict(stats)) for j, im in enumerate(ims)])
        return results


class Session:
    """Streaming reconstruction of one video with a fixed-capacity cache (default `CacheConfig.stac()`).

    `push(frame)` buffers frames until a chunk is full, runs the step, and returns that chunk's results (numpy,
    on the host); `flush()` runs a partial last chunk in the same compiled step, its missing frames masked.
    """

    def __init__(self, model: Model, cache: CacheConfig | None = None, chunk_size: int | None = None,
                 camera_cache: str | CameraCacheMode = "per_iteration", dtype: str = "float32",
                 preprocess_mode: str = "crop", attention: str | AttentionImpl = "auto"):
        self._engine = _Engine(model, cache, chunk_size, camera_cache, dtype, preprocess_mode, attention, None)
        self.model, self.cache_config = model, self._engine.cache_config
        self.chunk_size, self.policy = self._engine.chunk_size, self._engine.policy
        self.camera_mode, self.preprocess_mode = self._engine.camera_mode, preprocess_mode
        self._pending: list[np.ndarray] = []
        self._next_index = 0

    # -- public ----------------------------------------------------------------------------------------------
    def push(self, frame) -> list[FrameResult]:
        """Add one [H, W, 3] frame; returns the results completed by it (a whole chunk, or nothing)."""
        self._engine.check_capacity(self._next_index + len(self._pending))
        img = self._engine.prepare(frame)
        if self._engine.hw is None and self._pending and img.shape[:2] != self._pending[0].shape[:2]:
            raise ValueError(f"frame size changed mid-stream: {img.shape[:2]} after {self._pending[0].shape[:2]} "
                             "(start a new Session for a new size)")
        self._pending.append(img)
        return self._run() if len(self._pending) == self.chunk_size else []

    def flush(self) -> list[FrameResult]:
        """Run the buffered frames of a partial last chunk (masked to the chunk length: no new compilation)."""
        return self._run() if self._pending else []

    def save(self, path) -> None:
        """Write the cache and counters to `path` at a chunk boundary (orbax, atomic): `stac_jax.resume`."""
        from stac_jax.resume import save_session

        save_session(self, path)

    def restore(self, path) -> "Session":
        """Continue from a `save()`d checkpoint of the same model/cache/frame size (refused by name otherwise)."""
        from stac_jax.resume import restore_session

        restore_session(self, path)
        return self

    @property
    def traces(self) -> int:
        """How many times this session's calls traced (= compiled) a step."""
        return self._engine.traces

    @property
    def frames_seen(self) -> int:
        return self._next_index

    @property
    def cache(self) -> StreamCache | None:
        """The current cache pytree (read-only use)."""
        return self._engine.cache

    # -- internals -------------------------------------------------------------------------------------------
    def _run(self) -> list[FrameResult]:
        engine = self._engine
        results = engine.collect(engine.dispatch(engine.chunk([self._pending])))[0]
        self._next_index += len(self._pending)
        self._pending = []
        return results


def stream_many(sources: Sequence[Iterable], model: Model, cache: CacheConfig | None = None,
                chunk_size: int | None = None, camera_cache: str | CameraCacheMode = "per_iteration",
                dtype: str = "float32", preprocess_mode: str = "crop", attention: str | AttentionImpl = "auto",
                devices=None, overlap: bool = True) -> Iterator[tuple[int, FrameResult]]:
    """Stream B iterables of [H, W, 3] frames (same frame size) together, B streams per step; yields
    `(stream, FrameResult)` pairs, chunk by chunk. A stream that ends stops updating its cache (masked).

    `devices` shards the streams over devices (None: one device; an int n; "all"; a device list).
    `overlap=True` reads, preprocesses and dispatches chunk k+1 before copying chunk k's outputs (frames are
    pulled up to two chunks ahead of the results); `overlap=False` is the synchronous loop (for comparison).
    Arguments are checked when `stream_many` is called.
    """
    sources = list(sources)
    if not sources:
        raise ValueError("stream_many needs at least one frame source")
    engine = _Engine(model, cache, chunk_size, camera_cache, dtype, preprocess_mode, attention, devices)
    iters = [iter(s) for s in sources]
    return _pipeline(engine, iters, overlap, multi=True)


def _pull(engine: _Engine, iters: list, live: list[bool], multi: bool):
    """Up to T prepared frames from each live source -> a chunk, or None when every source is done."""
    taken = [[] for _ in iters]
    for i, it in enumerate(iters):
        label = f"stream {i}: " if multi else ""
        while live[i] and len(taken[i]) < engine.chunk_size:
            try:
                frame = next(it)
            except StopIteration:
                live[i] = False
                break
            engine.check_capacity((engine.seen[i] if engine.seen else 0) + len(taken[i]), label)
            img = engine.prepare(frame, label)
            first = next((im for ims in taken for im in ims), None)
            if first is not None and img.shape[:2] != first.shape[:2]:
                raise ValueError(f"{label}frame size {img.shape[:2]} differs from {first.shape[:2]}: all streams "
                                 "of one run have the same frame size")
            taken[i].append(img)
    return engine.chunk(taken) if any(taken) else None


def _pipeline(engine: _Engine, iters: list, overlap: bool, multi: bool):
    live = [True] * len(iters)

    def results(pending):
        for i, rs in enumerate(engine.collect(pending)):
            for r in rs:
                yield (i, r) if multi else r

    pending = None
    while True:
        try:
            chunk = _pull(engine, iters, live, multi)  # overlaps the device's work on the pending chunk
        except Exception:
            if pending is not None:
                yield from results(pending)  # what was computed is delivered before the error
            raise
        if chunk is None:
            break
        nxt = engine.dispatch(chunk)
        if pending is not None:
            yield from results(pending)
        pending = nxt
        if not overlap:
            yield from results(pending)
            pending = None
    if pending is not None:
        yield from results(pending)


def stream(frames: Iterable, model: Model, cache: CacheConfig | None = None, chunk_size: int | None = None,
           camera_cache: str | CameraCacheMode = "per_iteration", dtype: str = "float32",
           preprocess_mode: str = "crop", attention: str | AttentionImpl = "auto",
           overlap: bool = True) -> Iterator[FrameResult]:
    """Lazily stream an iterable of [H, W, 3] frames (default cache `CacheConfig.stac()`), yielding one
    `FrameResult` per frame. Pipelined like `stream_many` (frames are pulled up to two chunks ahead).

    Arguments are checked when `stream` is called. `chunk_size=None` means the policy's default: 4 frames for
    STAC (the paper's setting), 1 (plain causal streaming) otherwise.
    """
    engine = _Engine(model, cache, chunk_size, camera_cache, dtype, preprocess_mode, attention, None)
    frames = as_frames(frames, preprocess_mode)  # paths, load_images output and frame arrays too
    return _pipeline(engine, [iter(frames)], overlap, multi=False)
