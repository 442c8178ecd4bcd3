"""7-Scenes reader (eval-protocol §1.1, §1.2, §4 "7-Scenes").

Layout: `<root>/<scene>/TestSplit.txt` (lines `sequence<k>` → `seq-%02d`), and per sequence
`seq-XX/frame-%06d.{color.png, depth.proj.png, pose.txt}`. Keyframes are `range(N)[::stride]` with
N the number of files whose name contains "color". Depth is uint16 mm (65535 → 0), the pose a
4×4 c2w text matrix used as is, and K is the hard-coded SimpleRecon f=525, (320, 240).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from stac_jax.eval.datasets import formats
from stac_jax.eval.datasets._common import check_stride, require_files, select, subdirs
from stac_jax.eval.datasets.base import DatasetName, DepthEncoding, Sequence

INTRINSIC = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])
SPLIT_FILES = {"test": "TestSplit.txt", "train": "TrainSplit.txt"}
# STAC's Table 1 uses keyframes every 5 frames (its eval/long_recon run.sh, KF_EVERY=5); the
# StreamVGGT / STream3R papers' sparse setting is 200 (eval-protocol §1.1).
DEFAULT_STRIDE = 5


def _split_sequences(scene_dir: Path, split: str) -> list[str]:
    path = scene_dir / SPLIT_FILES[split]
    out = []
    for lineno, line in enumerate(formats.require_file(path).read_text().splitlines(), start=1):
        if not line.strip():
            continue
        digits = "".join(ch for ch in line if ch.isdigit())
        if not digits:
            raise formats.DatasetFormatError(f"{path}:{lineno}: no sequence number in {line!r}")
        out.append(f"seq-{digits.zfill(2)}")
    return out


def list_sequences(root: Path, *, stride: int = DEFAULT_STRIDE, names=None,
                   split: str = "test") -> list[Sequence]:
    """All split sequences (named `<scene>/seq-XX`), or those in `names`."""
    check_stride(stride)
    if split not in SPLIT_FILES:
        raise ValueError(f"split must be one of {sorted(SPLIT_FILES)}, got {split!r}")
    root = Path(root)
    available = {}
    for scene_dir in subdirs(root):
        for seq in _split_sequences(scene_dir, split):
            available[f"{scene_dir.name}/{seq}"] = scene_dir / seq
    out = []
    for seq_dir in select(available, names, where=root):
        seq_dir = formats.require_dir(seq_dir)
        count = sum("color" in n for n in os.listdir(seq_dir))
        ids = list(range(count))[::stride]
        stems = [seq_dir / f"frame-{i:06d}" for i in ids]
        images = require_files(f"{s}.color.png" for s in stems)
        depths = require_files(f"{s}.depth.proj.png" for s in stems)
        c2w = np.stack([formats.read_matrix_txt(f"{s}.pose.txt") for s in stems])
        out.append(Sequence(
            dataset=DatasetName.SEVEN_SCENES, name=f"{seq_dir.parent.name}/{seq_dir.name}",
            image_paths=images, depth_paths=depths, depth_encoding=DepthEncoding.SEVEN_SCENES_MM,
            c2w=c2w, intrinsics=np.repeat(INTRINSIC[None], len(ids), axis=0),
            timestamps=np.array(ids, dtype=np.float64)))
    return out
