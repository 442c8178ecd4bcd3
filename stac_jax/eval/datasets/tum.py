"""TUM RGB-D dynamics reader, the MonST3R 90-frame subset (eval-protocol §2.1, §4 "TUM-dynamics").

Layout: `<root>/<seq>/rgb_90/<timestamp>.png` (sorted by name) and `groundtruth_90.txt`
(`timestamp tx ty tz qx qy qz qw`, c2w, metres). The two must hold the same number of frames (the
upstream evaluation then gives the prediction the GT timestamps). No intrinsics are read.
"""
from __future__ import annotations

from pathlib import Path

from stac_jax.eval.datasets import formats
from stac_jax.eval.datasets._common import check_stride, same_count, select, subdirs
from stac_jax.eval.datasets.base import DatasetName, Sequence
from stac_jax.eval.geometry import tum_to_c2w

IMAGE_DIR = "rgb_90"
GT_FILE = "groundtruth_90.txt"


def list_sequences(root: Path, *, stride: int = 1, names=None) -> list[Sequence]:
    """Every sequence directory of `root` (or those in `names`)."""
    check_stride(stride)
    root = Path(root)
    available = {d.name: d for d in subdirs(root)}
    out = []
    for seq in select(available, names, where=root):
        images = formats.sorted_files(seq / IMAGE_DIR, (".png",))
        stamps, rows = formats.read_tum_trajectory(seq / GT_FILE)
        same_count(images, rows, seq / IMAGE_DIR, seq / GT_FILE)
        out.append(Sequence(
            dataset=DatasetName.TUM, name=seq.name, image_paths=tuple(images[::stride]),
            c2w=tum_to_c2w(rows)[::stride], timestamps=stamps[::stride]))
    return out
