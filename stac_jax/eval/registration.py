"""Point-to-point ICP and PCA normals with Open3D's algorithms and defaults (eval-protocol §1.6).

Open3D is several hundred MB with its dependencies, so this numpy/scipy version is what the
metrics run; `tests/eval` checks it against numbers recorded from Open3D 0.20
(`registration_icp` + `TransformationEstimationPointToPoint()` and `estimate_normals()`).

- ICP (Open3D `RegistrationICP`): correspondences are each source point's nearest target point
  within `max_distance`; each iteration fits a rigid transform (Umeyama without scale) to them,
  and stops when both |Δfitness| and |Δinlier_rmse| fall below 1e-6, or after 30 iterations.
- Normals (Open3D `EstimateNormals(KDTreeSearchParamKNN(30))`): the eigenvector of the smallest
  eigenvalue of the 30-NN covariance (the point itself included), unit length, unoriented. A point
  with fewer than 3 neighbours gets (0, 0, 1).

Shape letters: `N` points, `K` neighbours.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

_CHUNK = 1 << 17  # points per batch in the neighbour / covariance computations


@dataclasses.dataclass(frozen=True)
class ICPConfig:
    """Open3D defaults as the upstream evaluation uses them (threshold 0.1 m, eval-protocol §1.6)."""

    max_distance: float = 0.1
    max_iterations: int = 30
    relative_fitness: float = 1e-6
    relative_rmse: float = 1e-6

    def __post_init__(self):
        if not self.max_distance > 0:
            raise ValueError(f"max_distance must be > 0, got {self.max_distance}")
        if self.max_iterations < 0:
            raise ValueError(f"max_iterations must be >= 0, got {self.max_iterations}")


@dataclasses.dataclass(frozen=True)
class ICPResult:
    transformation: np.ndarray  # [4, 4] source → target
    fitness: float  # inlier correspondences / source points
    inlier_rmse: float
    iterations: int  # transform updates applied


def _check_cloud(name: str, points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must be [N, 3], got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError(f"{name} contains non-finite points")
    return points


def rigid_fit(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rigid [4, 4] minimising Σ‖T·source − target‖² (Eigen::umeyama, no scale); identity if empty."""
    out = np.eye(4)
    if source.shape[0] == 0:
        return out
    mean_s, mean_t = source.mean(axis=0), target.mean(axis=0)
    cov = (target - mean_t).T @ (source - mean_s) / source.shape[0]  # [3, 3]
    u, _, vt = np.linalg.svd(cov)
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        s[2, 2] = -1.0
    rot = u @ s @ vt
    out[:3, :3] = rot
    out[:3, 3] = mean_t - rot @ mean_s
    return out


def _correspondences(tree: cKDTree, points: np.ndarray, max_distance: float):
    dist, idx = tree.query(points, k=1, distance_upper_bound=max_distance, workers=-1)
    ok = np.isfinite(dist) & (dist < max_distance)
    src = np.nonzero(ok)[0]
    n = src.size
    if n == 0:
        return src, idx[ok], 0.0, 0.0
    fitness = n / points.shape[0]
    rmse = float(np.sqrt(np.sum(dist[ok] ** 2) / n))
    return src, idx[ok], fitness, rmse


def icp_point_to_point(source: np.ndarray, target: np.ndarray, config: ICPConfig = ICPConfig(),
                       init: np.ndarray | None = None) -> ICPResult:
    """Open3D `registration_icp(source, target, max_distance, init, PointToPoint())`, in numpy."""
    source = _check_cloud("source", source)
    target = _check_cloud("target", target)
    if target.shape[0] == 0:
        raise ValueError("ICP target cloud is empty")
    transform = np.eye(4) if init is None else np.asarray(init, dtype=np.float64).copy()
    if transform.shape != (4, 4):
        raise ValueError(f"init must be [4, 4], got {transform.shape}")
    tree = cKDTree(target)
    moved = source @ transform[:3, :3].T + transform[:3, 3]
    src, tgt, fitness, rmse = _correspondences(tree, moved, config.max_distance)
    iterations = 0
    for _ in range(config.max_iterations):
        update = rigid_fit(moved[src], target[tgt])
        transform = update @ transform
        moved = moved @ update[:3, :3].T + update[:3, 3]
        iterations += 1
        prev_fitness, prev_rmse = fitness, rmse
        src, tgt, fitness, rmse = _correspondences(tree, moved, config.max_distance)
        if (abs(prev_fitness - fitness) < config.relative_fitness
                and abs(prev_rmse - rmse) < config.relative_rmse):
            break
    return ICPResult(transformation=transform, fitness=fitness, inlier_rmse=rmse,
                     iterations=iterations)


def estimate_normals(points: np.ndarray, knn: int = 30) -> np.ndarray:
    """PCA normals [N, 3] from each point's `knn` nearest neighbours (itself included)."""
    points = _check_cloud("points", points)
    n = points.shape[0]
    normals = np.tile(np.array([0.0, 0.0, 1.0]), (n, 1))
    k = min(knn, n)
    if k < 3:
        return normals
    tree = cKDTree(points)
    for start in range(0, n, _CHUNK):
        chunk = points[start:start + _CHUNK]
        _, idx = tree.query(chunk, k=k, workers=-1)  # [N, K]
        nbrs = points[idx]  # [N, K, 3]
        centred = nbrs - nbrs.mean(axis=1, keepdims=True)
        cov = np.matmul(centred.transpose(0, 2, 1), centred) / k  # [N, 3, 3]
        _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
        normals[start:start + _CHUNK] = vecs[:, :, 0]
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)
