"""Image preprocessing: bit-exact against upstream `load_and_preprocess_images`, mixed sizes, in-memory frames."""
from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

import stac_jax
from conftest import FIXTURES
from stac_jax.io import preprocess_frame, read_rgb

PRE = FIXTURES / "preprocess"
REFERENCE = dict(np.load(PRE / "preprocess_reference.npz"))
SHAPES = json.loads((PRE / "preprocess_shapes.json").read_text())


def _u8(x: np.ndarray) -> np.ndarray:
    return np.round(x * 255).astype(np.uint8)


def test_fixture_covers_every_image_and_mode():
    images = sorted(p.name for p in PRE.iterdir() if p.suffix in (".png", ".jpg"))
    assert sorted(REFERENCE) == sorted(SHAPES) == sorted(f"{n}:{m}" for n in images for m in ("crop", "pad"))


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_matches_upstream_exactly(name):
    file, mode = name.split(":")
    out = stac_jax.load_images([PRE / file], mode)
    assert out.dtype == np.float32 and out.shape == (1, *SHAPES[name])
    assert out.min() >= 0.0 and out.max() <= 1.0
    want = REFERENCE[name]
    got = _u8(out[0])
    assert got.shape == want.shape
    diff = np.flatnonzero(got != want)
    assert diff.size == 0, f"{name}: {diff.size} values differ, first at flat index {diff[:5]}"


def _pad_reference(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """uint8 [3, h0, w0] -> [3, h, w], centred (top/left = pad // 2), white (255)."""
    out = np.full((3, h, w), 255, np.uint8)
    top, left = (h - img.shape[1]) // 2, (w - img.shape[2]) // 2
    out[:, top:top + img.shape[1], left:left + img.shape[2]] = img
    return out


def test_mixed_sizes_are_padded_white_and_centred():
    files = ["landscape_640x480.png", "wide_1024x436.png", "portrait_480x640.png"]
    out = stac_jax.load_images([PRE / f for f in files], "crop")
    singles = [REFERENCE[f"{f}:crop"] for f in files]
    h = max(s.shape[1] for s in singles)
    w = max(s.shape[2] for s in singles)
    assert out.shape == (3, 3, h, w) == (3, 3, 518, 518)
    for got, single in zip(out, singles):
        np.testing.assert_array_equal(_u8(got), _pad_reference(single, h, w))
    # the wide image (224 rows) sits in rows 147..370, exactly white (1.0) above and below
    assert np.all(out[1][:, :147] == 1.0) and np.all(out[1][:, 147 + 224:] == 1.0)
    assert not np.all(out[1][:, 147:147 + 224] == 1.0)


def test_same_size_lists_are_not_padded():
    out = stac_jax.load_images([PRE / "landscape_640x480.png", PRE / "gray_320x240.png"], "crop")
    assert out.shape == (2, 3, 392, 518)
    np.testing.assert_array_equal(_u8(out[1]), REFERENCE["gray_320x240.png:crop"])


def test_multiple_of_14_frames_are_kept():
    rng = np.random.default_rng(0)
    u8 = rng.integers(0, 256, (56, 70, 3), dtype=np.uint8)
    got = preprocess_frame(u8)
    assert got.dtype == np.float32 and got.shape == (56, 70, 3)
    np.testing.assert_array_equal(got, u8.astype(np.float32) / 255.0)
    f32 = rng.random((28, 42, 3), dtype=np.float32)
    np.testing.assert_array_equal(preprocess_frame(f32), f32)
    f64 = rng.random((14, 14, 3))
    got64 = preprocess_frame(f64)
    assert got64.dtype == np.float32
    np.testing.assert_array_equal(got64, f64.astype(np.float32))


@pytest.mark.parametrize("mode", ["crop", "pad"])
def test_other_sizes_take_the_crop_or_pad_path(tmp_path, mode):
    rng = np.random.default_rng(1)
    u8 = rng.integers(0, 256, (100, 150, 3), dtype=np.uint8)
    Image.fromarray(u8).save(tmp_path / "frame.png")
    want = stac_jax.load_images([tmp_path / "frame.png"], mode)[0].transpose(1, 2, 0)
    got = preprocess_frame(u8, mode)
    assert got.shape == want.shape == ((350, 518, 3) if mode == "crop" else (518, 518, 3))
    np.testing.assert_array_equal(got, want)
    # a float frame is quantised to uint8 first, like a saved image
    as_float = u8.astype(np.float32) / 255.0
    np.testing.assert_array_equal(preprocess_frame(as_float, mode), want)


def test_in_memory_photo_equals_loading_the_file():
    u8 = read_rgb(PRE / "landscape_640x480.png")
    assert u8.shape == (480, 640, 3) and u8.dtype == np.uint8
    np.testing.assert_array_equal(_u8(preprocess_frame(u8)), REFERENCE["landscape_640x480.png:crop"].transpose(1, 2, 0))


def test_rgba_is_composited_on_white():
    u8 = read_rgb(PRE / "rgba_300x200.png")
    with Image.open(PRE / "rgba_300x200.png") as im:
        rgba = np.asarray(im.convert("RGBA"), np.float64)
    alpha = rgba[..., 3:] / 255.0
    want = rgba[..., :3] * alpha + 255.0 * (1 - alpha)
    assert np.abs(u8.astype(np.float64) - want).max() <= 1.0


def test_unreadable_files_are_named(tmp_path):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG not really")
    with pytest.raises(ValueError, match=r"cannot read image .*broken\.png"):
        stac_jax.load_images([PRE / "gray_320x240.png", bad])
    with pytest.raises(ValueError, match=r"cannot read image .*missing\.jpg"):
        stac_jax.load_images([tmp_path / "missing.jpg"])
    with pytest.raises(ValueError, match=r"cannot read image .*broken\.png"):
        read_rgb(bad)


def test_bad_arguments():
    with pytest.raises(ValueError, match="at least one path"):
        stac_jax.load_images([])
    with pytest.raises(ValueError, match=r"mode must be 'crop' or 'pad'.*'stretch'"):
        stac_jax.load_images([PRE / "gray_320x240.png"], "stretch")
    with pytest.raises(TypeError, match="int32"):
        preprocess_frame(np.zeros((14, 14, 3), np.int32))
