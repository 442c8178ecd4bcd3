"""Up-front check that a preallocated cache fits the device's memory (`CacheConfig.full` preallocates all of it)."""
from __future__ import annotations

import os

import jax

FRACTION = 0.9  # of the device's memory a cache may take


def device_memory_bytes(device=None) -> int:
    """Memory of `device` (default: the first): the accelerator's `bytes_limit`, or the host's physical memory
    for a CPU device (which reports no limit)."""
    device = device or jax.devices()[0]
    stats = device.memory_stats() or {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"])
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def _gb(n: int) -> str:
    return f"{n / 1e9:.1f} GB ({n:,} bytes)"


def cache_bytes(policy, shape) -> int:
    """Bytes of every array of the cache `policy.init(shape)` would allocate (nothing is allocated)."""
    tree = jax.eval_shape(lambda: policy.init(shape))
    return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))


def check_cache_fits(policy, shape) -> None:
    """Refuse, before allocating, a preallocated `full` cache that would not fit the device, naming the fix."""
    frames = policy.capacity_frames()
    if frames is None:  # window / stac: small and bounded
        return
    need, have = cache_bytes(policy, shape), device_memory_bytes()
    if need <= FRACTION * have:
        return
    fits = int(FRACTION * have // max(need // frames, 1))
    raise ValueError(f"CacheConfig.full(max_frames={frames}) preallocates {_gb(need)} for {shape.height}x"
                     f"{shape.width} frames, more than {FRACTION:.0%} of the device's {_gb(have)}; use "
                     f"CacheConfig.stac() (bounded memory, the default), CacheConfig.window(size), or at most "
                     f"max_frames={fits} (on the command line: --cache stac, --cache window:N, or fewer frames "
                     "with --max-frames/--stride)")
