"""ScanNet reader, the MonST3R 90-frame subset (eval-protocol §2.1, §4 "ScanNet").

Layout: `<root>/<scene>/color_90/frame_%04d.jpg` and `pose_90.txt` (12 or 16 floats a line,
row-major c2w, metres). `depth_90/` exists on disk but the pose evaluation does not read it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stac_jax.eval.datasets import formats
from stac_jax.eval.datasets._common import check_stride, same_count, select, subdirs
from stac_jax.eval.datasets.base import DatasetName, Sequence

IMAGE_DIR = "color_90"
POSE_FILE = "pose_90.txt"


def list_sequences(root: Path, *, stride: int = 1, names=None) -> list[Sequence]:
    """Every scene directory of `root` (or those in `names`)."""
    check_stride(stride)
    root = Path(root)
    available = {d.name: d for d in subdirs(root)}
    out = []
    for scene in select(available, names, where=root):
        images = formats.sorted_files(scene / IMAGE_DIR, (".jpg", ".jpeg", ".png"))
        c2w = formats.read_replica_poses(scene / POSE_FILE)
        same_count(images, c2w, scene / IMAGE_DIR, scene / POSE_FILE)
        out.append(Sequence(
            dataset=DatasetName.SCANNET, name=scene.name, image_paths=tuple(images[::stride]),
            c2w=c2w[::stride], timestamps=np.arange(len(images), dtype=np.float64)[::stride]))
    return out
