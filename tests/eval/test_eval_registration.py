"""ICP and normals (eval-protocol §1.6): equal to Open3D 0.20's recorded outputs, equal to a
brute-force reference ICP, recover a known small rigid motion, and give plane/sphere normals."""
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stac_jax.eval.registration import ICPConfig, estimate_normals, icp_point_to_point, rigid_fit

FIXTURE = np.load(Path(__file__).parent / "fixtures" / "open3d_cv2_reference.npz")


def reference_icp(source, target, max_dist=0.1, iters=30, tol=1e-6):
    """Open3D's RegistrationICP loop with brute-force nearest neighbours and Kabsch."""
    def corr(pts):
        d2 = ((pts[:, None, :] - target[None, :, :]) ** 2).sum(-1)
        j = d2.argmin(1)
        d = np.sqrt(d2[np.arange(len(pts)), j])
        ok = d < max_dist
        fit = ok.sum() / len(pts)
        rmse = np.sqrt((d[ok] ** 2).sum() / ok.sum()) if ok.any() else 0.0
        return np.nonzero(ok)[0], j[ok], fit, rmse

    def kabsch(a, b):
        ca, cb = a.mean(0), b.mean(0)
        h = (a - ca).T @ (b - cb)
        u, _, vt = np.linalg.svd(h)
        d = np.sign(np.linalg.det(vt.T @ u.T))
        r = vt.T @ np.diag([1, 1, d]) @ u.T
        t = np.eye(4)
        t[:3, :3], t[:3, 3] = r, cb - r @ ca
        return t

    total = np.eye(4)
    pts = source.copy()
    i, j, fit, rmse = corr(pts)
    for _ in range(iters):
        upd = kabsch(pts[i], target[j])
        total = upd @ total
        pts = pts @ upd[:3, :3].T + upd[:3, 3]
        prev = (fit, rmse)
        i, j, fit, rmse = corr(pts)
        if abs(prev[0] - fit) < tol and abs(prev[1] - rmse) < tol:
            break
    return total, fit, rmse


@pytest.mark.parametrize("case", range(3))
def test_icp_equals_open3d(case):
    res = icp_point_to_point(FIXTURE[f"icp{case}_source"], FIXTURE[f"icp{case}_target"])
    np.testing.assert_allclose(res.transformation, FIXTURE[f"icp{case}_transformation"], atol=1e-9)
    assert res.fitness == pytest.approx(float(FIXTURE[f"icp{case}_fitness"]), abs=1e-12)
    assert res.inlier_rmse == pytest.approx(float(FIXTURE[f"icp{case}_rmse"]), abs=1e-9)


def test_icp_equals_bruteforce_reference_and_recovers_known_motion():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, size=(400, 2))
    target = np.column_stack([xy, 0.2 * np.sin(2 * xy[:, 0]) + 0.1 * xy[:, 1] ** 2])
    rot = Rotation.from_rotvec([0.02, -0.03, 0.04])
    motion = np.eye(4)
    motion[:3, :3], motion[:3, 3] = rot.as_matrix(), [0.02, -0.01, 0.015]
    source = (target - motion[:3, 3]) @ motion[:3, :3]  # inverse motion: ICP must find `motion`
    res = icp_point_to_point(source, target)
    ref_t, ref_fit, ref_rmse = reference_icp(source, target)
    np.testing.assert_allclose(res.transformation, ref_t, atol=1e-9)
    assert res.fitness == pytest.approx(ref_fit)
    assert res.inlier_rmse == pytest.approx(ref_rmse, abs=1e-9)
    np.testing.assert_allclose(res.transformation, motion, atol=2e-3)
    assert res.inlier_rmse < 1e-3


def test_icp_limits_and_errors():
    rng = np.random.default_rng(1)
    target = rng.uniform(size=(100, 3))
    source = target + [5.0, 0, 0]  # farther than the threshold: no correspondences
    res = icp_point_to_point(source, target)
    np.testing.assert_allclose(res.transformation, np.eye(4))
    assert res.fitness == 0.0 and res.inlier_rmse == 0.0
    res0 = icp_point_to_point(target + 0.01, target, ICPConfig(max_iterations=0))
    np.testing.assert_allclose(res0.transformation, np.eye(4))
    assert res0.iterations == 0
    with pytest.raises(ValueError, match="max_distance"):
        ICPConfig(max_distance=0.0)
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        icp_point_to_point(np.zeros((5, 2)), target)
    with pytest.raises(ValueError, match="non-finite"):
        icp_point_to_point(np.full((5, 3), np.nan), target)


def test_rigid_fit_exact_and_empty():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(30, 3))
    rot = Rotation.from_rotvec([1.0, 0.2, -0.4]).as_matrix()
    t = rigid_fit(a, a @ rot.T + [1, 2, 3])
    np.testing.assert_allclose(t[:3, :3], rot, atol=1e-12)
    np.testing.assert_allclose(t[:3, 3], [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(rigid_fit(a[:0], a[:0]), np.eye(4))


@pytest.mark.parametrize("name", ["sphere", "surface", "small"])
def test_normals_equal_open3d_up_to_sign(name):
    ours = estimate_normals(FIXTURE[f"normals_{name}_points"])
    ref = FIXTURE[f"normals_{name}"]
    np.testing.assert_allclose(np.linalg.norm(ours, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(ours * ref, axis=1)), 1.0, atol=1e-9)


def test_normals_of_plane_and_sphere():
    rng = np.random.default_rng(3)
    plane = np.column_stack([rng.uniform(-1, 1, (500, 2)), np.full(500, 0.3)])
    n = estimate_normals(plane)
    np.testing.assert_allclose(np.abs(n[:, 2]), 1.0, atol=1e-9)
    sphere = rng.normal(size=(3000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    n = estimate_normals(sphere)
    cos = np.abs(np.sum(n * sphere, axis=1))
    assert cos.min() > 0.99  # radial, unoriented
    # fewer than 3 points: Open3D's fallback (0, 0, 1)
    np.testing.assert_allclose(estimate_normals(np.array([[0.0, 0, 0], [1, 1, 1]])),
                               [[0, 0, 1], [0, 0, 1]])
