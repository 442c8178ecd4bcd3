"""Record reference outputs of Open3D and OpenCV for the eval tests (run by hand, not by pytest).

Neither library is a CI dependency (Open3D is ~600 MB with its dependencies), so their outputs on
fixed inputs are stored in `fixtures/open3d_cv2_reference.npz`, inputs included:

    pip install --target /tmp/o3d open3d-cpu==0.20.0 opencv-python-headless==5.1.0.95
    PYTHONPATH=/tmp/o3d python tests/eval/make_fixtures.py

(open3d-cpu also needs libusb-1.0 on the loader path.)
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

OUT = Path(__file__).parent / "fixtures" / "open3d_cv2_reference.npz"


def _pcd(points):
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))


def _surface_cloud(rng, n):
    """Points on a bumpy height field plus a box corner: curved and sharp parts."""
    xy = rng.uniform(-1, 1, size=(n, 2))
    z = 0.15 * np.sin(3 * xy[:, 0]) * np.cos(2 * xy[:, 1])
    pts = np.column_stack([xy, z])
    wall = np.column_stack([np.full(n // 3, 1.0), rng.uniform(-1, 1, n // 3), rng.uniform(0, 0.6, n // 3)])
    return np.concatenate([pts, wall])


def main():
    rng = np.random.default_rng(1234)
    data = {}
    # --- ICP: three cases (small motion; larger motion with noise; partial overlap)
    for case, (angle, trans, noise, crop) in enumerate([(3.0, 0.02, 0.0, False),
                                                       (6.0, 0.05, 0.003, False),
                                                       (4.0, 0.03, 0.002, True)]):
        target = _surface_cloud(rng, 1500)
        rot = Rotation.from_rotvec(np.deg2rad(angle) * np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]))
        source = rot.inv().apply(target - trans) + rng.normal(scale=noise, size=target.shape) if noise else \
            rot.inv().apply(target - trans)
        if crop:
            source = source[source[:, 0] < 0.5]
        reg = o3d.pipelines.registration.registration_icp(
            _pcd(source), _pcd(target), 0.1, np.eye(4),
            o3d.pipelines.registration.TransformationEstimationPointToPoint())
        data[f"icp{case}_source"] = source
        data[f"icp{case}_target"] = target
        data[f"icp{case}_transformation"] = np.asarray(reg.transformation)
        data[f"icp{case}_fitness"] = np.float64(reg.fitness)
        data[f"icp{case}_rmse"] = np.float64(reg.inlier_rmse)
    # --- normals: noisy sphere, surface cloud, small random cloud (< 30 points)
    sphere = rng.normal(size=(1000, 3))
    sphere = sphere / np.linalg.norm(sphere, axis=1, keepdims=True) * 0.7 + rng.normal(scale=0.002, size=(1000, 3))
    for name, pts in (("sphere", sphere), ("surface", _surface_cloud(rng, 1200)),
                      ("small", rng.uniform(size=(20, 3)))):
        pcd = _pcd(pts)
        pcd.estimate_normals()
        data[f"normals_{name}_points"] = pts
        data[f"normals_{name}"] = np.asarray(pcd.normals)
    # --- the whole §1.6–1.7 pipeline on one pair of clouds
    gt = _surface_cloud(rng, 1500)
    pred = Rotation.from_rotvec([0.02, -0.01, 0.03]).apply(gt) + [0.02, -0.01, 0.015]
    pred = pred + rng.normal(scale=0.004, size=pred.shape)
    pcd, pcd_gt = _pcd(pred), _pcd(gt)
    reg = o3d.pipelines.registration.registration_icp(
        pcd, pcd_gt, 0.1, np.eye(4), o3d.pipelines.registration.TransformationEstimationPointToPoint())
    pcd = pcd.transform(reg.transformation)
    pcd.estimate_normals()
    pcd_gt.estimate_normals()
    gn, pn = np.asarray(pcd_gt.normals), np.asarray(pcd.normals)
    p_pts, g_pts = np.asarray(pcd.points), np.asarray(pcd_gt.points)
    d1, i1 = cKDTree(g_pts).query(p_pts)
    nc1 = np.abs(np.sum(gn[i1] * pn, axis=-1))
    d2, i2 = cKDTree(p_pts).query(g_pts)
    nc2 = np.abs(np.sum(gn * pn[i2], axis=-1))
    data["pipe_gt"], data["pipe_pred"] = gt, pred
    data["pipe_values"] = np.array([d1.mean(), np.median(d1), d2.mean(), np.median(d2),
                                    nc1.mean(), np.median(nc1), nc2.mean(), np.median(nc2)])
    # --- OpenCV resizes (the ratios of the protocol's shapes, scaled down)
    for case, ((h, w), (W, H)) in enumerate([((27, 37), (46, 35)),  # 518x378 -> 640x480 like
                                             ((26, 86), (207, 62)),  # KITTI 518x154 -> 1242x375 like
                                             ((35, 86), (170, 72)),  # Sintel 518x210 -> 1024x436 like
                                             ((48, 64), (52, 39)),  # 640x480 -> 522x392 like
                                             ((13, 9), (5, 7))]):
        img = rng.uniform(0, 10, size=(h, w)).astype(np.float32)
        data[f"cv{case}_input"] = img
        data[f"cv{case}_cubic"] = cv2.resize(img, (W, H), interpolation=cv2.INTER_CUBIC)
        data[f"cv{case}_nearest"] = cv2.resize(img, (W, H), interpolation=cv2.INTER_NEAREST)
    # nearest index maps at the real 640x480 -> 522x392 size (uint16 depth, as the loaders use it)
    idx = (np.arange(480)[:, None] * 640 + np.arange(640)[None]).astype(np.float32)
    flat = cv2.resize(idx, (522, 392), interpolation=cv2.INTER_NEAREST).astype(np.int64)
    rows, cols = flat[:, 0] // 640, flat[0, :] % 640
    assert np.array_equal(flat, rows[:, None] * 640 + cols[None]), "cv2 nearest map is not separable"
    data["cv_nearest_rows"], data["cv_nearest_cols"] = rows, cols
    data["versions"] = np.array([o3d.__version__, cv2.__version__])
    OUT.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(OUT, **data)
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e3:.0f} kB)")


if __name__ == "__main__":
    main()
