"""Model-input preprocessing of the evaluation frames.

- `crop_resize_recon` — the recon loaders' `_crop_resize_if_necessary` (eval-protocol §1.2
  steps 3–5): crop centred on the principal point, rescale so the output covers the target
  (RGB with PIL LANCZOS when shrinking, else BICUBIC; depth with cv2-style INTER_NEAREST),
  intrinsics in the COLMAP convention, then a centred crop to the target (640×480 → 522×392 →
  518×392 at the default size).
- `resize_for_eval` — `load_images_for_eval(size, crop=False, patch_size=14)` of the pose and
  video-depth evaluations (eval-protocol §2.1): long side to `size`, then a resize (not a crop)
  to multiples of 14 (518×378 for 4:3 inputs).
Model frames are the uint8 result / 255 (the model's [0, 1] input, §1.2 step 6).

Note on K: the upstream code also subtracts half of the fractional rescale margin
(`camera_matrix_of_crop(..., scaling=s)` with `offset = 0.5·(W·s − floor(W·s))`); this port does
the same, which puts 7-Scenes' cx at 258.91 (the protocol text's 259.24 leaves that term out).

Shape letters: `H`, `W` rows/cols.
"""
from __future__ import annotations

import numpy as np
from PIL import Image

from stac_jax.eval.resize import resize_nearest

PATCH = 14
PAPER_RECON_RESOLUTION = (518, 392)  # (W, H), `--size 518` of the recon launch (§1.2)


def recon_resolution(width: int) -> tuple[int, int]:
    """(W, H) of the recon views for a target width: 518 → (518, 392); H keeps 392/518, ×14."""
    if width % PATCH or width <= 0:
        raise ValueError(f"recon width must be a positive multiple of {PATCH}, got {width}")
    if width == PAPER_RECON_RESOLUTION[0]:
        return PAPER_RECON_RESOLUTION
    height = PATCH * int(np.floor(width * 392 / 518 / PATCH + 0.5))
    return width, max(height, PATCH)


def _colmap_rescale(k: np.ndarray, in_res, out_res, scaling: float) -> np.ndarray:
    """dust3r `camera_matrix_of_crop(K, in_res, out_res, scaling)` with offset 0.5·margins."""
    margins = np.asarray(in_res, dtype=np.float64) * scaling - np.asarray(out_res, dtype=np.float64)
    if np.any(margins < 0):
        raise ValueError(f"cannot crop {out_res} out of {in_res} scaled by {scaling}")
    out = k.copy()
    out[:2, 2] += 0.5
    out[:2, :] *= scaling
    out[:2, 2] -= 0.5 * margins
    out[:2, 2] -= 0.5
    return out


def crop_resize_recon(image: np.ndarray, depth: np.ndarray, intrinsic: np.ndarray,
                      resolution: tuple[int, int] = PAPER_RECON_RESOLUTION
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(image [H, W, 3] uint8, depth [H, W] metres, K [3, 3]) → the same at `resolution = (W, H)`."""
    image = np.asarray(image)
    depth = np.asarray(depth, dtype=np.float32)
    k = np.asarray(intrinsic, dtype=np.float64).copy()
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be [H, W, 3] uint8, got {image.shape} {image.dtype}")
    if depth.shape != image.shape[:2]:
        raise ValueError(f"depth {depth.shape} and image {image.shape[:2]} sizes differ")
    height, width = depth.shape
    # step 3: crop centred on the principal point
    cx, cy = (int(v) for v in np.round(k[:2, 2]))
    mx, my = min(cx, width - cx), min(cy, height - cy)
    if mx <= 0 or my <= 0:
        raise ValueError(f"principal point ({k[0, 2]}, {k[1, 2]}) outside the {width}x{height} image")
    left, top = cx - mx, cy - my
    image, depth = image[top:cy + my, left:cx + mx], depth[top:cy + my, left:cx + mx]
    k[0, 2] -= left
    k[1, 2] -= top
    height, width = depth.shape
    target = tuple(int(v) for v in resolution)
    if height > 1.1 * width:  # portrait views take the transposed target
        target = target[::-1]
    # step 4: rescale so that the output covers the target
    scale = max(target[0] / width, target[1] / height) + 1e-8
    out_size = tuple(int(v) for v in np.floor(np.array([width, height]) * scale))
    resample = Image.Resampling.LANCZOS if scale < 1 else Image.Resampling.BICUBIC
    image = np.asarray(Image.fromarray(image).resize(out_size, resample=resample))
    depth = resize_nearest(depth, out_size)
    k = _colmap_rescale(k, (width, height), out_size, scale)
    # step 5: centred crop to the target
    k_out = _colmap_rescale(k, out_size, target, 1.0)
    left, top = (int(v) for v in np.round(k[:2, 2] - k_out[:2, 2]))
    image = image[top:top + target[1], left:left + target[0]]
    depth = depth[top:top + target[1], left:left + target[0]]
    k[0, 2] -= left
    k[1, 2] -= top
    return np.ascontiguousarray(image), np.ascontiguousarray(depth), k


def resize_for_eval(image: np.ndarray, size: int = 518, patch: int = PATCH) -> np.ndarray:
    """`load_images_for_eval(size, crop=False)` on one [H, W, 3] uint8 image (§2.1)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be [H, W, 3] uint8, got {image.shape} {image.dtype}")
    if size == 224:
        raise ValueError("size 224 takes the square-crop branch upstream, which is not ported")
    pil = Image.fromarray(image)
    longest = max(pil.size)
    resample = Image.Resampling.LANCZOS if longest > size else Image.Resampling.BICUBIC
    pil = pil.resize(tuple(int(round(v * size / longest)) for v in pil.size), resample)
    width, height = pil.size
    if width == height:
        raise ValueError("square inputs take a non-integer height upstream (3/4 of the width); "
                         "not supported")
    cx, cy = width // 2, height // 2
    half_w = ((2 * cx) // patch) * (patch // 2)
    half_h = ((2 * cy) // patch) * (patch // 2)
    if half_w == 0 or half_h == 0:
        raise ValueError(f"image {image.shape[:2]} is too small for size {size}")
    return np.asarray(pil.resize((2 * half_w, 2 * half_h), Image.Resampling.LANCZOS))


def to_model_input(image: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3] → float32 [H, W, 3] in [0, 1] (the `(ImgNorm + 1) / 2` of §1.2 step 6)."""
    return np.asarray(image, dtype=np.float32) / 255.0
