"""`stream` / `Session` input checks, capacity and argument errors, laziness and push/flush chunking.

Everything that runs the model uses the tiny fixture at 56×70 with `CacheConfig.full(8)`, the shapes the parity
tests compile too (only chunk lengths 1 and 4 are added).
"""
from __future__ import annotations

import numpy as np
import pytest

import stac_jax
from conftest import frames_of
from stac_jax import CacheConfig, Session

H, W = 56, 70


@pytest.fixture(scope="module")
def frames(s3r_ref):
    return frames_of(s3r_ref)  # [8, 56, 70, 3] float32 in [0, 1]


def _good(dtype=np.float32):
    return np.full((H, W, 3), 0.5, dtype) if dtype != np.uint8 else np.full((H, W, 3), 128, np.uint8)


BAD_FRAMES = [
    (np.zeros((H, W), np.float32), ValueError, r"\[H, W, 3\].*rank 2"),
    (np.zeros((1, H, W, 3), np.float32), ValueError, r"rank 4"),
    (np.zeros((H, W, 4), np.float32), ValueError, r"3 channels.*\(56, 70, 4\)"),
    (np.zeros((H, W, 1), np.uint8), ValueError, r"3 channels"),
    (np.zeros((3, H, W), np.float32), ValueError, r"3 channels"),  # channels-first is not accepted
    (np.zeros((H, W, 3), np.int64), TypeError, r"dtype int64"),
    (np.zeros((H, W, 3), bool), TypeError, r"dtype bool"),
    (np.full((H, W, 3), np.nan, np.float32), ValueError, r"NaN or inf"),
    (np.where(np.arange(3) == 1, np.inf, 0.5) * np.ones((H, W, 3)), ValueError, r"NaN or inf"),
    (np.full((H, W, 3), 1.5, np.float32), ValueError, r"\[0, 1\].*1\.5"),
    (np.full((H, W, 3), -0.25, np.float64), ValueError, r"\[0, 1\].*-0\.25"),
    (np.full((H, W, 3), 255.0, np.float32), ValueError, r"\[0, 1\].*255"),  # uint8 values as float
]


@pytest.mark.parametrize("frame, error, message", BAD_FRAMES)
def test_push_rejects_bad_frames(s3r_model, frame, error, message):
    session = Session(s3r_model, CacheConfig.full(8))
    with pytest.raises(error, match=message):
        session.push(frame)
    assert session.frames_seen == 0


@pytest.mark.parametrize("frame, error, message", BAD_FRAMES[::3])
def test_stream_rejects_bad_frames(s3r_model, frame, error, message):
    it = stac_jax.stream(iter([frame]), s3r_model, cache=CacheConfig.full(8))
    with pytest.raises(error, match=message):
        next(it)


def test_size_change_mid_stream_is_rejected(s3r_model):
    session = Session(s3r_model, CacheConfig.full(8), chunk_size=4)
    assert session.push(_good()) == []
    with pytest.raises(ValueError, match=r"size changed mid-stream.*\(28, 70\).*\(56, 70\)"):
        session.push(np.full((28, W, 3), 0.5, np.float32))


def test_bad_session_arguments(s3r_model):
    with pytest.raises(ValueError, match=r"chunk_size 3 is larger than the window \(2 frames\)"):
        Session(s3r_model, CacheConfig.window(2), chunk_size=3)
    with pytest.raises(ValueError, match=r"dtype must be one of.*float16"):
        Session(s3r_model, dtype="float16")
    with pytest.raises(ValueError, match=r"CameraCacheMode 'per_frame'.*per_iteration"):
        Session(s3r_model, camera_cache="per_frame")
    with pytest.raises(ValueError, match="chunk_size must be >= 1"):
        Session(s3r_model, chunk_size=0)
    with pytest.raises(TypeError, match="stac_jax.Model"):
        Session(s3r_model.params)
    with pytest.raises(ValueError, match="max_frames must be >= 1"):
        CacheConfig.full(0)
    with pytest.raises(ValueError, match="window size must be >= 1"):
        CacheConfig.window(0)
    with pytest.raises(ValueError, match="unknown cache spec 'lru'"):
        CacheConfig.parse("lru")
    with pytest.raises(ValueError, match="bad cache spec 'window:x'"):
        CacheConfig.parse("window:x")
    # stream() builds its session lazily: bad arguments surface on the first next()
    with pytest.raises(ValueError, match="dtype must be one of"):
        next(stac_jax.stream(iter([_good()]), s3r_model, dtype="float64"))


class _Recorder:
    """A frame generator that records how many frames were pulled."""

    def __init__(self, frames):
        self.frames, self.pulled = frames, 0

    def __iter__(self):
        for f in self.frames:
            self.pulled += 1
            yield f


@pytest.mark.parametrize("chunk", [1, 4])
def test_stream_is_lazy_and_a_full_cache_overflow_is_a_clear_error(s3r_model, frames, chunk):
    """9 frames into `full(max_frames=8)`: frames are pulled one chunk ahead of the step whose results are being
    delivered (pipelining), the results of computed chunks all arrive, then frame 9 is refused."""
    source = _Recorder(list(frames) + [frames[0]])
    it = stac_jax.stream(iter(source), s3r_model, cache=CacheConfig.full(max_frames=8), chunk_size=chunk)
    assert source.pulled == 0  # nothing happens before the first next()
    for i in range(8):
        r = next(it)
        assert r.index == i
        # chunk k's results come after chunk k+1 was read and dispatched; frame 8 (the 9th) is read, refused,
        # and the error waits until the computed frames are delivered
        assert source.pulled == min(9, (i // chunk + 2) * chunk), (i, source.pulled)
    with pytest.raises(ValueError, match=r"full cache holds 8 frames and frame 8 would exceed it.*max_frames"):
        next(it)
    assert source.pulled == 9


def test_session_push_overflow_is_refused_before_running(s3r_model):
    """The capacity check runs before any compute, so it costs nothing to test on a 1-frame cache."""
    session = Session(s3r_model, CacheConfig.full(max_frames=1), chunk_size=2)
    assert session.push(_good()) == []
    with pytest.raises(ValueError, match=r"full cache holds 1 frames and frame 1 would exceed it"):
        session.push(_good())
    assert session.frames_seen == 0


def test_push_returns_whole_chunks_and_flush_the_rest(s3r_model, frames):
    session = Session(s3r_model, CacheConfig.full(8), chunk_size=4)
    assert session.flush() == []  # nothing buffered
    got = [session.push(f) for f in frames[:5]]
    assert [len(g) for g in got] == [0, 0, 0, 4, 0]
    assert [r.index for r in got[3]] == [0, 1, 2, 3] and session.frames_seen == 4
    assert all(r.stats["frames_in_step"] == 4 for r in got[3])
    rest = session.flush()
    assert [r.index for r in rest] == [4] and rest[0].stats["frames_in_step"] == 1
    assert session.frames_seen == 5 and session.flush() == []
    for r in got[3] + rest:
        assert r.depth.shape == (H, W) and r.world_points.shape == (H, W, 3) and r.extrinsic.shape == (3, 4)
        assert np.all(np.isfinite(r.depth))
    np.testing.assert_array_equal(rest[0].image, frames[4])
