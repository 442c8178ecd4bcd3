"""Shared helpers of the eval tests (imported by path; not a test module)."""
from __future__ import annotations

import numpy as np

from stac_jax.eval.synthetic import Scene, loop_path


def small_views(num=3, height=48, width=64, loops=0.25, seed=0):
    """GT of a few small synthetic views: (world points [S,H,W,3], valid [S,H,W], c2w [S,4,4], K, scene)."""
    scene = Scene()
    c2w = loop_path(num, loops)
    k = np.array([[50.0, 0, width / 2], [0, 50.0, height / 2], [0, 0, 1]])
    points, valid = [], []
    rng = np.random.default_rng(seed)
    for pose in c2w:
        r = scene.render(pose, k, height, width)
        points.append(r.points)
        valid.append(rng.random((height, width)) > 0.05)  # a few holes, as real sensors have
    return np.stack(points), np.stack(valid), c2w, k, scene


def to_frame(c2w0, points):
    """World points → the frame of the camera `c2w0`."""
    w2c = np.linalg.inv(c2w0)
    return points @ w2c[:3, :3].T + w2c[:3, 3]


def brute_nn(query, ref):
    """Distances and indices of each query point's nearest ref point, by brute force."""
    d2 = ((query[:, None, :] - ref[None, :, :]) ** 2).sum(-1)
    j = d2.argmin(1)
    return np.sqrt(d2[np.arange(len(query)), j]), j
