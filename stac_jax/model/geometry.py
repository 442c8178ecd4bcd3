"""Pose encoding ↔ camera matrices and depth unprojection (architecture.md §1.8). Pure numpy-compatible jnp."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def quat_to_mat(q):
    """[..., 4] XYZW quaternion (any norm) -> [..., 3, 3] rotation."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    two_s = 2.0 / jnp.sum(q * q, axis=-1)
    m = jnp.stack([
        1 - two_s * (y * y + z * z), two_s * (x * y - z * w), two_s * (x * z + y * w),
        two_s * (x * y + z * w), 1 - two_s * (x * x + z * z), two_s * (y * z - x * w),
        two_s * (x * z - y * w), two_s * (y * z + x * w), 1 - two_s * (x * x + y * y),
    ], axis=-1)
    return m.reshape(q.shape[:-1] + (3, 3))


def pose_encoding_to_extri_intri(pose_enc, image_hw):
    """pose_enc [..., 9] (absT_quaR_FoV) -> (extrinsic [..., 3, 4] world-to-camera, intrinsic [..., 3, 3])."""
    h, w = image_hw
    t, q, fov_h, fov_w = pose_enc[..., :3], pose_enc[..., 3:7], pose_enc[..., 7], pose_enc[..., 8]
    extrinsic = jnp.concatenate([quat_to_mat(q), t[..., None]], axis=-1)
    fy = (h / 2.0) / jnp.tan(fov_h / 2.0)
    fx = (w / 2.0) / jnp.tan(fov_w / 2.0)
    zeros, ones = jnp.zeros_like(fx), jnp.ones_like(fx)
    intrinsic = jnp.stack([fx, zeros, zeros + w / 2.0, zeros, fy, zeros + h / 2.0, zeros, zeros, ones], axis=-1)
    return extrinsic, intrinsic.reshape(pose_enc.shape[:-1] + (3, 3)).astype(jnp.float32)


def camera_to_world(extrinsic):
    """[..., 3, 4] world-to-camera -> [..., 4, 4] camera-to-world, via (Rᵀ, -Rᵀt). numpy."""
    extrinsic = np.asarray(extrinsic, np.float64)
    r, t = extrinsic[..., :3, :3], extrinsic[..., :3, 3]
    rt = np.swapaxes(r, -1, -2)
    out = np.zeros(extrinsic.shape[:-2] + (4, 4))
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, t)
    out[..., 3, 3] = 1.0
    return out


def unproject_depth(depth, extrinsic, intrinsic):
    """depth [H, W], extrinsic [3, 4] w2c, intrinsic [3, 3] -> world points [H, W, 3] (numpy, float64 maths)."""
    depth = np.asarray(depth, np.float64)
    k = np.asarray(intrinsic, np.float64)
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    cam = np.stack([(u - k[0, 2]) * depth / k[0, 0], (v - k[1, 2]) * depth / k[1, 1], depth], axis=-1)
    c2w = camera_to_world(extrinsic)
    return (cam @ c2w[:3, :3].T + c2w[:3, 3]).astype(np.float32)
