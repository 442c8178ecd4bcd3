"""VGGT-family losses on one batch: confidence-weighted depth and point-map regression with a multi-scale
gradient term, and an L1 camera loss on the pose encoding.

For a prediction x with confidence c (> 1, the heads' 1 + exp) against ground truth y on the valid pixels:

    conf term   γ·‖x − y‖·c − α·log c                    (mean over valid pixels)
    reg term    ‖x − y‖                                   (mean over valid pixels; logged, also optimised)
    grad term   mean over 4 scales (stride 2^k) of Σ(γ·|∂(x − y)|·c − α·log c) / #valid
                (finite differences of the masked residual along x and y, clamped at 100)

Camera: |t − t̂|₁ (clamped at 100), |q − q̂|₁, ½·|fov − fov̂|₁, means over frames, after every refinement
iteration k of It, weighted decay^(It−1−k) as VGGT does (decay 0: the last iteration only). The FoV term reads the
pre-activation value (`fov_on_raw`): the head's ReLU (kept, for upstream parity) passes no gradient below zero,
and a FoV output pushed negative once stayed dead for the whole 2700-step run; on the raw value the loss equals
the activated one wherever the output is positive and pulls a negative one back. Weights (VGGT's training config): camera 5, depth 1, points 1,
γ = 1, α = 0.2. Ground truth is normalised in `data.py` (first camera frame, mean point distance 1).

The rotation term (`RotationLoss`): VGGT's is the L1 distance to the ground-truth quaternion written with w >= 0
(`signed`). q and −q are the same rotation, and the w >= 0 form jumps from q to −q where a camera turns through
180° from the first frame, so a path that passes that point has a target that jumps while the view does not.
`sign_invariant` takes per frame the nearer of q and −q: min(|q̂ − q|₁, |q̂ + q|₁) (docs/TRAINING.md, session 18).

Shape letters: `B` batch, `S` frames, `H`, `W` rows/cols, `N` = B·S.
"""
from __future__ import annotations

import dataclasses
import enum

import jax.numpy as jnp

from stac_jax.config import as_enum
from stac_jax.model.camera_head import activate_pose

F32 = jnp.float32
CLAMP = 100.0


class RotationLoss(str, enum.Enum):
    """The camera loss's quaternion term (module docstring)."""
    SIGNED = "signed"  # L1 to the w >= 0 quaternion (VGGT's)
    SIGN_INVARIANT = "sign_invariant"  # L1 to the nearer of q and −q


@dataclasses.dataclass(frozen=True)
class LossConfig:
    camera_weight: float = 5.0
    depth_weight: float = 1.0
    point_weight: float = 1.0
    gamma: float = 1.0  # weight of the confidence-scaled error
    alpha: float = 0.2  # weight of the −log c regulariser
    grad_scales: int = 4
    focal_weight: float = 0.5
    iteration_decay: float = 0.6  # camera loss weight decay^(It-1-k) of iteration k (0: last iteration only)
    fov_on_raw: bool = True  # FoV loss on the pre-activation value (gradient below the ReLU's zero)
    match_weight: float = 0.0  # weight of the correspondence loss (train/matching.py); 0: off
    match_layer: int = 0  # the aggregator layer whose global attention it supervises
    match_head: int = 0  # and the head
    match_moved_only: bool = False  # only patches whose match moved off their grid position count (matching.moved)
    match_radius: int = 0  # > 0: the match softmax over earlier keys within this many patches (matching.near)
    flow_weight: float = 0.0  # weight of the flow loss on a layer's output (train/matching.flow_loss); 0: off
    flow_layer: int = -1  # the aggregator layer whose output the flow loss reads; -1: match_layer
    contrast_weight: float = 0.0  # weight of the contrastive loss on that layer's input tokens (matching.contrast_loss)
    contrast_temperature: float = 0.1
    rotation_loss: RotationLoss = RotationLoss.SIGNED  # the quaternion term (RotationLoss)

    @property
    def uses_matches(self) -> bool:
        """Whether a correspondence term (match, flow or contrast) is on: the batches then need `matches`."""
        return self.match_weight > 0 or self.flow_weight > 0 or self.contrast_weight > 0

    @property
    def flow_at(self) -> int:
        """The aggregator layer the flow loss reads (`flow_layer`, or the match layer when that is -1)."""
        return self.match_layer if self.flow_layer == -1 else self.flow_layer

    def __post_init__(self):
        object.__setattr__(self, "rotation_loss", as_enum(RotationLoss, self.rotation_loss))
        for name in ("camera_weight", "depth_weight", "point_weight", "focal_weight", "match_weight", "flow_weight",
                     "contrast_weight"):
            value = getattr(self, name)
            if not (value >= 0.0 and value < float("inf")):
                raise ValueError(f"loss {name} must be a finite number >= 0, got {value}")
        if not 0.0 < self.contrast_temperature < float("inf"):
            raise ValueError(f"loss contrast_temperature must be a positive finite number, got {self.contrast_temperature}")
        if self.match_radius < 0:
            raise ValueError(f"loss match_radius must be >= 0, got {self.match_radius}")
        if self.flow_layer < -1:
            raise ValueError(f"loss flow_layer must be a layer index or -1 (the match layer), got {self.flow_layer}")


