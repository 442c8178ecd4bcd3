"""COLMAP text model (`cameras.txt`, `images.txt`, `points3D.txt`) of the predicted cameras and points.

One PINHOLE camera per frame (fx, fy, cx, cy from the predicted intrinsic); image poses are world-to-camera
(COLMAP's convention, quaternion w first); points carry colours and no tracks (the model predicts dense points,
not feature matches).
"""
from __future__ import annotations

import os

import numpy as np

from stac_jax.io import rotation_to_quaternion


def finite_intrinsics(intrinsics: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, int]:
    """[N, 3, 3] -> (a copy where a non-finite or non-positive focal length is replaced by max(H, W), i.e. a
    ~53 degree field of view, and the principal point by the image centre; how many cameras were replaced).
    Other tools reject such cameras; a trained model does not predict them, the bundled random one can."""
    k = np.array(intrinsics, np.float64)
    f = k[:, [0, 1], [0, 1]]
    bad = ~np.all(np.isfinite(k.reshape(len(k), -1)), axis=1) | np.any(f <= 0, axis=1)
    h, w = size
    k[bad] = [[max(h, w), 0, w / 2], [0, max(h, w), h / 2], [0, 0, 1]]
    return k, int(bad.sum())


def write_colmap(directory, names, extrinsics: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int],
                 points: np.ndarray, colors: np.ndarray) -> None:
    """extrinsics [N, 3, 4] world-to-camera, intrinsics [N, 3, 3], size (H, W), points [M, 3], colors [M, 3]
    in [0, 1] -> `directory/{cameras,images,points3D}.txt`."""
    os.makedirs(directory, exist_ok=True)
    h, w = size
    with open(os.path.join(directory, "cameras.txt"), "w") as f:
        f.write("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        f.write(f"# Number of cameras: {len(intrinsics)}\n")
        for i, k in enumerate(np.asarray(intrinsics, np.float64), start=1):
            f.write(f"{i} PINHOLE {w} {h} {k[0, 0]:.9g} {k[1, 1]:.9g} {k[0, 2]:.9g} {k[1, 2]:.9g}\n")
    with open(os.path.join(directory, "images.txt"), "w") as f:
        f.write("# Image list with two lines of data per image:\n"
                "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n")
        f.write(f"# Number of images: {len(extrinsics)}\n")
        for i, (name, e) in enumerate(zip(names, np.asarray(extrinsics, np.float64)), start=1):
            qx, qy, qz, qw = rotation_to_quaternion(e[:, :3])
            t = e[:, 3]
            f.write(f"{i} {qw:.12g} {qx:.12g} {qy:.12g} {qz:.12g} {t[0]:.12g} {t[1]:.12g} {t[2]:.12g} {i} {name}\n\n")
    rgb = np.clip(np.round(np.asarray(colors, np.float64) * 255.0), 0, 255).astype(np.uint8)
    with open(os.path.join(directory, "points3D.txt"), "w") as f:
        f.write("# 3D point list with one line of data per point:\n"
                "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")
        f.write(f"# Number of points: {len(points)}\n")
        lines = [f"{i} {p[0]:.7g} {p[1]:.7g} {p[2]:.7g} {c[0]} {c[1]} {c[2]} 0\n"
                 for i, (p, c) in enumerate(zip(np.asarray(points, np.float64), rgb), start=1)]
        f.writelines(lines)
