"""The main job: stream a folder of images and write a point cloud, a trajectory, depths and stats."""
from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from stac_jax.checkpoint import load
from stac_jax.config import CacheConfig
from stac_jax.io import list_images, read_rgb, write_ply, write_tum
from stac_jax.model.geometry import camera_to_world
from stac_jax.session import stream


def _progress(iterable, total, desc):
    try:
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, unit="frame", file=sys.stderr)
    except ImportError:  # pragma: no cover
        return iterable


def _frames(paths):
    """Lazily read images as uint8 RGB; the session keeps multiple-of-14 sizes and preprocesses the rest."""
    for p in paths:
        yield read_rgb(p)


def reconstruct(images_dir, checkpoint, out_dir, cache: CacheConfig, *, chunk_size=None, dtype="float32",
                conf_percentile=50.0, max_points=2_000_000, mode="crop", force=False, progress=True) -> dict:
    """Run streaming reconstruction; returns the stats dict also written to `stats.json`."""
    paths = list_images(images_dir)
    if os.path.exists(out_dir) and os.listdir(out_dir) and not force:
        raise FileExistsError(f"output directory {out_dir} is not empty; pass --force to write into it")
    model = load(checkpoint)
    os.makedirs(os.path.join(out_dir, "depth"), exist_ok=True)
    pts_all, col_all, conf_all, c2w, steps = [], [], [], [], []
    start = time.perf_counter()
    it = stream(_frames(paths), model, cache=cache, chunk_size=chunk_size, dtype=dtype, preprocess_mode=mode)
    if progress:
        it = _progress(it, len(paths), "reconstruct")
    last = {}
    for r in it:
        np.save(os.path.join(out_dir, "depth", f"{r.index:06d}.npy"), r.depth.astype(np.float32))
        pts_all.append(r.world_points.reshape(-1, 3))
        col_all.append(r.image.reshape(-1, 3))
        conf_all.append(r.world_points_conf.reshape(-1))
        c2w.append(camera_to_world(r.extrinsic))
        steps.append(r.stats["step_ms"])
        last = r.stats
    elapsed = time.perf_counter() - start
    pts, cols, conf = np.concatenate(pts_all), np.concatenate(col_all), np.concatenate(conf_all)
    keep = conf >= np.percentile(conf, conf_percentile)  # confident points only
    keep &= np.all(np.isfinite(pts), axis=-1)
    idx = np.flatnonzero(keep)
    if len(idx) > max_points:
        idx = np.random.default_rng(0).choice(idx, max_points, replace=False)
    write_ply(os.path.join(out_dir, "points.ply"), pts[idx], cols[idx])
    write_tum(os.path.join(out_dir, "trajectory.txt"), range(len(c2w)), np.stack(c2w))
    stats = {
        "frames": len(c2w), "images_dir": os.fspath(images_dir), "checkpoint": os.fspath(checkpoint),
        "cache": cache.policy.value, "chunk_size": chunk_size or cache.default_chunk_size(), "dtype": dtype, "points_written": int(len(idx)),
        "conf_percentile": conf_percentile, "seconds": elapsed, "fps": len(c2w) / elapsed,
        "step_ms_mean": float(np.mean(steps)), "step_ms_median": float(np.median(steps)),
        "last_step": {k: v for k, v in last.items() if np.isscalar(v)},
    }
    with open(os.path.join(out_dir, "stats.json"), "w") as f:
        json.dump(stats, f, indent=1)
    return stats