def _masked_mean(x, mask):
    return jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


def gradient_loss(diff, mask, conf, gamma: float, alpha: float):
    """diff [N, H, W, C] residual, mask [N, H, W], conf [N, H, W] -> scalar (one scale)."""
    m = mask[..., None].astype(F32)
    d = diff * m
    gx = jnp.minimum(jnp.abs(d[:, :, 1:] - d[:, :, :-1]), CLAMP) * (m[:, :, 1:] * m[:, :, :-1])
    gy = jnp.minimum(jnp.abs(d[:, 1:] - d[:, :-1]), CLAMP) * (m[:, 1:] * m[:, :-1])
    cx, cy = conf[:, :, 1:, None], conf[:, 1:, :, None]
    lx = gamma * gx * cx - alpha * jnp.log(cx)
    ly = gamma * gy * cy - alpha * jnp.log(cy)
    return (jnp.sum(lx) + jnp.sum(ly)) / jnp.maximum(jnp.sum(m) * diff.shape[-1], 1.0)


def safe_norm(x, axis: int = -1):
    """‖x‖ along `axis` with gradient 0 (not NaN) where x is exactly 0.

    `jnp.linalg.norm`'s gradient x/‖x‖ is 0/0 = NaN at a zero residual, which happens on real batches: a predicted
    depth that equals the float32 ground truth bit for bit at one pixel of ~10⁵ made the shipped run's 8 skipped
    updates (tests/test_train.py)."""
    sq = jnp.sum(jnp.square(x), axis=axis)
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def regression_loss(pred, gt, mask, conf, cfg: LossConfig) -> dict:
    """pred, gt [N, H, W, C]; mask, conf [N, H, W] -> {'conf', 'reg', 'grad'} scalars."""
    err = safe_norm(pred - gt, axis=-1)  # [N, H, W]
    conf_term = cfg.gamma * err * conf - cfg.alpha * jnp.log(conf)
    diff = pred - gt
    grad = 0.0
    for k in range(cfg.grad_scales):
        st = 2 ** k
        grad = grad + gradient_loss(diff[:, ::st, ::st], mask[:, ::st, ::st], conf[:, ::st, ::st], cfg.gamma,
                                    cfg.alpha)
    return {"conf": _masked_mean(conf_term, mask), "reg": _masked_mean(err, mask), "grad": grad / cfg.grad_scales}


