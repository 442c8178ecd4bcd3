"""A preallocated `full` cache that would not fit the device is refused before anything is allocated."""
from __future__ import annotations

import jax
import numpy as np
import pytest

import stac_jax
from stac_jax import memcheck
from stac_jax.cli import TINY_CHECKPOINT
from stac_jax.step import StreamShape


@pytest.fixture(scope="module")
def model():
    return stac_jax.load(TINY_CHECKPOINT)


def test_cache_bytes_equals_what_init_allocates(model):
    s = stac_jax.Session(model, stac_jax.CacheConfig.full(max_frames=7), 1)
    shape = StreamShape(1, 1, 56, 70)
    real = sum(x.nbytes for x in jax.tree.leaves(s.policy.init(shape)))
    assert memcheck.cache_bytes(s.policy, shape) == real > 0


def test_full_cache_too_big_for_the_device_is_refused_with_bytes_and_fix(model, monkeypatch):
    s = stac_jax.Session(model, stac_jax.CacheConfig.full(max_frames=300), 1)
    need = memcheck.cache_bytes(s.policy, StreamShape(1, 1, 56, 70))
    monkeypatch.setattr(memcheck, "device_memory_bytes", lambda device=None: need)  # 90% of it is allowed
    frame = np.zeros((56, 70, 3), np.uint8)
    fits = int(0.9 * need // (need // 300))  # 90% of the memory over the bytes of one frame's slot
    assert 260 < fits < 300
    with pytest.raises(ValueError, match=rf"full\(max_frames=300\) preallocates .*\({need:,} bytes\).*"
                                         rf"CacheConfig.stac\(\).*at most max_frames={fits} "):
        s.push(frame)
    assert s.traces == 0 and s.cache is None  # nothing compiled or allocated
    monkeypatch.setattr(memcheck, "device_memory_bytes", lambda device=None: need * 2)
    memcheck.check_cache_fits(s.policy, StreamShape(1, 1, 56, 70))  # fits: no error
    window = stac_jax.Session(model, stac_jax.CacheConfig.window(5), 1)
    monkeypatch.setattr(memcheck, "device_memory_bytes", lambda device=None: 1)
    memcheck.check_cache_fits(window.policy, StreamShape(1, 1, 56, 70))  # bounded policies are not checked


def test_device_memory_is_the_host_memory_on_a_cpu():
    import os

    assert memcheck.device_memory_bytes() == os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
