"""Bonn RGB-D dynamic reader, the MonST3R 110-frame subset (eval-protocol §3.1, §4 "Bonn").

Layout: `<root>/rgbd_bonn_dataset/rgbd_bonn_<seq>/rgb_110/*.png` and `depth_110/*.png` (uint16
/5000, 0 invalid), paired by sorted order (no timestamp association), plus `groundtruth_110.txt`
(TUM rows; read into `c2w` when present, unused by the depth metric). The sequence name is
`<seq>` (the upstream `key[10:]`).
"""
from __future__ import annotations

from pathlib import Path

from stac_jax.eval.datasets import formats
from stac_jax.eval.datasets._common import check_stride, same_count, select, subdirs
from stac_jax.eval.datasets.base import DatasetName, DepthEncoding, Sequence
from stac_jax.eval.geometry import tum_to_c2w

SEQUENCES = ("balloon2", "crowd2", "crowd3", "person_tracking2", "synchronous")
PREFIX = "rgbd_bonn_"


def list_sequences(root: Path, *, stride: int = 1, names=None) -> list[Sequence]:
    """The 5 evaluation sequences by default (or those in `names`)."""
    check_stride(stride)
    base = Path(root) / "rgbd_bonn_dataset"
    available = {d.name[len(PREFIX):]: d for d in subdirs(base) if d.name.startswith(PREFIX)}
    out = []
    for seq in select(available, names, SEQUENCES, where=base):
        images = formats.sorted_files(seq / "rgb_110", (".png",))
        depths = formats.sorted_files(seq / "depth_110", (".png",))
        same_count(images, depths, seq / "rgb_110", seq / "depth_110")
        c2w = stamps = None
        gt = seq / "groundtruth_110.txt"
        if gt.is_file():
            stamps, rows = formats.read_tum_trajectory(gt)
            same_count(images, rows, seq / "rgb_110", gt)
            c2w, stamps = tum_to_c2w(rows)[::stride], stamps[::stride]
        out.append(Sequence(
            dataset=DatasetName.BONN, name=seq.name[len(PREFIX):],
            image_paths=tuple(images[::stride]), depth_paths=tuple(depths[::stride]),
            depth_encoding=DepthEncoding.BONN_5000, c2w=c2w, timestamps=stamps))
    return out
