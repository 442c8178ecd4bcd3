"""`scene.glb`: the point cloud and one camera frustum per frame, as a glTF binary (trimesh)."""
from __future__ import annotations

import numpy as np

from stac_jax.model.geometry import camera_to_world


def frustum_corners(extrinsic: np.ndarray, intrinsic: np.ndarray, size: tuple[int, int], depth: float) -> np.ndarray:
    """[5, 3] world points: the camera centre and the image corners unprojected at `depth`."""
    h, w = size
    k_inv = np.linalg.inv(np.asarray(intrinsic, np.float64))
    pix = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], np.float64)
    cam = np.concatenate([np.zeros((1, 3)), (pix @ k_inv.T) * depth])  # [5, 3] camera frame
    c2w = camera_to_world(np.asarray(extrinsic, np.float64))
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def write_glb(path, points: np.ndarray, colors: np.ndarray, extrinsics: np.ndarray, intrinsics: np.ndarray,
              size: tuple[int, int], frustum_depth: float) -> None:
    """points [M, 3], colors [M, 3] in [0, 1], extrinsics [N, 3, 4] world-to-camera, intrinsics [N, 3, 3]."""
    import trimesh

    scene = trimesh.Scene()
    if len(points):
        rgba = np.concatenate([np.clip(np.round(colors * 255), 0, 255), np.full((len(colors), 1), 255)], axis=1)
        scene.add_geometry(trimesh.PointCloud(np.asarray(points, np.float64), colors=rgba.astype(np.uint8)),
                           geom_name="points")
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])  # four sides of the pyramid
    for i, (e, k) in enumerate(zip(extrinsics, intrinsics)):
        mesh = trimesh.Trimesh(frustum_corners(e, k, size, frustum_depth), faces, process=False)
        mesh.visual.face_colors = [230, 40, 40, 255]
        scene.add_geometry(mesh, geom_name=f"camera_{i:06d}")
    with open(path, "wb") as f:
        f.write(scene.export(file_type="glb"))
