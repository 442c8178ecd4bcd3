"""KITTI depth reader, the MonST3R 110-frame val subset (eval-protocol §3.1, §4 "KITTI").

Layout: `<root>/depth_selection/val_selection_cropped/image_gathered/<drive>_02/%010d.png` and
`groundtruth_depth_gathered/<drive>_02/%010d.png` (uint16 /256, 0 invalid, sparse LiDAR), with the
same file names on both sides. No poses or intrinsics are read.
"""
from __future__ import annotations

from pathlib import Path

from stac_jax.eval.datasets import formats
from stac_jax.eval.datasets._common import check_stride, same_count, select, subdirs
from stac_jax.eval.datasets.base import DatasetName, DepthEncoding, Sequence

SUBDIR = Path("depth_selection") / "val_selection_cropped"


def list_sequences(root: Path, *, stride: int = 1, names=None) -> list[Sequence]:
    """Every drive of `image_gathered` (or those in `names`)."""
    check_stride(stride)
    base = Path(root) / SUBDIR
    available = {d.name: d for d in subdirs(base / "image_gathered")}
    out = []
    for drive in select(available, names, where=base / "image_gathered"):
        gt_dir = base / "groundtruth_depth_gathered" / drive.name
        images = formats.sorted_files(drive, (".png",))
        depths = formats.sorted_files(gt_dir, (".png",))
        same_count(images, depths, drive, gt_dir)
        for img, dep in zip(images, depths):
            if img.name != dep.name:
                raise formats.DatasetFormatError(
                    f"KITTI image {img} has no GT of the same name in {gt_dir} (found {dep.name})")
        out.append(Sequence(
            dataset=DatasetName.KITTI, name=drive.name, image_paths=tuple(images[::stride]),
            depth_paths=tuple(depths[::stride]), depth_encoding=DepthEncoding.KITTI_256))
    return out
