"""Training batches: synthetic sequences with VGGT-normalised ground truth, in a deterministic order.

Normalisation (as VGGT's training does): the scene is expressed in the first camera's frame (its extrinsic
becomes identity) and divided by the mean distance of the valid world points to that camera, so the average
point sits at distance 1. Depths and camera translations are divided by the same scale. The released models
were trained on this normalisation, which is what STAC's voxel size 0.05 is measured in.

The batch of step i is a pure function of (base seed, i): a killed run that resumes at step i sees the same
data as an uninterrupted one.

Shape letters: `B` batch, `S` frames, `H`, `W` rows/cols.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from stac_jax.eval.synthetic.training import HELD_OUT_START, Split, TrainSequence, make_sequence, split_seed
from stac_jax.io import rotation_to_quaternion


class Batch(NamedTuple):
    images: np.ndarray  # [B, S, H, W, 3] float32 in [0, 1]
    depth: np.ndarray  # [B, S, H, W] normalised z-depth
    world_points: np.ndarray  # [B, S, H, W, 3] in the first camera's frame, normalised
    valid: np.ndarray  # [B, S, H, W] bool
    pose_enc: np.ndarray  # [B, S, 9] absT_quaR_FoV of the normalised cameras
    scale: np.ndarray  # [B] metres per normalised unit


@dataclasses.dataclass(frozen=True)
class DataConfig:
    batch: int = 1
    frames: int = 8
    height: int = 112
    width: int = 112
    seed: int = 0  # base of the deterministic sequence order

    def __post_init__(self):
        for name in ("batch", "frames", "height", "width"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.height % 14 or self.width % 14:
            raise ValueError(f"height and width must be multiples of the patch size 14, got {self.height}x{self.width}")


def extri_intri_to_pose_encoding(extrinsic: np.ndarray, intrinsic: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """[S, 3, 4] w2c, [S, 3, 3] K -> [S, 9] (t, quaternion XYZW with w >= 0, FoV_h, FoV_w): the model's encoding."""
    h, w = hw
    quats = np.stack([rotation_to_quaternion(e[:3, :3]) for e in extrinsic])
    fov_h = 2.0 * np.arctan((h / 2.0) / intrinsic[:, 1, 1])
    fov_w = 2.0 * np.arctan((w / 2.0) / intrinsic[:, 0, 0])
    return np.concatenate([extrinsic[:, :3, 3], quats, fov_h[:, None], fov_w[:, None]], axis=-1).astype(np.float32)


def normalise(seq: TrainSequence):
    """-> (depth, world points, extrinsics [S, 3, 4], scale): first camera = identity, mean point distance 1."""
    r0, t0 = seq.extrinsic[0, :, :3].astype(np.float64), seq.extrinsic[0, :, 3].astype(np.float64)
    pts = seq.world_points.astype(np.float64) @ r0.T + t0  # world -> first camera
    dist = np.linalg.norm(pts, axis=-1)
    scale = float(dist[seq.valid].mean())
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"sequence {seq.seed}: no valid points to normalise")
    c2w0 = np.eye(4)
    c2w0[:3, :3], c2w0[:3, 3] = r0.T, -r0.T @ t0
    w2c = np.concatenate([seq.extrinsic.astype(np.float64), np.tile([[[0, 0, 0, 1.0]]], (len(pts), 1, 1))], axis=1)
    rel = (w2c @ c2w0)[:, :3, :4]  # w2c_i composed with c2w_0: world' = first camera
    rel[:, :, 3] /= scale
    return (seq.depth / scale).astype(np.float32), (pts / scale).astype(np.float32), rel.astype(np.float32), scale


def sequence_seed(cfg: DataConfig, step: int, slot: int, split: Split = Split.TRAIN) -> int:
    """The seed of batch element `slot` at `step`: a fixed permutation-free walk through the split."""
    index = (cfg.seed + step * cfg.batch + slot) % HELD_OUT_START
    return split_seed(split, index)


def make_batch(cfg: DataConfig, step: int, split: Split = Split.TRAIN) -> Batch:
    """The batch of training step `step` (deterministic)."""
    parts = []
    for slot in range(cfg.batch):
        seq = make_sequence(sequence_seed(cfg, step, slot, split), cfg.frames, cfg.height, cfg.width)
        depth, pts, extr, scale = normalise(seq)
        pose = extri_intri_to_pose_encoding(extr, seq.intrinsic, (cfg.height, cfg.width))
        parts.append((seq.images, depth, pts, seq.valid, pose, np.float32(scale)))
    return Batch(*(np.stack(x) for x in zip(*parts)))
