"""MPI Sintel reader for the pose (14 sequences) and video-depth (all 23) evaluations.

Layout (eval-protocol §2.1, §3.1, §4 "Sintel"), `<root>/training/`:
`final/<seq>/frame_%04d.png`, `camdata_left/<seq>/frame_%04d.cam` (K and a 3×4 **w2c**, inverted
here to c2w) and `depth/<seq>/frame_%04d.dpt` (float32 metres). Timestamps are the frame numbers.
The pose loader upstream also subtracts the mean GT position; that is a global translation that
the Sim(3)-aligned ATE and the relative RPE ignore, so it is not applied.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stac_jax.eval.datasets import formats
from stac_jax.eval.datasets._common import check_stride, same_count, select, subdirs
from stac_jax.eval.datasets.base import DatasetName, DepthEncoding, Sequence, Task
from stac_jax.eval.geometry import invert_se3

POSE_SEQUENCES = (
    "alley_2", "ambush_4", "ambush_5", "ambush_6", "cave_2", "cave_4", "market_2", "market_5",
    "market_6", "shaman_3", "sleeping_1", "sleeping_2", "temple_2", "temple_3")


def _frame_numbers(paths) -> np.ndarray:
    out = []
    for p in paths:
        tail = p.stem.split("_")[-1]
        if not tail.isdigit():
            raise formats.DatasetFormatError(f"{p}: expected a name like frame_0001")
        out.append(float(tail))
    return np.array(out)


def _cameras(cam_dir: Path):
    cams = formats.sorted_files(cam_dir, (".cam",))
    pairs = [formats.read_sintel_cam(p) for p in cams]
    intr = np.stack([k for k, _ in pairs])
    c2w = invert_se3(np.stack([w2c for _, w2c in pairs]))
    return cams, intr, c2w


def list_sequences(root: Path, *, task: Task = Task.POSE, stride: int = 1,
                   names=None) -> list[Sequence]:
    """Pose task: the 14 pose sequences by default; depth task: every `depth/<seq>` directory."""
    check_stride(stride)
    if task not in (Task.POSE, Task.DEPTH):
        raise ValueError(f"Sintel supports the pose and depth tasks, not {task}")
    train = formats.require_dir(Path(root) / "training")
    out = []
    if task is Task.POSE:
        available = {d.name: d for d in subdirs(train / "final")}
        for img_dir in select(available, names, POSE_SEQUENCES, where=train / "final"):
            images = formats.sorted_files(img_dir, (".png",))
            cams, intr, c2w = _cameras(train / "camdata_left" / img_dir.name)
            same_count(images, cams, img_dir, train / "camdata_left" / img_dir.name)
            out.append(Sequence(
                dataset=DatasetName.SINTEL, name=img_dir.name, image_paths=tuple(images[::stride]),
                c2w=c2w[::stride], intrinsics=intr[::stride],
                timestamps=_frame_numbers(cams)[::stride]))
        return out
    available = {d.name: d for d in subdirs(train / "depth")}
    for depth_dir in select(available, names, where=train / "depth"):
        depths = formats.sorted_files(depth_dir, (".dpt",))
        img_dir = train / "final" / depth_dir.name
        images = formats.sorted_files(img_dir, (".png",))
        same_count(images, depths, img_dir, depth_dir)
        c2w = intr = None
        cam_dir = train / "camdata_left" / depth_dir.name
        if cam_dir.is_dir():
            cams, intr, c2w = _cameras(cam_dir)
            same_count(images, cams, img_dir, cam_dir)
            c2w, intr = c2w[::stride], intr[::stride]
        out.append(Sequence(
            dataset=DatasetName.SINTEL, name=depth_dir.name, image_paths=tuple(images[::stride]),
            depth_paths=tuple(depths[::stride]), depth_encoding=DepthEncoding.SINTEL_DPT,
            c2w=c2w, intrinsics=intr, timestamps=_frame_numbers(images)[::stride]))
    return out
