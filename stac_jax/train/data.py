"""Training batches: synthetic sequences with VGGT-normalised ground truth, in a deterministic order.

Normalisation: the scene is expressed in the first camera's frame (its extrinsic becomes identity) and divided
by the mean distance of valid points to that camera; depths and camera translations by the same scale.
VGGT's training takes the mean over every frame's points (`scale_from="all"`), which a frame-causal model cannot
know when it predicts frame i < S − 1: on these rooms that unit differs from the first frame's by 12% on average
(|log ratio|, 0.69–1.10×), an error the targets of every frame carry and no causal model can remove. The
default (`scale_from="first"`) takes the mean over the first frame's valid points only, which the model sees
before it predicts anything, so the targets of frames [0, k) depend on frames [0, k) only (tested). The unit is
still "mean point distance ≈ 1", what STAC's voxel size 0.05 is measured in.

The batch of step i is a pure function of (data seed, i): a killed run that resumes at step i sees the same
data as an uninterrupted one. Each data seed walks its own block of `SEQUENCES_PER_SEED` training sequences, so
the pieces of a chain given different seeds train on different rooms (until session 22 the seed only shifted the
start of one walk: seeds 0–8 saw the same few thousand rooms; seed 0 is unchanged; `DataWalk.SHIFTED` is that
walk, for the runs made with it).

Shape letters: `B` batch, `S` frames, `H`, `W` rows/cols.
"""
from __future__ import annotations

import dataclasses
import enum
from typing import NamedTuple

import numpy as np

from stac_jax.config import as_enum
from stac_jax.eval.synthetic.scene import TexturePattern
from stac_jax.eval.synthetic.training import HELD_OUT_START, Split, TrainSequence, make_sequence, split_seed
from stac_jax.io import rotation_to_quaternion
from stac_jax.train.matching import flow_targets, match_targets

PATCH = 14  # the models' patch size (ModelConfig.patch_size); the match targets are per patch


class Batch(NamedTuple):
    images: np.ndarray  # [B, S, H, W, 3] float32 in [0, 1]
    depth: np.ndarray  # [B, S, H, W] normalised z-depth
    world_points: np.ndarray  # [B, S, H, W, 3] in the first camera's frame, normalised
    valid: np.ndarray  # [B, S, H, W] bool
    pose_enc: np.ndarray  # [B, S, 9] absT_quaR_FoV of the normalised cameras
    scale: np.ndarray  # [B] metres per normalised unit
    head_frames: np.ndarray | None = None  # [K] int32, sorted: the frames the depth/point heads are trained on
    # (None: all S). The trunk and the camera head always see and are trained on every frame.
    matches: np.ndarray | None = None  # [B, S·M, S·M] bool patch correspondences (train/matching.py), when asked
    flow: np.ndarray | None = None  # [B, S·M, 2] each patch's flow to the previous frame, in patches (with matches)
    flow_valid: np.ndarray | None = None  # [B, S·M] bool: the patch has a match in the previous frame


SCALE_FROM = ("first", "all")


class DataWalk(enum.Enum):
    """How the data seed picks the training rooms: BLOCKS (since session 22) walks the seed's own block;
    SHIFTED (the runs before it, kept so they resume and rerun exactly) starts one shared walk `seed` rooms on."""
    BLOCKS = "blocks"
    SHIFTED = "shifted"


SEQUENCES_PER_SEED = 50_000  # data seed s walks sequences [s·50,000, (s + 1)·50,000) of the split, then wraps
DATA_SEEDS = HELD_OUT_START // SEQUENCES_PER_SEED  # 20 seeds, disjoint blocks that fill the training split