def rotation_loss(quat, gt_quat, kind: RotationLoss):
    """quat, gt_quat [B, S, 4] -> the mean L1 distance per component, to gt_quat (`signed`) or, per frame, to the
    nearer of gt_quat and −gt_quat (`sign_invariant`)."""
    if kind is RotationLoss.SIGNED:
        return jnp.mean(jnp.abs(quat - gt_quat))
    to_q = jnp.sum(jnp.abs(quat - gt_quat), axis=-1)  # [B, S]
    to_minus_q = jnp.sum(jnp.abs(quat + gt_quat), axis=-1)
    return jnp.mean(jnp.minimum(to_q, to_minus_q)) / quat.shape[-1]


def camera_loss(pose_iters, gt_pose, cfg: LossConfig) -> dict:
    """pose_iters [It, B, S, 9] pre-activation pose after each iteration, gt_pose [B, S, 9] ->
    {'T', 'R', 'FL'} of the last iteration (activated, as the model outputs it) and 'camera' (the weighted sum)."""
    iterations = pose_iters.shape[0]
    total, last = 0.0, None
    for k in range(iterations):
        weight = 1.0 if k == iterations - 1 else cfg.iteration_decay ** (iterations - 1 - k)
        if weight == 0.0:
            continue
        act = activate_pose(pose_iters[k])
        fov = pose_iters[k][..., 7:] if cfg.fov_on_raw else act[..., 7:]
        lt = jnp.mean(jnp.minimum(jnp.abs(act[..., :3] - gt_pose[..., :3]), CLAMP))
        lr = rotation_loss(act[..., 3:7], gt_pose[..., 3:7], cfg.rotation_loss)
        lf = jnp.mean(jnp.abs(fov - gt_pose[..., 7:]))
        total = total + weight * (lt + lr + cfg.focal_weight * lf)
        last = (lt, lr, jnp.mean(jnp.abs(act[..., 7:] - gt_pose[..., 7:])))
    return {"T": last[0], "R": last[1], "FL": last[2], "camera": total}


def total_loss(out, batch, cfg: LossConfig, match=None) -> tuple[jnp.ndarray, dict]:
    """out: SequenceOut; batch: Batch arrays (jnp); match: (loss, hit rate) of `matching.match_loss`,
    `matching.flow_loss` and (loss, hit rate) of `matching.contrast_loss`, when `cfg.uses_matches`.
    -> (objective, named scalars)."""
    depth, points, valid = batch.depth, batch.world_points, batch.valid
    if batch.head_frames is not None:  # the heads ran on these K frames only
        depth, points, valid = (jnp.take(x, batch.head_frames, axis=1) for x in (depth, points, valid))
    b, k, h, w = depth.shape
    n = b * k
    mask = valid.reshape(n, h, w)
    dep = regression_loss(out.depth.reshape(n, h, w, 1), depth.reshape(n, h, w, 1), mask,
                          out.depth_conf.reshape(n, h, w), cfg)
    pts = regression_loss(out.world_points.reshape(n, h, w, 3), points.reshape(n, h, w, 3), mask,
                          out.world_points_conf.reshape(n, h, w), cfg)
    cam = camera_loss(out.pose_iters, batch.pose_enc, cfg)
    objective = (cfg.camera_weight * cam["camera"]
                 + cfg.depth_weight * (dep["conf"] + dep["reg"] + dep["grad"])
                 + cfg.point_weight * (pts["conf"] + pts["reg"] + pts["grad"]))
    extra = {}
    if cfg.uses_matches:
        objective = objective + cfg.match_weight * match[0] + cfg.flow_weight * match[2] + cfg.contrast_weight * match[3]
        extra = {"match_ce": match[0], "match_hit": match[1], "flow_mse": match[2], "contrast_ce": match[3],
                 "contrast_hit": match[4]}
    parts = {"objective": objective, **extra, **{f"depth_{k}": v for k, v in dep.items()},
             **{f"point_{k}": v for k, v in pts.items()}, **{f"camera_{k}": v for k, v in cam.items()},
             "max_conf": jnp.maximum(jnp.max(out.depth_conf), jnp.max(out.world_points_conf))}  # drift watch
    return objective, parts
