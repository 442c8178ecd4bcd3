"""The main job: stream a folder, glob, file list or video into standard 3D formats and a picture.

Everything is checked before the first step (options, every input, the output path, the checkpoint, the cache's
memory); results go into a temporary folder renamed on success (`export/outdir.py`). Per frame the job writes
`frames/NNNNNN.npz` and adds the confident points to a bounded voxel accumulator; at the end it writes
`points.ply`, `trajectory.txt` (TUM, camera-to-world), `sparse/0/*.txt` (COLMAP), `scene.glb`, `preview.png` and
`stats.json`. With a ground truth (`--ground-truth FILE`, or the input folder's `ground_truth.npz`, which the
bundled sample has; checked against the frames up front) `stats.json` also holds the error against it
(`stac_jax.ground_truth`; this reads every frame's depth and points back, 16 bytes a pixel). Every
`checkpoint_every` frames (at a chunk boundary) the session, the accumulator and the progress are checkpointed
into the temporary folder, so `resume=True` continues a killed run bit for bit.
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time

import numpy as np

from stac_jax.checkpoint import load
from stac_jax.config import CacheConfig
from stac_jax.export.colmap import finite_intrinsics, write_colmap
from stac_jax.export.frames import read_cameras, read_frame, write_frame
from stac_jax.export.outdir import OutputDir
from stac_jax.export.point_source import PointSource, frame_points
from stac_jax.export.points import PointAccumulator
from stac_jax.export.preview import write_preview
from stac_jax.export.scene import write_glb
from stac_jax.ground_truth import find_ground_truth, load_ground_truth, match_frames, score
from stac_jax.inputs import open_source
from stac_jax.io import write_ply, write_tum
from stac_jax.memcheck import check_cache_fits
from stac_jax.model.geometry import camera_to_world
from stac_jax.resume import ResumeError, check_frame_size
from stac_jax.session import Session
from stac_jax.step import StreamShape

RESUME_DIR = "_resume"  # inside the partial folder: session/, points.npz, job.json
PREVIEW_FRAMES = 4
AUTO = "auto"  # ground_truth=AUTO: the input folder's ground_truth.npz, if it has one


@dataclasses.dataclass(frozen=True)
class JobOptions:
    """The options a run's results depend on (a resumed run must use the same)."""

    cache: str = "stac"  # full | window:N | stac
    chunk_size: int | None = None
    dtype: str = "float32"
    conf_percentile: float = 50.0
    mode: str = "crop"
    max_voxels: int = 2_000_000
    points_from: PointSource = PointSource.DEPTH  # what points.ply and the scored cloud are made of
    checkpoint_every: int = 64  # frames between resume checkpoints (rounded up to a chunk boundary)

    def check(self) -> None:
        """Refuse bad values before any work (messages in command-line terms)."""
        if not 0.0 <= self.conf_percentile < 100.0:
            raise ValueError(f"--conf-percentile must be in [0, 100), got {self.conf_percentile:g}")
        if self.chunk_size is not None and self.chunk_size < 1:
            raise ValueError(f"--chunk-size must be >= 1, got {self.chunk_size}")
        if self.max_voxels < 1:
            raise ValueError(f"--max-points must be >= 1, got {self.max_voxels}")
        if self.checkpoint_every < 1:
            raise ValueError(f"--checkpoint-every must be >= 1, got {self.checkpoint_every}")
        if not isinstance(self.points_from, PointSource):
            raise ValueError(f"points_from must be a PointSource, got {self.points_from!r}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"--dtype must be float32 or bfloat16, got {self.dtype!r}")


def _progress(iterable, total, desc, initial=0):
    try:
        from tqdm import tqdm

        return tqdm(iterable, total=total, initial=initial, desc=desc, unit="frame", file=sys.stderr)
    except ImportError:  # pragma: no cover
        return iterable


def reconstruct(inputs, checkpoint, out_dir, options: JobOptions = JobOptions(), *, start: int = 0,
                stride: int = 1, max_frames: int | None = None, force: bool = False, resume: bool = False,
                progress: bool = True, ground_truth=AUTO) -> dict:
    """Run the job; returns the stats dict also written to `stats.json`. `inputs`: a folder, a glob, an image or
    video file, or a list of image files. `ground_truth`: a ground-truth file of the input frames, None, or AUTO
    (the input folder's `ground_truth.npz` if any); with one, `stats["ground_truth"]` is the error against it."""
    options.check()
    out = OutputDir(out_dir, force=force, resume=resume)
    out.check()
    source = open_source(inputs, start=start, stride=stride, max_frames=max_frames, mode=options.mode)
    truth_path = find_ground_truth(inputs) if ground_truth == AUTO else ground_truth
    truth = None
    if truth_path is not None:  # every frame of the input, before --start/--stride/--max-frames
        truth = match_frames(load_ground_truth(truth_path), source, len(open_source(inputs, mode=options.mode)))
    out.protect(list(source.files) + [os.fspath(checkpoint), os.getcwd(), os.path.expanduser("~")]
                + ([os.fspath(truth_path)] if truth_path is not None else []))
    cache = CacheConfig.parse(options.cache, max_frames=len(source))
    model = load(checkpoint)
    session = Session(model, cache, options.chunk_size, dtype=options.dtype, preprocess_mode=options.mode)
    check_cache_fits(session.policy, StreamShape(1, session.chunk_size, source.height, source.width))
    job = {"inputs": list(source.files), "frame_ids": list(source.frame_ids), "checkpoint": os.path.abspath(
        os.fspath(checkpoint)), **dataclasses.asdict(options)}
    job.pop("checkpoint_every")
    job["points_from"] = options.points_from.value
    root = out.begin()
    try:
        stats = _run(root, source, session, job, options, resume, progress)
        stats["checkpoint"], stats["inputs"] = os.fspath(checkpoint), _describe(inputs)
        if truth is not None:
            stats["ground_truth"] = _score(os.path.join(root, "frames"), stats["frames"], truth, options.points_from)
        with open(os.path.join(root, "stats.json"), "w") as f:
            json.dump(stats, f, indent=1)
        shutil.rmtree(os.path.join(root, RESUME_DIR), ignore_errors=True)
        out.commit()
    except Exception:
        if not resume:
            out.abort()  # a failed run leaves nothing (a failed resume keeps what it resumed from)
        raise
    return stats


def _score(frames_dir, n: int, truth, source: PointSource) -> dict:
    """The error of the written frames 0..n-1 against their ground truth (the points: the exported `source`'s)."""
    depth, points, ext = [], [], []
    for i in range(n):
        f = read_frame(frames_dir, i)
        depth.append(f["depth"])
        points.append(frame_points(source, f, f["depth"].shape)[0])
        ext.append(f["extrinsic"])
    err = score(truth.select(range(n)), np.stack(depth), np.stack(points), np.stack(ext))
    err["points"]["source"] = source.value
    return err


def _describe(inputs) -> str | list[str]:
    return os.fspath(inputs) if isinstance(inputs, (str, os.PathLike)) else [os.fspath(p) for p in inputs]


def _restore(root, session, job, acc_opts, hw) -> PointAccumulator:
    ckpt = os.path.join(root, RESUME_DIR)
    if not os.path.isdir(ckpt) and os.path.isdir(ckpt + ".old"):  # killed in the middle of `_save`'s swap
        os.rename(ckpt + ".old", ckpt)
    if not os.path.isdir(ckpt):  # killed before the first checkpoint: start over in the same folder, and drop
        frames = os.path.join(root, "frames")  # the frames that run wrote (they may come from other options)
        shutil.rmtree(frames, ignore_errors=True)
        os.makedirs(frames)
        return PointAccumulator(*acc_opts)
    with open(os.path.join(ckpt, "job.json")) as f:
        saved = json.load(f)
    for key, value in job.items():
        if saved.get(key) != value:
            raise ResumeError(f"--resume: the interrupted run used {key} = {saved.get(key)!r}, this one "
                              f"{value!r}; rerun with the same options, or --force to start again")
    check_frame_size(os.path.join(ckpt, "session"), hw)
    session.restore(os.path.join(ckpt, "session"))
    with np.load(os.path.join(ckpt, "points.npz")) as z:
        return PointAccumulator.from_state(z)


def _save(root, session, acc, job) -> None:
    """Checkpoint session + accumulator + job atomically (a new folder swapped in)."""
    ckpt = os.path.join(root, RESUME_DIR)
    new = ckpt + ".new"
    shutil.rmtree(new, ignore_errors=True)
    os.makedirs(new)
    session.save(os.path.join(new, "session"))
    np.savez(os.path.join(new, "points.npz"), **acc.state())
    with open(os.path.join(new, "job.json"), "w") as f:
        json.dump(job, f, indent=1)
    old = ckpt + ".old"
    if os.path.exists(ckpt):
        os.rename(ckpt, old)
    os.rename(new, ckpt)
    shutil.rmtree(old, ignore_errors=True)


def _run(root, source, session, job, options: JobOptions, resume: bool, progress: bool) -> dict:
    frames_dir = os.path.join(root, "frames")
    os.makedirs(frames_dir, exist_ok=True)
    acc_opts = (options.max_voxels, 0.0, options.conf_percentile)
    hw = (source.height, source.width)
    acc = _restore(root, session, job, acc_opts, hw) if resume else PointAccumulator(*acc_opts)
    done = session.frames_seen
    steps, last, since_save = [], {}, 0
    begin = time.perf_counter()

    def consume(results):
        nonlocal last
        for r in results:
            write_frame(frames_dir, r)
            points, conf, _ = frame_points(options.points_from, r, hw)
            acc.add(points, r.image, conf)
            steps.append(r.stats["step_ms"])
            last = r.stats

    frames = source.iter_from(done)
    if progress:
        frames = _progress(frames, len(source), "reconstruct", initial=done)
    for frame in frames:
        results = session.push(frame)
        consume(results)
        since_save += len(results)
        if results and since_save >= options.checkpoint_every and session.frames_seen < len(source):
            _save(root, session, acc, job)
            since_save = 0
    consume(session.flush())
    elapsed = time.perf_counter() - begin
    n = session.frames_seen
    replaced = _write_exports(root, frames_dir, n, acc, hw)
    if replaced:
        print(f"warning: {replaced} of {n} cameras had a non-finite or non-positive focal length; sparse/ and "
              "scene.glb use a 53-degree field of view for them (frames/*.npz keep the prediction)", file=sys.stderr)
    return {"cameras_with_replaced_intrinsics": replaced,
        "frames": n, "frames_resumed": done, "height": source.height, "width": source.width,
        "cache": session.cache_config.policy.value, "chunk_size": session.chunk_size, "dtype": options.dtype,
        "points_from": options.points_from.value, "points_written": len(acc.keys), "voxel_size": acc.voxel, "conf_percentile": options.conf_percentile,
        "seconds": elapsed, "fps": (n - done) / elapsed if elapsed > 0 else 0.0,
        "step_ms_mean": float(np.mean(steps)) if steps else 0.0,
        "step_ms_median": float(np.median(steps)) if steps else 0.0,
        "last_step": {k: v for k, v in last.items() if np.isscalar(v)},
    }


def _write_exports(root, frames_dir, n: int, acc: PointAccumulator, hw: tuple[int, int]) -> int:
    """Write the whole-stream files; returns how many cameras had unusable intrinsics (replaced)."""
    ext, intr = read_cameras(frames_dir, n)
    intr, replaced = finite_intrinsics(intr, hw)
    c2w = camera_to_world(ext)  # [N, 4, 4]
    pts, cols = acc.points()
    write_ply(os.path.join(root, "points.ply"), pts, cols)
    write_tum(os.path.join(root, "trajectory.txt"), range(n), c2w)
    names = [f"{i:06d}" for i in range(n)]
    write_colmap(os.path.join(root, "sparse", "0"), names, ext, intr, hw, pts, cols)
    extent = float(np.max(np.ptp(pts, axis=0))) if len(pts) > 1 else 1.0
    write_glb(os.path.join(root, "scene.glb"), pts, cols, ext, intr, hw, frustum_depth=0.05 * extent)
    shown = sorted({int(round(i)) for i in np.linspace(0, n - 1, min(PREVIEW_FRAMES, n))})
    strip = []
    for i in shown:
        f = read_frame(frames_dir, i)
        strip.append((f["image"], f["depth"]))
    write_preview(os.path.join(root, "preview.png"), pts, cols, c2w[:, :3, 3], strip)
    return replaced
