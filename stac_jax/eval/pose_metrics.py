"""Camera-pose metrics: ATE, RPE-trans, RPE-rot after Sim(3) Umeyama alignment (eval-protocol §2).

The numpy path below is the primary implementation; `PoseBackend.EVO` runs the very calls the
upstream evaluation makes (`evo.main_ape.ape` / `evo.main_rpe.rpe`, eval-protocol §2.3) for a
cross-check. Both take GT and predicted camera-to-world poses [S, 4, 4] of the same frames.

Shape letters: `S` frames.
"""
from __future__ import annotations

import dataclasses
import enum

import numpy as np
from scipy.spatial.transform import Rotation

from stac_jax.eval.geometry import as_homogeneous, c2w_to_tum


class PoseBackend(enum.Enum):
    NUMPY = "numpy"
    EVO = "evo"


@dataclasses.dataclass(frozen=True)
class PoseMetrics:
    """Per-sequence pose errors (eval-protocol §2.3): ATE and RPE-trans in GT units, RPE-rot in degrees."""

    ate: float
    rpe_trans: float
    rpe_rot: float

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class Sim3:
    """`y ≈ scale · rotation @ x + translation`."""

    rotation: np.ndarray  # [3, 3]
    translation: np.ndarray  # [3]
    scale: float


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool = True) -> Sim3:
    """Least-squares Sim(3) mapping points x [N, 3] onto y [N, 3] (eval-protocol §2.3, evo's form).

    σx² = mean‖x−μx‖², Σ = (1/n)(y−μy)(x−μx)ᵀ, U D Vᵀ = svd(Σ), S = diag(1,1,−1) if
    det(U)det(V) < 0, R = U S Vᵀ, c = tr(D S)/σx², t = μy − c R μx.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"umeyama needs two [N, 3] arrays of equal shape, got {x.shape}, {y.shape}")
    n = x.shape[0]
    mean_x, mean_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mean_x, y - mean_y
    sigma_x = np.sum(xc**2) / n
    cov = yc.T @ xc / n  # [3, 3]
    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        raise ValueError("umeyama: degenerate point set (rank < 2), alignment is not possible")
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        s[2, 2] = -1.0
    rot = u @ s @ vt
    scale = float(np.trace(np.diag(d) @ s) / sigma_x) if with_scale else 1.0
    trans = mean_y - scale * rot @ mean_x
    return Sim3(rot, trans, scale)


def apply_sim3(sim3: Sim3, c2w: np.ndarray) -> np.ndarray:
    """Align poses [S, 4, 4] as evo does: scale the positions, then left-multiply [R|t]."""
    out = as_homogeneous(c2w)
    out[:, :3, 3] *= sim3.scale
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = sim3.rotation, sim3.translation
    return transform[None] @ out


def _check_pair(gt_c2w: np.ndarray, pred_c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt = as_homogeneous(gt_c2w)
    pred = as_homogeneous(pred_c2w)
    if gt.ndim != 3 or pred.ndim != 3:
        raise ValueError(f"poses must be [S, 4, 4], got {gt.shape} and {pred.shape}")
    if gt.shape[0] != pred.shape[0]:
        raise ValueError(f"GT has {gt.shape[0]} poses but the prediction has {pred.shape[0]}")
    if gt.shape[0] < 3:
        raise ValueError(f"pose metrics need at least 3 poses, got {gt.shape[0]}")
    for name, arr in (("GT", gt), ("predicted", pred)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} poses contain non-finite values")
    return gt, pred


def _orthonormalise(c2w: np.ndarray) -> np.ndarray:
    """Round-trip rotations through quaternions, as the TUM-row conversion upstream does (§2.2)."""
    out = c2w.copy()
    out[:, :3, :3] = Rotation.from_matrix(c2w[:, :3, :3]).as_matrix()
    return out


def _relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a⁻¹ b for batches of [.., 4, 4] similarity-free poses."""
    return np.linalg.inv(a) @ b


