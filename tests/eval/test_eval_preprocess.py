"""Model-input preprocessing: the recon crop 640×480 → 522×392 → 518×392 with its K (eval-protocol
§1.2) and the pose/depth resize to 518-wide multiples of 14 (§2.1), against direct computations."""
import numpy as np
import pytest
from PIL import Image

from stac_jax.eval.datasets import nrgbd, seven_scenes
from stac_jax.eval.datasets.preprocess import (crop_resize_recon, recon_resolution,
                                               resize_for_eval, to_model_input)
from stac_jax.eval.geometry import unproject_depth
from stac_jax.eval.synthetic import Scene, loop_path


def expected_k(f, cx, cy):
    """dust3r's two-step intrinsics update written out for 640×480 → (522, 392) → (518, 392)."""
    s = max(518 / 640, 392 / 480) + 1e-8
    margin_x, margin_y = 640 * s - 522, 480 * s - 392
    cx1 = (cx + 0.5) * s - 0.5 * margin_x - 0.5
    cy1 = (cy + 0.5) * s - 0.5 * margin_y - 0.5
    return f * s, cx1 - 2, cy1 - 0


def test_seven_scenes_crop_and_intrinsics():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, size=(480, 640, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 5, size=(480, 640)).astype(np.float32)
    img, dep, k = crop_resize_recon(image, depth, seven_scenes.INTRINSIC)
    assert img.shape == (392, 518, 3) and dep.shape == (392, 518)
    f, cx, cy = expected_k(525.0, 320.0, 240.0)
    np.testing.assert_allclose([k[0, 0], k[1, 1], k[0, 2], k[1, 2]], [f, f, cx, cy], rtol=1e-12)
    np.testing.assert_allclose([k[0, 0], k[0, 2], k[1, 2]], [428.75, 258.908, 195.908], atol=1e-3)
    # depth: cv2 INTER_NEAREST to 522x392, then columns 2..520
    rows = np.floor(np.arange(392) * (480 / 392)).astype(int)
    cols = np.floor((np.arange(518) + 2) * (640 / 522)).astype(int)
    np.testing.assert_array_equal(dep, depth[rows][:, cols])
    # RGB: PIL LANCZOS to 522x392, then the same crop
    ref = np.asarray(Image.fromarray(image).resize((522, 392), Image.Resampling.LANCZOS))[:, 2:520]
    np.testing.assert_array_equal(img, ref)


def test_nrgbd_focal():
    _, _, k = crop_resize_recon(np.zeros((480, 640, 3), np.uint8), np.ones((480, 640), np.float32),
                                nrgbd.INTRINSIC)
    assert k[0, 0] == pytest.approx(452.64, abs=5e-3)


def test_preprocessed_gt_points_lie_on_the_scene():
    scene = Scene()
    c2w = loop_path(3, 0.3)[1]
    r = scene.render(c2w, seven_scenes.INTRINSIC, 480, 640)
    _, dep, k = crop_resize_recon(r.image, r.depth, seven_scenes.INTRINSIC)
    pts = unproject_depth(dep, k, c2w).reshape(-1, 3)
    dist = scene.surface_distance(pts)
    # nearest resampling moves each sample by < 1 source pixel: mm-level, except at depth edges
    assert np.median(dist) < 5e-3 and np.mean(dist < 1e-2) > 0.99
    k_off = k.copy()
    k_off[0, 2] += 2.0  # a 2-pixel principal-point error is clearly visible to this check
    off = scene.surface_distance(unproject_depth(dep, k_off, c2w).reshape(-1, 3))
    assert np.mean(off < 1e-2) < 0.9


def test_small_targets_and_errors():
    img, dep, k = crop_resize_recon(np.zeros((480, 640, 3), np.uint8),
                                    np.ones((480, 640), np.float32), seven_scenes.INTRINSIC, (70, 56))
    assert img.shape == (56, 70, 3)
    assert recon_resolution(518) == (518, 392) and recon_resolution(140) == (140, 112)
    with pytest.raises(ValueError, match="multiple of 14"):
        recon_resolution(100)
    with pytest.raises(ValueError, match="sizes differ"):
        crop_resize_recon(np.zeros((480, 640, 3), np.uint8), np.ones((240, 320)), np.eye(3))
    with pytest.raises(ValueError, match="uint8"):
        crop_resize_recon(np.zeros((480, 640, 3)), np.ones((480, 640)), np.eye(3))


@pytest.mark.parametrize("hw,expected", [((480, 640), (378, 518)), ((436, 1024), (210, 518)),
                                         ((375, 1242), (154, 518)), ((968, 1296), (378, 518))])
def test_eval_resize_shapes_and_pixels(hw, expected):
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, size=hw + (3,), dtype=np.uint8)
    out = resize_for_eval(image)
    assert out.shape == expected + (3,)
    h, w = hw
    first = (518, int(round(h * 518 / w)))
    ref = Image.fromarray(image).resize(first, Image.Resampling.LANCZOS)
    ref = np.asarray(ref.resize((expected[1], expected[0]), Image.Resampling.LANCZOS))
    np.testing.assert_array_equal(out, ref)


def test_eval_resize_upscales_small_images_with_bicubic():
    image = np.random.default_rng(2).integers(0, 256, size=(60, 80, 3), dtype=np.uint8)
    out = resize_for_eval(image, size=140)
    ref = Image.fromarray(image).resize((140, 105), Image.Resampling.BICUBIC)
    ref = np.asarray(ref.resize((140, 98), Image.Resampling.LANCZOS))
    np.testing.assert_array_equal(out, ref)
    with pytest.raises(ValueError, match="square"):
        resize_for_eval(np.zeros((50, 50, 3), np.uint8))
    assert to_model_input(np.full((2, 2, 3), 255, np.uint8)).max() == 1.0
