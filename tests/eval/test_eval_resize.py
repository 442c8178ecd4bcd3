"""The numpy INTER_NEAREST / INTER_CUBIC equal OpenCV 5.1's recorded outputs (eval-protocol §1.2, §3.1)."""
from pathlib import Path

import numpy as np
import pytest

from stac_jax.eval.resize import resize_cubic, resize_nearest

FIXTURE = np.load(Path(__file__).parent / "fixtures" / "open3d_cv2_reference.npz")


@pytest.mark.parametrize("case", range(5))
def test_equal_to_opencv(case):
    img = FIXTURE[f"cv{case}_input"]
    ref_cubic, ref_nearest = FIXTURE[f"cv{case}_cubic"], FIXTURE[f"cv{case}_nearest"]
    size = (ref_cubic.shape[1], ref_cubic.shape[0])
    np.testing.assert_allclose(resize_cubic(img, size), ref_cubic, atol=1e-5)
    np.testing.assert_array_equal(resize_nearest(img, size), ref_nearest)


def test_nearest_index_map_at_recon_size():
    idx = np.arange(480)[:, None] * 640 + np.arange(640)[None]
    out = resize_nearest(idx, (522, 392))
    np.testing.assert_array_equal(out, FIXTURE["cv_nearest_rows"][:, None] * 640
                                  + FIXTURE["cv_nearest_cols"][None])


def test_cubic_properties_and_errors():
    const = np.full((10, 14), 3.5, dtype=np.float32)
    np.testing.assert_allclose(resize_cubic(const, (33, 21)), 3.5, atol=1e-6)
    ramp = np.tile(np.arange(16, dtype=np.float32), (4, 1))
    np.testing.assert_allclose(resize_cubic(ramp, (16, 8)), np.tile(np.arange(16), (8, 1)), atol=1e-5)
    rgb = np.random.default_rng(0).random((6, 7, 3)).astype(np.float32)
    out = resize_cubic(rgb, (9, 5))
    np.testing.assert_allclose(out[..., 1], resize_cubic(rgb[..., 1], (9, 5)), atol=1e-6)
    with pytest.raises(TypeError, match="float"):
        resize_cubic(np.zeros((4, 4), np.uint16), (2, 2))
    with pytest.raises(ValueError, match="positive"):
        resize_nearest(np.zeros((4, 4)), (0, 2))
