"""The dataset-independent view of an evaluation sequence (eval-protocol §1.1, §2.1, §3.1, §4).

A `Sequence` is data only: the ordered file paths of its (key)frames, their GT poses and
intrinsics when the dataset has them, and how its depth files decode. `Sequence.frame(i)` reads one
frame from disk at its original size; the model-input preprocessing lives in `preprocess.py`.

Shape letters: `S` frames, `H`, `W` rows/cols.
"""
from __future__ import annotations

import dataclasses
import enum
from pathlib import Path

import numpy as np

from stac_jax.eval.datasets import formats


class DatasetName(enum.Enum):
    SEVEN_SCENES = "7scenes"
    NRGBD = "nrgbd"
    TUM = "tum"
    SCANNET = "scannet"
    SINTEL = "sintel"
    BONN = "bonn"
    KITTI = "kitti"


class Task(enum.Enum):
    RECON = "recon"  # Table 1: Acc / Comp / NC (eval-protocol §1)
    POSE = "pose"  # Table 2: ATE / RPE (eval-protocol §2)
    DEPTH = "depth"  # Table 3: Abs Rel / δ<1.25 (eval-protocol §3)


class DepthEncoding(enum.Enum):
    """How a dataset stores depth, and the decode the upstream loader applies (→ metres, 0 invalid)."""

    SEVEN_SCENES_MM = "7scenes_mm"  # uint16 mm; 65535 → 0; /1000; >10 → 0; <1e-3 → 0 (§1.2 step 2)
    NRGBD_MM = "nrgbd_mm"  # uint16 /1000; >10 → 0; <1e-3 → 0 (§1.2 step 2)
    BONN_5000 = "bonn_5000"  # uint16 /5000, 0 invalid, max must exceed 255 (§3.1, §4)
    KITTI_256 = "kitti_256"  # uint16 /256, 0 invalid, max must exceed 255 (§3.1, §4)
    SINTEL_DPT = "sintel_dpt"  # float32 .dpt in metres (§3.1)


def decode_depth(path: Path, encoding: DepthEncoding) -> np.ndarray:
    """Read a GT depth file → [H, W] float32 metres with 0 marking invalid pixels.

    Bonn and KITTI mark invalid pixels −1 upstream; every metric masks `gt > 0`, so 0 is equivalent.
    """
    if encoding is DepthEncoding.SINTEL_DPT:
        depth = formats.read_sintel_dpt(path)
        return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    raw = formats.read_png16(path)
    if encoding is DepthEncoding.SEVEN_SCENES_MM:
        raw = np.where(raw == 65535, 0, raw)
        depth = raw.astype(np.float32) / 1000.0
    elif encoding is DepthEncoding.NRGBD_MM:
        depth = raw.astype(np.float32) / 1000.0
    else:
        if raw.max() <= 255:
            raise formats.DatasetFormatError(
                f"{path}: max value {raw.max()} <= 255, not a 16-bit depth map (eval-protocol §4)")
        scale = 5000.0 if encoding is DepthEncoding.BONN_5000 else 256.0
        return (raw.astype(np.float64) / scale).astype(np.float32)
    depth[depth > 10] = 0
    depth[depth < 1e-3] = 0
    return depth


@dataclasses.dataclass(frozen=True)
class Frame:
    """One frame as read from disk (original resolution)."""

    name: str
    image: np.ndarray  # [H, W, 3] uint8 RGB
    depth: np.ndarray | None  # [H, W] float32 metres, 0 = invalid
    intrinsic: np.ndarray | None  # [3, 3] of `image`
    c2w: np.ndarray | None  # [4, 4] OpenCV camera-to-world


@dataclasses.dataclass(frozen=True, eq=False)
class Sequence:
    """An ordered list of frames of one dataset sequence (already subsampled by its stride)."""

    dataset: DatasetName
    name: str
    image_paths: tuple[Path, ...]
    depth_paths: tuple[Path, ...] | None = None
    depth_encoding: DepthEncoding | None = None
    c2w: np.ndarray | None = None  # [S, 4, 4] OpenCV c2w
    intrinsics: np.ndarray | None = None  # [S, 3, 3]
    timestamps: np.ndarray | None = None  # [S]

    def __post_init__(self):
        n = len(self.image_paths)
        if n == 0:
            raise ValueError(f"{self.dataset.value}/{self.name}: sequence has no frames")
        for field, value in (("depth_paths", self.depth_paths), ("c2w", self.c2w),
                             ("intrinsics", self.intrinsics), ("timestamps", self.timestamps)):
            if value is not None and len(value) != n:
                raise ValueError(f"{self.dataset.value}/{self.name}: {field} has {len(value)} "
                                 f"entries for {n} images")
        if (self.depth_paths is None) != (self.depth_encoding is None):
            raise ValueError("depth_paths and depth_encoding go together")

    def __len__(self) -> int:
        return len(self.image_paths)

    @property
    def has_depth(self) -> bool:
        return self.depth_paths is not None

    def frame(self, i: int) -> Frame:
        """Read frame `i` (image, decoded depth, K, c2w)."""
        image = formats.read_rgb(self.image_paths[i])
        depth = None
        if self.depth_paths is not None:
            depth = decode_depth(self.depth_paths[i], self.depth_encoding)
        return Frame(
            name=self.image_paths[i].name,
            image=image,
            depth=depth,
            intrinsic=None if self.intrinsics is None else self.intrinsics[i].copy(),
            c2w=None if self.c2w is None else self.c2w[i].copy(),
        )

    def frames(self):
        """Iterate over the frames in order (read lazily)."""
        for i in range(len(self)):
            yield self.frame(i)
