"""Per-frame results `frames/NNNNNN.npz` and their reading back (for the viewer, the exports and resume)."""
from __future__ import annotations

import os

import numpy as np

FIELDS = ("depth", "depth_conf", "world_points", "world_points_conf", "intrinsic", "extrinsic", "image")


def frame_path(directory, index: int) -> str:
    return os.path.join(directory, f"{index:06d}.npz")


def write_frame(directory, r) -> None:
    """One `FrameResult` -> npz: depth [H, W], depth_conf [H, W], world_points [H, W, 3], world_points_conf
    [H, W], intrinsic [3, 3], extrinsic [3, 4] (world-to-camera), image [H, W, 3] uint8 (the frame as seen)."""
    image = np.clip(np.round(np.asarray(r.image) * 255.0), 0, 255).astype(np.uint8)
    arrays = {f: np.asarray(getattr(r, f), np.float32) for f in FIELDS[:-1]}
    tmp = frame_path(directory, r.index) + ".tmp.npz"
    np.savez(tmp, image=image, **arrays)
    os.replace(tmp, frame_path(directory, r.index))


def read_frame(directory, index: int) -> dict:
    with np.load(frame_path(directory, index)) as z:
        return {f: z[f] for f in FIELDS}


def read_cameras(directory, count: int) -> tuple[np.ndarray, np.ndarray]:
    """-> (extrinsics [N, 3, 4], intrinsics [N, 3, 3]) of frames 0..count-1."""
    ext, intr = [], []
    for i in range(count):
        with np.load(frame_path(directory, i)) as z:
            ext.append(z["extrinsic"])
            intr.append(z["intrinsic"])
    return np.stack(ext), np.stack(intr)
