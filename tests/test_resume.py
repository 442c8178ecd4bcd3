"""`Session.save` / `Session.restore`: a stream interrupted at any chunk boundary and resumed gives bit-identical
results (full, window, STAC); checkpoints from another model, cache config or frame size are refused by name."""
from __future__ import annotations

import dataclasses
import os

import jax
import numpy as np
import pytest

import stac_jax
from stac_jax.cli import TINY_CHECKPOINT, TINY_FRAMES
from stac_jax.io import list_images, read_rgb
from stac_jax.resume import ResumeError, check_frame_size

FIELDS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc", "extrinsic", "intrinsic")
CASES = [  # (cache, chunk, frames): the README example's configurations (their compiled steps are shared)
    (stac_jax.CacheConfig.full(max_frames=300), 4, 12),
    (stac_jax.CacheConfig.window(size=5), 4, 12),  # frames leave the window from frame 6 on
    (stac_jax.CacheConfig.stac(), 4, 12),
]


@pytest.fixture(scope="module")
def model():
    return stac_jax.load(TINY_CHECKPOINT)


def _frames(n):
    imgs = [read_rgb(p) for p in list_images(TINY_FRAMES)]
    return [imgs[i % len(imgs)][:, ::-1] if i >= len(imgs) else imgs[i] for i in range(n)]  # 56x70


def _run(session, frames):
    out = []
    for f in frames:
        out += session.push(f)
    return out + session.flush()


def _same(a, b):
    assert [r.index for r in a] == [r.index for r in b]
    for x, y in zip(a, b):
        for f in FIELDS:
            np.testing.assert_array_equal(getattr(x, f), getattr(y, f), err_msg=f"frame {x.index} {f}")


@pytest.mark.parametrize("cache, chunk, n", CASES, ids=["full", "window", "stac"])
def test_resume_at_every_chunk_boundary_is_bit_identical(model, tmp_path, cache, chunk, n):
    frames = _frames(n)
    whole = _run(stac_jax.Session(model, cache, chunk), frames)
    for k in range(chunk, n, chunk):  # every chunk boundary
        first = stac_jax.Session(model, cache, chunk)
        head = _run(first, frames[:k])
        path = tmp_path / f"at{k}"
        first.save(path)
        first.save(path)  # saving again replaces the checkpoint whole
        assert sorted(os.listdir(tmp_path / f"at{k}")) == ["meta.json", "state"]
        second = stac_jax.Session(model, cache, chunk).restore(path)
        assert second.frames_seen == k and second.traces == 0
        _same(head + _run(second, frames[k:]), whole)
        assert second.traces == 0  # the restored cache reuses the compiled steps


def test_save_refuses_a_partial_chunk_and_restore_refuses_mismatches(model, tmp_path):
    window = stac_jax.CacheConfig.window(size=5)  # the configuration above: no new compilation
    frames = _frames(4)
    s = stac_jax.Session(model, window, 4)
    s.push(frames[0])
    with pytest.raises(ValueError, match="1 frames are buffered in a partial chunk"):
        s.save(tmp_path / "x")
    assert not (tmp_path / "x").exists()
    s = stac_jax.Session(model, window, 4)
    _run(s, frames)
    s.save(tmp_path / "ck")
    with pytest.raises(ResumeError, match="from another cache config: cache_config .*size=5"):
        stac_jax.Session(model, stac_jax.CacheConfig.window(4), 4).restore(tmp_path / "ck")
    with pytest.raises(ResumeError, match="from another chunk size"):
        stac_jax.Session(model, window, 2).restore(tmp_path / "ck")
    other = dataclasses.replace(model, params=jax.tree.map(lambda x: x * 1.5, model.params))
    with pytest.raises(ResumeError, match="from another model"):
        stac_jax.Session(other, window, 4).restore(tmp_path / "ck")
    with pytest.raises(ResumeError, match=r"from another frame size: \(56, 70\), the input has \(42, 70\)"):
        check_frame_size(tmp_path / "ck", (42, 70))
    with pytest.raises(ResumeError, match="not a session checkpoint"):
        stac_jax.Session(model, window, 4).restore(tmp_path)
