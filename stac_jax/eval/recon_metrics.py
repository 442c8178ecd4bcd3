"""3D-reconstruction metrics: Accuracy, Completion, Normal Consistency (eval-protocol §1.4–1.7).

Pipeline of one sequence, exactly as the upstream `mv_recon` evaluation runs it:
1. GT into the first GT camera frame, `gt_i = inv(c2w_0) · pts3d_i` (§1.4 step 1).
2. Median z-shift of each cloud over the GT-valid pixels of all full views (§1.4 step 2).
3. Median-norm scale, pred ×= gt_scale / clip(pr_scale, 1e-3, 1e3) (§1.4 step 3).
4. Keep each view's central window (224×224) and its GT-valid pixels (§1.5).
5. Point-to-point ICP of pred onto GT (threshold 0.1, ≤30 iterations) (§1.6).
6. 30-NN PCA normals of each cloud (pred after ICP), cKDTree nearest neighbours (§1.7).
The step of §1.4.4 (adding `mz_gt` back and mapping both clouds to world) is a common rigid
transform and changes no metric, so it is skipped.

Shape letters: `S` views, `H`, `W` rows/cols, `N` points.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from stac_jax.eval.geometry import invert_se3, lower_nanmedian, transform_points
from stac_jax.eval.registration import ICPConfig, estimate_normals, icp_point_to_point


@dataclasses.dataclass(frozen=True)
class ReconEvalConfig:
    """Knobs of the recon evaluation; the defaults are the protocol's (§1.5–1.6)."""

    window: int = 224  # central window side; the paper's views are 518×392
    icp: ICPConfig | None = ICPConfig()  # None: skip ICP (for diagnostics and tests)
    normals_knn: int = 30

    def __post_init__(self):
        if self.window <= 0:
            raise ValueError(f"window must be > 0, got {self.window}")


@dataclasses.dataclass(frozen=True)
class ReconMetrics:
    """Per-sequence values (metres; NC is |cos|). Names follow the upstream log line (§1.7)."""

    acc: float
    acc_med: float
    comp: float
    comp_med: float
    nc1: float
    nc1_med: float
    nc2: float
    nc2_med: float
    num_points: int

    @property
    def nc(self) -> float:
        return (self.nc1 + self.nc2) / 2

    @property
    def nc_med(self) -> float:
        return (self.nc1_med + self.nc2_med) / 2

    def as_dict(self) -> dict[str, float]:
        out = dataclasses.asdict(self)
        out["nc"], out["nc_med"] = self.nc, self.nc_med
        return out


@dataclasses.dataclass(frozen=True)
class Prealignment:
    """The shift/scale of §1.4: `pred' = factor · (pred − [0,0,shift_pred])`, gt' = gt − [0,0,shift_gt]."""

    shift_gt: float
    shift_pred: float
    scale_gt: float
    scale_pred: float  # clipped to [1e-3, 1e3]

    @property
    def factor(self) -> float:
        return self.scale_gt / self.scale_pred


def central_window_mask(height: int, width: int, window: int = 224) -> np.ndarray:
    """[H, W] bool, True in rows cy−w/2:cy+w/2, cols cx−w/2:cx+w/2 with cx=W//2, cy=H//2 (§1.5)."""
    if window > height or window > width:
        raise ValueError(f"window {window} does not fit in a {height}x{width} view")
    cx, cy, half = width // 2, height // 2, window // 2
    mask = np.zeros((height, width), dtype=bool)
    mask[cy - half:cy + half, cx - half:cx + half] = True
    return mask


def _joint_scale(points: np.ndarray) -> float:
    """nanmedian of ‖p − per-axis nanmedian(p)‖ over [N, 3] points (§1.4 step 3)."""
    centre = np.array([lower_nanmedian(points[:, i]) for i in range(3)])
    return lower_nanmedian(np.linalg.norm(points - centre, axis=1))


def prealign(gt_points: np.ndarray, pred_points: np.ndarray, valid: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, Prealignment]:
    """Shift + scale of §1.4 on full views: gt/pred [..., 3] (GT in the camera-0 frame), valid [...]."""
    gv, pv = gt_points[valid], pred_points[valid]  # [N, 3]
    shift_gt = lower_nanmedian(gv[:, 2])
    shift_pred = lower_nanmedian(pv[:, 2])
    gv = gv - [0.0, 0.0, shift_gt]
    pv = pv - [0.0, 0.0, shift_pred]
    scale_gt = _joint_scale(gv)
    scale_pred = float(np.clip(_joint_scale(pv), 1e-3, 1e3))
    info = Prealignment(shift_gt, shift_pred, scale_gt, scale_pred)
    gt_out = gt_points - [0.0, 0.0, shift_gt]
    pred_out = (pred_points - [0.0, 0.0, shift_pred]) * info.factor
    return gt_out, pred_out, info