def pose_metrics_numpy(gt_c2w: np.ndarray, pred_c2w: np.ndarray, delta: int = 1) -> PoseMetrics:
    """ATE / RPE (eval-protocol §2.3) in plain numpy; equals `PoseBackend.EVO` to ~1e-9."""
    gt, pred = _check_pair(gt_c2w, pred_c2w)
    gt, pred = _orthonormalise(gt), _orthonormalise(pred)
    sim3 = umeyama(pred[:, :3, 3], gt[:, :3, 3], with_scale=True)
    aligned = apply_sim3(sim3, pred)
    ate = float(np.sqrt(np.mean(np.sum((aligned[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))))
    # RPE pairs (i, i+delta): E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j).
    q_rel = _relative(gt[:-delta], gt[delta:])
    p_rel = _relative(aligned[:-delta], aligned[delta:])
    err = _relative(q_rel, p_rel)  # [S - delta, 4, 4]
    trans = np.linalg.norm(err[:, :3, 3], axis=1)
    rot = np.rad2deg(np.linalg.norm(Rotation.from_matrix(err[:, :3, :3]).as_rotvec(), axis=1))
    return PoseMetrics(ate=ate, rpe_trans=float(np.sqrt(np.mean(trans**2))),
                       rpe_rot=float(np.sqrt(np.mean(rot**2))))


def pose_metrics_evo(gt_c2w: np.ndarray, pred_c2w: np.ndarray, delta: int = 1) -> PoseMetrics:
    """The upstream evo calls (eval-protocol §2.2–2.3), with timestamps `arange(S)` on both sides."""
    try:
        from evo.core import sync
        from evo.core.metrics import PoseRelation, Unit
        from evo.core.trajectory import PoseTrajectory3D
        import evo.main_ape as main_ape
        import evo.main_rpe as main_rpe
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("PoseBackend.EVO needs the `evo` package (pip install evo)") from exc
    gt, pred = _check_pair(gt_c2w, pred_c2w)
    stamps = np.arange(gt.shape[0], dtype=np.float64)

    def traj(c2w):
        rows = c2w_to_tum(c2w)  # xyz + xyzw
        wxyz = rows[:, [6, 3, 4, 5]]
        return PoseTrajectory3D(positions_xyz=rows[:, :3], orientations_quat_wxyz=wxyz,
                                timestamps=stamps.copy())

    ref, est = sync.associate_trajectories(traj(gt), traj(pred))
    ate = main_ape.ape(ref, est, pose_relation=PoseRelation.translation_part,
                       align=True, correct_scale=True).stats["rmse"]
    common = dict(align=True, correct_scale=True, delta=delta, delta_unit=Unit.frames,
                  rel_delta_tol=0.01, all_pairs=True)
    rot = main_rpe.rpe(ref, est, pose_relation=PoseRelation.rotation_angle_deg, **common).stats["rmse"]
    trans = main_rpe.rpe(ref, est, pose_relation=PoseRelation.translation_part, **common).stats["rmse"]
    return PoseMetrics(ate=float(ate), rpe_trans=float(trans), rpe_rot=float(rot))


def pose_metrics(gt_c2w: np.ndarray, pred_c2w: np.ndarray, *, delta: int = 1,
                 backend: PoseBackend = PoseBackend.NUMPY) -> PoseMetrics:
    """ATE / RPE-trans / RPE-rot of one sequence (eval-protocol §2.3, `pose_eval_stride=1`)."""
    if not isinstance(backend, PoseBackend):
        raise TypeError(f"backend must be a PoseBackend, got {backend!r}")
    if not isinstance(delta, int) or delta < 1:
        raise ValueError(f"delta must be a positive int, got {delta!r}")
    if backend is PoseBackend.EVO:
        return pose_metrics_evo(gt_c2w, pred_c2w, delta)
    return pose_metrics_numpy(gt_c2w, pred_c2w, delta)
