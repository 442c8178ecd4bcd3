"""Small camera-geometry helpers shared by the readers, the synthetic scenes and the metrics.

Conventions (eval-protocol, "Notation"): OpenCV camera frame (x right, y down, z forward);
`c2w` is camera-to-world, `w2c` world-to-camera, both [4, 4] (or [S, 4, 4]) float64.
Shape letters: `S` frames, `H`, `W` image rows/cols, `N` points.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# OpenGL camera (x right, y up, z backward) <-> OpenCV camera: flip camera axes y and z.
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def as_homogeneous(pose: np.ndarray) -> np.ndarray:
    """[..., 3, 4] or [..., 4, 4] pose → [..., 4, 4] float64."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape[-2:] == (4, 4):
        return pose.copy()
    if pose.shape[-2:] != (3, 4):
        raise ValueError(f"pose must be [..., 3, 4] or [..., 4, 4], got {pose.shape}")
    bottom = np.broadcast_to([0.0, 0.0, 0.0, 1.0], pose.shape[:-2] + (1, 4))
    return np.concatenate([pose, bottom], axis=-2)


def invert_se3(pose: np.ndarray) -> np.ndarray:
    """Closed-form inverse of rigid [..., 4, 4] (or [..., 3, 4]) poses."""
    pose = as_homogeneous(pose)
    rot = pose[..., :3, :3]
    trans = pose[..., :3, 3]
    out = np.zeros_like(pose)
    out[..., :3, :3] = np.swapaxes(rot, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", rot, trans)
    out[..., 3, 3] = 1.0
    return out


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a [4, 4] (or [3, 4]) transform to points [..., 3]."""
    pose = as_homogeneous(pose)
    points = np.asarray(points, dtype=np.float64)
    return points @ pose[:3, :3].T + pose[:3, 3]


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixel indices (u = column, v = row), each [H, W] float64 (no +0.5: §1.2 step 7)."""
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64),
                       indexing="ij")
    return u, v


def unproject_depth(depth: np.ndarray, intrinsic: np.ndarray,
                    c2w: np.ndarray | None = None) -> np.ndarray:
    """z-depth [H, W] → points [H, W, 3]: `c2w · K⁻¹ [u, v, 1] · d` (eval-protocol §1.2 step 7).

    With `c2w=None` the points stay in the camera frame.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be [H, W], got {depth.shape}")
    k = np.asarray(intrinsic, dtype=np.float64)
    if k.shape != (3, 3):
        raise ValueError(f"intrinsic must be [3, 3], got {k.shape}")
    u, v = pixel_grid(*depth.shape)
    x = (u - k[0, 2]) / k[0, 0] * depth
    y = (v - k[1, 2]) / k[1, 1] * depth
    points = np.stack([x, y, depth], axis=-1)  # [H, W, 3]
    if c2w is not None:
        points = transform_points(c2w, points)
    return points


def project_points(points_cam: np.ndarray, intrinsic: np.ndarray) -> np.ndarray:
    """Camera-frame points [..., 3] → pixel coordinates [..., 2] (u, v) in the same convention."""
    k = np.asarray(intrinsic, dtype=np.float64)
    z = points_cam[..., 2]
    u = k[0, 0] * points_cam[..., 0] / z + k[0, 2]
    v = k[1, 1] * points_cam[..., 1] / z + k[1, 2]
    return np.stack([u, v], axis=-1)


def lower_nanmedian(values: np.ndarray) -> float:
    """`torch.nanmedian` of a flat array: the *lower* of the two middle values for an even count.

    The recon pre-alignment (eval-protocol §1.4) runs on torch; numpy's median would average the
    two middle values instead. NaN entries are ignored; all-NaN gives NaN.
    """
    flat = np.asarray(values, dtype=np.float64).ravel()
    flat = flat[~np.isnan(flat)]
    if flat.size == 0:
        return float("nan")
    k = (flat.size - 1) // 2
    return float(np.partition(flat, k)[k])


def c2w_to_tum(c2w: np.ndarray) -> np.ndarray:
    """[S, 4, 4] c2w → [S, 7] rows `tx ty tz qx qy qz qw` (scipy xyzw order, TUM file order)."""
    c2w = as_homogeneous(c2w)
    quat = Rotation.from_matrix(c2w[:, :3, :3]).as_quat()  # [S, 4] xyzw
    return np.concatenate([c2w[:, :3, 3], quat], axis=1)


def tum_to_c2w(rows: np.ndarray) -> np.ndarray:
    """[S, 7] `tx ty tz qx qy qz qw` → [S, 4, 4] c2w (the quaternion is normalised)."""
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != 7:
        raise ValueError(f"TUM rows must be [S, 7], got {rows.shape}")
    out = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    out[:, :3, :3] = Rotation.from_quat(rows[:, 3:]).as_matrix()
    out[:, :3, 3] = rows[:, :3]
    return out


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV c2w [4, 4] of a camera at `eye` looking at `target` (world `up` maps to image −y)."""
    eye = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    norm = np.linalg.norm(right)
    if norm < 1e-9:
        raise ValueError("look_at: view direction is parallel to `up`")
    right /= norm
    down = np.cross(forward, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, forward, eye
    return c2w
