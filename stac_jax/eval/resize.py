"""numpy re-implementations of the two OpenCV resizes the upstream evaluation uses.

- `resize_nearest`: `cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST)`, used on GT depth
  in the recon preprocessing (eval-protocol §1.2 step 4): source index floor(x · src/dst).
- `resize_cubic`: `cv2.resize(pred, (W, H), interpolation=cv2.INTER_CUBIC)`, used to bring the
  predicted depth to GT size in video depth (eval-protocol §3.1): Keys cubic with A = −0.75,
  half-pixel centres, replicated borders.
`tests/eval` checks both against values recorded from opencv-python-headless 5.1.

Shape letters: `H`, `W` rows/cols.
"""
from __future__ import annotations

import numpy as np


def _check(image: np.ndarray, size: tuple[int, int]) -> tuple[int, int]:
    if image.ndim not in (2, 3):
        raise ValueError(f"image must be [H, W] or [H, W, C], got {image.shape}")
    width, height = (int(s) for s in size)
    if width <= 0 or height <= 0:
        raise ValueError(f"size must be positive (W, H), got {size}")
    return width, height


def _nearest_index(dst: int, src: int) -> np.ndarray:
    inv_scale = dst / src
    scale = 1.0 / inv_scale
    idx = np.floor(np.arange(dst) * scale).astype(np.int64)
    return np.minimum(idx, src - 1)


def resize_nearest(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """cv2 INTER_NEAREST to `size = (W, H)`, any dtype, [H, W] or [H, W, C]."""
    width, height = _check(image, size)
    rows = _nearest_index(height, image.shape[0])
    cols = _nearest_index(width, image.shape[1])
    return image[rows][:, cols]


def _cubic_weights(dst: int, src: int) -> tuple[np.ndarray, np.ndarray]:
    """Source indices [dst, 4] (clamped) and Keys weights [dst, 4] along one axis."""
    scale = 1.0 / (dst / src)
    fx = (np.arange(dst) + 0.5) * scale - 0.5
    sx = np.floor(fx)
    t = fx - sx
    a = -0.75
    w0 = ((a * (t + 1) - 5 * a) * (t + 1) + 8 * a) * (t + 1) - 4 * a
    w1 = ((a + 2) * t - (a + 3)) * t * t + 1
    w2 = ((a + 2) * (1 - t) - (a + 3)) * (1 - t) * (1 - t) + 1
    w3 = 1.0 - w0 - w1 - w2
    idx = sx.astype(np.int64)[:, None] + np.arange(-1, 3)[None, :]
    return np.clip(idx, 0, src - 1), np.stack([w0, w1, w2, w3], axis=1)


def resize_cubic(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """cv2 INTER_CUBIC to `size = (W, H)` for float images [H, W] or [H, W, C]; returns float32."""
    width, height = _check(image, size)
    img = np.asarray(image, dtype=np.float64)
    if not np.issubdtype(np.asarray(image).dtype, np.floating):
        raise TypeError(f"resize_cubic expects a float image, got {np.asarray(image).dtype}")
    cidx, cw = _cubic_weights(width, img.shape[1])
    ridx, rw = _cubic_weights(height, img.shape[0])
    extra = img.shape[2:]
    # horizontal pass: [H_src, W, ...]
    tmp = np.einsum("hwk...,wk->hw...", img[:, cidx], cw)
    out = np.einsum("hkw...,hk->hw...", tmp[ridx], rw)
    return out.astype(np.float32).reshape((height, width) + extra)
