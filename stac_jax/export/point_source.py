"""Where a frame's exported points come from: the depth map unprojected with the predicted camera, or the point head.

VGGT-family models predict both; VGGT's demos offer both and default to the depth branch. On the bundled sample and
on 24 held-out synthetic sequences the depth branch scores the better cloud (bench/points_source.py,
docs/TRAINING.md "Session 12"), so `stac-jax reconstruct` exports it by default. STAC's cache always places tokens by the point
head (the paper's choice); this only picks what is written out.
"""
from __future__ import annotations

import enum

import numpy as np

from stac_jax.export.colmap import finite_intrinsics
from stac_jax.model.geometry import unproject_depth


class PointSource(enum.Enum):
    DEPTH = "depth"  # each frame's depth map unprojected with its predicted intrinsics and extrinsics
    HEAD = "head"  # the point head's world points


def frame_points(source: PointSource, frame, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, bool]:
    """One frame's exported cloud -> (points [H, W, 3] in the first camera's frame, confidence [H, W], whether its
    intrinsics were unusable and replaced by `finite_intrinsics`' 53-degree camera). `frame`: anything with the
    fields of a `FrameResult` (depth, depth_conf, world_points, world_points_conf, extrinsic, intrinsic), as an
    object or a dict (a `frames/NNNNNN.npz` read back); size: (H, W)."""
    get = frame.__getitem__ if isinstance(frame, dict) else lambda name: getattr(frame, name)
    if source is PointSource.HEAD:
        return np.asarray(get("world_points")), np.asarray(get("world_points_conf")), False
    if source is not PointSource.DEPTH:
        raise ValueError(f"unknown point source {source!r}; expected one of {[s.value for s in PointSource]}")
    intrinsic, replaced = finite_intrinsics(np.asarray(get("intrinsic"))[None], size)
    points = unproject_depth(get("depth"), get("extrinsic"), intrinsic[0])
    return points, np.asarray(get("depth_conf")), bool(replaced)


def parse_point_source(name: str) -> PointSource:
    """'depth' | 'head' -> PointSource (an error naming the choices otherwise)."""
    try:
        return PointSource(name)
    except ValueError:
        raise ValueError(f"--points-from must be one of {[s.value for s in PointSource]}, got {name!r}") from None