def accuracy_completion(gt: np.ndarray, pred: np.ndarray, gt_normals: np.ndarray,
                        pred_normals: np.ndarray) -> dict[str, float]:
    """The `accuracy` / `completion` functions of §1.7 on [N, 3] clouds and their normals."""
    dist, idx = cKDTree(gt).query(pred, k=1, workers=-1)
    nc1 = np.abs(np.sum(gt_normals[idx] * pred_normals, axis=-1))
    acc = (float(np.mean(dist)), float(np.median(dist)), float(np.mean(nc1)), float(np.median(nc1)))
    dist, idx = cKDTree(pred).query(gt, k=1, workers=-1)
    nc2 = np.abs(np.sum(gt_normals * pred_normals[idx], axis=-1))
    comp = (float(np.mean(dist)), float(np.median(dist)), float(np.mean(nc2)), float(np.median(nc2)))
    return dict(acc=acc[0], acc_med=acc[1], nc1=acc[2], nc1_med=acc[3],
                comp=comp[0], comp_med=comp[1], nc2=comp[2], nc2_med=comp[3])


def cloud_metrics(gt: np.ndarray, pred: np.ndarray, config: ReconEvalConfig = ReconEvalConfig()
                  ) -> ReconMetrics:
    """ICP (optional) + normals + Acc/Comp/NC of two [N, 3] clouds (§1.6–1.7)."""
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    if gt.ndim != 2 or gt.shape[1] != 3 or pred.ndim != 2 or pred.shape[1] != 3:
        raise ValueError(f"clouds must be [N, 3], got {gt.shape} and {pred.shape}")
    if gt.shape[0] == 0 or pred.shape[0] == 0:
        raise ValueError("cannot evaluate an empty point cloud")
    if not (np.all(np.isfinite(gt)) and np.all(np.isfinite(pred))):
        raise ValueError("point clouds contain non-finite values")
    if config.icp is not None:
        reg = icp_point_to_point(pred, gt, config.icp)
        pred = transform_points(reg.transformation, pred)
    pred_n = estimate_normals(pred, config.normals_knn)
    gt_n = estimate_normals(gt, config.normals_knn)
    values = accuracy_completion(gt, pred, gt_n, pred_n)
    return ReconMetrics(num_points=int(pred.shape[0]), **values)


def recon_metrics(gt_world_points: np.ndarray, gt_valid: np.ndarray, gt_c2w0: np.ndarray,
                  pred_points: np.ndarray, config: ReconEvalConfig = ReconEvalConfig()
                  ) -> ReconMetrics:
    """Metrics of one sequence.

    gt_world_points [S, H, W, 3]: GT points in the dataset's world frame (§1.2 step 7).
    gt_valid        [S, H, W]    : GT validity mask (depth > 0 and finite points).
    gt_c2w0         [4, 4]       : c2w of the first GT view.
    pred_points     [S, H, W, 3]: predicted points in the model's world (= first camera) frame.
    Only the GT-valid pixels are used (float64 from there on), so float32 inputs are fine.
    """
    gt_world_points = np.asarray(gt_world_points)
    pred_points = np.asarray(pred_points)
    gt_valid = np.asarray(gt_valid, dtype=bool)
    if gt_world_points.ndim != 4 or gt_world_points.shape[-1] != 3:
        raise ValueError(f"gt_world_points must be [S, H, W, 3], got {gt_world_points.shape}")
    if pred_points.shape != gt_world_points.shape:
        raise ValueError(f"pred_points {pred_points.shape} != gt points {gt_world_points.shape}")
    if gt_valid.shape != gt_world_points.shape[:3]:
        raise ValueError(f"gt_valid {gt_valid.shape} != {gt_world_points.shape[:3]}")
    if not gt_valid.any():
        raise ValueError("no valid GT pixel in the sequence")
    _, height, width = gt_valid.shape
    window = np.broadcast_to(central_window_mask(height, width, config.window), gt_valid.shape)
    in_window = window[gt_valid]  # [N] over the valid pixels
    gt_cam0 = transform_points(invert_se3(gt_c2w0), gt_world_points[gt_valid])  # [N, 3]
    pred = np.asarray(pred_points[gt_valid], dtype=np.float64)
    pred = np.where(np.isfinite(pred), pred, np.nan)
    all_valid = np.ones(len(pred), dtype=bool)
    gt_al, pred_al, _ = prealign(gt_cam0, pred, all_valid)
    pred_cloud = pred_al[in_window]
    if not np.all(np.isfinite(pred_cloud)):
        raise ValueError("predicted points are non-finite inside the evaluated window")
    return cloud_metrics(gt_al[in_window], pred_cloud, config)


def aggregate_recon(per_sequence: list[ReconMetrics]) -> dict[str, float]:
    """Dataset value: unweighted mean over sequences of each metric (eval-protocol §1.7)."""
    if not per_sequence:
        raise ValueError("aggregate_recon needs at least one sequence")
    dicts = [m.as_dict() for m in per_sequence]
    return {k: float(np.mean([d[k] for d in dicts])) for k in dicts[0] if k != "num_points"}
