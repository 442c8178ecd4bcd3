"""Neural RGB-D (NRGBD) reader (eval-protocol §1.1, §1.2, §4 "NRGBD").

Layout: `<root>/<scene>/images/img%d.png`, `depth/depth%d.png` (uint16 /1000), `poses.txt`
(4 lines per frame, OpenGL c2w, converted to OpenCV by negating columns 1 and 2). N is
`len(listdir(images))`; keyframes are `range(N)[::min(stride, N // 2)]`. K is the hard-coded
f = 554.2562584220408, (320, 240).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from stac_jax.eval.datasets import formats
from stac_jax.eval.datasets._common import check_stride, require_files, select, subdirs
from stac_jax.eval.datasets.base import DatasetName, DepthEncoding, Sequence
from stac_jax.eval.geometry import GL_TO_CV

FOCAL = 554.2562584220408
INTRINSIC = np.array([[FOCAL, 0.0, 320.0], [0.0, FOCAL, 240.0], [0.0, 0.0, 1.0]])
DEFAULT_STRIDE = 5  # STAC Table 1 (the StreamVGGT / STream3R papers use 500)


def list_sequences(root: Path, *, stride: int = DEFAULT_STRIDE, names=None) -> list[Sequence]:
    """Every scene directory of `root` (or those in `names`)."""
    check_stride(stride)
    root = Path(root)
    available = {d.name: d for d in subdirs(root)}
    out = []
    for scene in select(available, names, where=root):
        count = len(os.listdir(formats.require_dir(scene / "images")))
        if count < 2:
            raise formats.DatasetFormatError(f"{scene / 'images'}: needs at least 2 images")
        ids = list(range(count))[::min(stride, count // 2)]
        poses_gl, _ = formats.read_nrgbd_poses(scene / "poses.txt")
        if len(poses_gl) < count:
            raise formats.DatasetFormatError(
                f"{scene / 'poses.txt'} has {len(poses_gl)} poses for {count} images")
        out.append(Sequence(
            dataset=DatasetName.NRGBD, name=scene.name,
            image_paths=require_files(scene / "images" / f"img{i}.png" for i in ids),
            depth_paths=require_files(scene / "depth" / f"depth{i}.png" for i in ids),
            depth_encoding=DepthEncoding.NRGBD_MM,
            c2w=poses_gl[ids] @ GL_TO_CV,
            intrinsics=np.repeat(INTRINSIC[None], len(ids), axis=0),
            timestamps=np.array(ids, dtype=np.float64)))
    return out