@dataclasses.dataclass(frozen=True)
class DataConfig:
    batch: int = 1
    frames: int = 8
    height: int = 112
    width: int = 112
    seed: int = 0  # the data seed: which block of the training split is walked (0 ≤ seed < DATA_SEEDS)
    scale_from: str = "first"  # normalisation unit: mean point distance of the "first" frame or of "all" frames
    max_step_deg: float = 60.0  # camera steps per frame are 3–max degrees (synthetic.training.random_loop)
    head_frames: int = 0  # K > 0: supervise the DPT heads on K of the S frames (new ones each step); 0: all
    matches: bool = False  # also give each batch its patch correspondences (the match loss's targets)
    texture: TexturePattern = TexturePattern.PERIODIC  # the rooms' surface pattern (synthetic.scene)
    walk: DataWalk = DataWalk.BLOCKS  # how `seed` picks the rooms (a run config without it is SHIFTED)

    def __post_init__(self):
        object.__setattr__(self, "texture", as_enum(TexturePattern, self.texture))
        if self.scale_from not in SCALE_FROM:
            raise ValueError(f"scale_from must be one of {SCALE_FROM}, got {self.scale_from!r}")
        object.__setattr__(self, "walk", as_enum(DataWalk, self.walk))
        if self.walk is DataWalk.SHIFTED and int(self.seed) < 0:
            raise ValueError(f"data seed must be >= 0, got {self.seed}")
        if self.walk is DataWalk.BLOCKS and not 0 <= int(self.seed) < DATA_SEEDS:
            raise ValueError(f"data seed must be in [0, {DATA_SEEDS}) (each walks its own block of "
                             f"{SEQUENCES_PER_SEED} training sequences), got {self.seed}")
        for name in ("batch", "frames", "height", "width"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.head_frames <= self.frames:
            raise ValueError(f"head_frames must be in [0, frames={self.frames}] (0: every frame), "
                             f"got {self.head_frames}")
        if not 3.0 <= self.max_step_deg <= 60.0:
            raise ValueError(f"max_step_deg must be in [3, 60], got {self.max_step_deg}")
        if self.height % 14 or self.width % 14:
            raise ValueError(f"height and width must be multiples of the patch size 14, got {self.height}x{self.width}")


def extri_intri_to_pose_encoding(extrinsic: np.ndarray, intrinsic: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """[S, 3, 4] w2c, [S, 3, 3] K -> [S, 9] (t, quaternion XYZW with w >= 0, FoV_h, FoV_w): the model's encoding."""
    h, w = hw
    quats = np.stack([rotation_to_quaternion(e[:3, :3]) for e in extrinsic])
    fov_h = 2.0 * np.arctan((h / 2.0) / intrinsic[:, 1, 1])
    fov_w = 2.0 * np.arctan((w / 2.0) / intrinsic[:, 0, 0])
    return np.concatenate([extrinsic[:, :3, 3], quats, fov_h[:, None], fov_w[:, None]], axis=-1).astype(np.float32)


def normalise(seq: TrainSequence, scale_from: str = "first"):
    """-> (depth, world points, extrinsics [S, 3, 4], scale): first camera = identity, mean distance 1 of the valid
    points of the first frame (`scale_from="first"`, causal) or of all frames ("all", VGGT's)."""
    if scale_from not in SCALE_FROM:
        raise ValueError(f"scale_from must be one of {SCALE_FROM}, got {scale_from!r}")
    r0, t0 = seq.extrinsic[0, :, :3].astype(np.float64), seq.extrinsic[0, :, 3].astype(np.float64)
    pts = seq.world_points.astype(np.float64) @ r0.T + t0  # world -> first camera
    dist = np.linalg.norm(pts, axis=-1)
    scale = float(dist[:1][seq.valid[:1]].mean() if scale_from == "first" else dist[seq.valid].mean())
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"sequence {seq.seed}: no valid points to normalise")
    c2w0 = np.eye(4)
    c2w0[:3, :3], c2w0[:3, 3] = r0.T, -r0.T @ t0
    w2c = np.concatenate([seq.extrinsic.astype(np.float64), np.tile([[[0, 0, 0, 1.0]]], (len(pts), 1, 1))], axis=1)
    rel = (w2c @ c2w0)[:, :3, :4]  # w2c_i composed with c2w_0: world' = first camera
    rel[:, :, 3] /= scale
    return (seq.depth / scale).astype(np.float32), (pts / scale).astype(np.float32), rel.astype(np.float32), scale


def sequence_seed(cfg: DataConfig, step: int, slot: int, split: Split = Split.TRAIN) -> int:
    """The seed of batch element `slot` at `step`: a fixed walk through the data seed's block of the split."""
    if cfg.walk is DataWalk.SHIFTED:
        index = (cfg.seed + step * cfg.batch + slot) % HELD_OUT_START
    else:
        index = cfg.seed * SEQUENCES_PER_SEED + (step * cfg.batch + slot) % SEQUENCES_PER_SEED
    return split_seed(split, index)


def make_batch(cfg: DataConfig, step: int, split: Split = Split.TRAIN) -> Batch:
    """The batch of training step `step` (deterministic)."""
    parts = []
    for slot in range(cfg.batch):
        seq = make_sequence(sequence_seed(cfg, step, slot, split), cfg.frames, cfg.height, cfg.width,
                            cfg.max_step_deg, cfg.texture)
        depth, pts, extr, scale = normalise(seq, cfg.scale_from)
        pose = extri_intri_to_pose_encoding(extr, seq.intrinsic, (cfg.height, cfg.width))
        match = match_targets(depth, pts, seq.valid, extr, seq.intrinsic, PATCH) if cfg.matches else None
        parts.append((seq.images, depth, pts, seq.valid, pose, np.float32(scale), match))
    arrays = [np.stack(x) for x in zip(*(part[:-1] for part in parts))]
    if not cfg.matches:
        return Batch(*arrays, head_frames=head_frames(cfg, step))
    matches = np.stack([part[-1] for part in parts])
    grid = (cfg.height // PATCH, cfg.width // PATCH)
    flow, has = (np.stack(x) for x in zip(*(flow_targets(m, cfg.frames, grid) for m in matches)))
    return Batch(*arrays, head_frames=head_frames(cfg, step), matches=matches, flow=flow, flow_valid=has)


def head_frames(cfg: DataConfig, step: int) -> np.ndarray | None:
    """The K frames whose depth and point maps are supervised at `step` (sorted, distinct, a pure function of
    (seed, step)), or None when every frame is (`cfg.head_frames` 0 or S)."""
    if cfg.head_frames in (0, cfg.frames):
        return None
    rng = np.random.default_rng([cfg.seed, step, 0x4EAD])
    return np.sort(rng.choice(cfg.frames, cfg.head_frames, replace=False)).astype(np.int32)


def to_device(batch: Batch) -> Batch:
    """The batch's arrays as jax arrays (None fields kept)."""
    import jax.numpy as jnp

    return Batch(*(None if x is None else jnp.asarray(x) for x in batch))
