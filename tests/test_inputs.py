"""Frame sources (folder, glob, list, video) checked before any work; what `stream()` accepts."""
from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

from media import write_mp4, write_png
from stac_jax.cli import TINY_FRAMES
from stac_jax.inputs import InputError, as_frames, open_source
from stac_jax.io import list_images, load_images, read_rgb

SAMPLES = list_images(TINY_FRAMES)  # 8 frames of 56x70


def _sample_rgb() -> np.ndarray:
    return np.stack([read_rgb(p) for p in SAMPLES])  # [8, 56, 70, 3] uint8


def test_folder_glob_and_list_give_the_same_frames():
    by_dir = open_source(TINY_FRAMES)
    by_glob = open_source(os.path.join(TINY_FRAMES, "frame_*.png"))
    by_list = open_source(SAMPLES)
    assert by_dir.files == by_glob.files == by_list.files == tuple(SAMPLES)
    assert (len(by_dir), by_dir.height, by_dir.width, by_dir.uniform) == (8, 56, 70, True)
    got = np.stack(list(by_list))
    np.testing.assert_array_equal(got, _sample_rgb().astype(np.float32) / 255.0)


def test_start_stride_max_frames_select_images():
    src = open_source(TINY_FRAMES, start=1, stride=3, max_frames=2)
    assert src.frame_ids == (1, 4) and src.files == (SAMPLES[1], SAMPLES[4])
    np.testing.assert_array_equal(next(src.iter_from(1)), read_rgb(SAMPLES[4]) / np.float32(255.0))


@pytest.mark.parametrize("kwargs, message", [
    ({"start": 8}, r"--start 8 is past the end of .*tiny_frames \(8 frames\)"),
    ({"start": -1}, r"--start must be >= 0, got -1"),
    ({"stride": 0}, r"--stride must be >= 1, got 0"),
    ({"max_frames": 0}, r"--max-frames must be >= 1, got 0"),
    ({"mode": "fit"}, r"--mode must be crop or pad"),
])
def test_bad_selection_flags_are_named(kwargs, message):
    with pytest.raises(InputError, match=message):
        open_source(TINY_FRAMES, **kwargs)


def test_missing_corrupt_and_empty_inputs_are_named(tmp_path):
    with pytest.raises(InputError, match=f"input not found: {tmp_path}/nope.png"):
        open_source(str(tmp_path / "nope.png"))
    with pytest.raises(InputError, match="input not found"):
        open_source(str(tmp_path / "no_dir"))
    with pytest.raises(InputError, match="matches no image files"):
        open_source(str(tmp_path / "*.jpg"))
    (tmp_path / "good.png").write_bytes(open(SAMPLES[0], "rb").read())
    (tmp_path / "bad.png").write_bytes(open(SAMPLES[1], "rb").read()[:200])  # truncated
    with pytest.raises(InputError, match=r"cannot read image .*bad\.png"):
        open_source(str(tmp_path))  # found when the folder is opened, before any frame is read
    with pytest.raises(InputError, match=r"video: give it alone"):
        open_source([str(tmp_path / "good.png"), str(tmp_path / "x.mp4")])


def test_mixed_sizes_get_one_shape_up_front_like_the_batch_loader(tmp_path):
    rng = np.random.default_rng(0)
    sizes = [(56, 70), (80, 100), (60, 61)]  # (H, W): one /14, two not
    paths = []
    for i, (h, w) in enumerate(sizes):
        paths.append(str(tmp_path / f"{i}.png"))
        write_png(paths[-1], rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    for mode in ("crop", "pad"):
        src = open_source(str(tmp_path), mode=mode)
        batch = load_images(paths, mode=mode)  # [N, 3, H, W]: upstream load_and_preprocess_images
        assert not src.uniform and (src.height, src.width) == batch.shape[2:]
        np.testing.assert_array_equal(np.stack(list(src)), batch.transpose(0, 2, 3, 1))


def test_video_lazy_decode_with_start_stride_max_frames(tmp_path):
    frames = _sample_rgb()
    video = tmp_path / "clip.mp4"
    write_mp4(video, frames)
    src = open_source(str(video), start=1, stride=2, max_frames=3)
    assert (src.kind, src.frame_ids, src.height, src.width) == ("video", (1, 3, 5), 56, 70)
    got = np.stack(list(src))
    assert got.shape == (3, 56, 70, 3) and got.dtype == np.float32
    # lossy codec: each decoded frame is nearest to the original it should be, and close to it
    err = np.abs(got[:, None] - frames[None].astype(np.float32) / 255).mean(axis=(2, 3, 4))  # [3, 8]
    np.testing.assert_array_equal(err.argmin(axis=1), [1, 3, 5])
    assert err.min(axis=1).max() < 0.05
    np.testing.assert_array_equal(next(src.iter_from(2)), got[2])  # resuming skips exactly
    with pytest.raises(InputError, match=r"--start 8 is past the end of .*clip\.mp4 \(8 frames\)"):
        open_source(str(video), start=8)
    announced = dataclasses.replace(src, frame_ids=(6, 7, 8, 9))  # a header that counts more frames than there are
    with pytest.warns(UserWarning, match=r"clip\.mp4 ended after 2 of the 4 selected frames"):
        assert len(list(announced)) == 2
    (tmp_path / "broken.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(InputError, match=r"cannot open video .*broken\.mp4"):
        open_source(str(tmp_path / "broken.mp4"))


def test_as_frames_accepts_load_images_output_paths_and_arrays():
    batch = load_images(SAMPLES[:3])  # [3, 3, 420, 518]: upstream resizes to width 518
    from_batch = list(as_frames(batch))
    assert [f.shape for f in from_batch] == [(420, 518, 3)] * 3
    np.testing.assert_array_equal(from_batch[1], batch[1].transpose(1, 2, 0))
    from_paths = np.stack(list(as_frames(SAMPLES[:3])))  # /14 sizes are used as given, as a Session does
    np.testing.assert_array_equal(from_paths, _sample_rgb()[:3] / np.float32(255.0))
    assert len(as_frames(TINY_FRAMES)) == 8
    hwc = batch.transpose(0, 2, 3, 1)
    np.testing.assert_array_equal(np.stack(list(as_frames(hwc))), hwc)
    with pytest.raises(ValueError, match=r"\[N, H, W, 3\] or \[N, 3, H, W\]"):
        as_frames(np.zeros((2, 5, 6, 7)))
    frames = [np.zeros((14, 14, 3))]
    assert as_frames(frames) is frames
