"""Ground truth for a sequence of frames, and a reconstruction's error against it (`stac-jax reconstruct`).

The file (`ground_truth.npz`, plain numpy arrays, no pickles), one entry per input frame in input order:

    depth            [S, H, W] float    z-depth in metres at the size the model sees the frames (0: no surface);
                                        float16 by default (relative rounding <= 5e-4, a quarter of the bytes)
    intrinsic        [S, 3, 3] float32  pinhole K in pixels of those H x W frames
    extrinsic        [S, 3, 4] float32  OpenCV world-to-camera (the convention of `frames/*.npz`)
    camera_to_world  [S, 4, 4] float32  its inverse (checked to agree)
    names            [S] str            the image file names (optional; checked against image inputs)
    meta             0-d str            JSON: {"format": "stac-jax-ground-truth", "version": 1, ...provenance}

World points are derived from depth, K and camera_to_world. The error (`score`) is the evaluation code's
(`stac_jax.eval`): depth AbsRel and δ<1.25 after one L1 scale for the whole sequence (`depth_metrics`), ATE and
RPE after a Sim(3) alignment of the camera centres (`pose_metrics`), ATE also as % of the ground-truth path
length, and the point head's Acc / Comp / NC after median scaling and ICP (`recon_metrics`, on a pixel
subsample of at most `MAX_CLOUD_POINTS`).

Shape letters: `S` frames, `H`, `W` rows/cols.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np

from stac_jax.eval.depth_metrics import DepthAlign, DepthEvalConfig, depth_metrics
from stac_jax.eval.geometry import unproject_depth
from stac_jax.eval.pose_metrics import pose_metrics
from stac_jax.eval.recon_metrics import ReconEvalConfig, recon_metrics
from stac_jax.model.geometry import camera_to_world

FILE_NAME = "ground_truth.npz"  # next to the frames: a folder input holding one is scored automatically
FORMAT = "stac-jax-ground-truth"
VERSION = 1
POINT_SOURCE_NAMES = {"head": "point head", "depth": "depth + camera"}  # `points["source"]` -> printed name
MAX_CLOUD_POINTS = 60_000  # Acc / Comp on a regular pixel subsample of at most this many points
DEPTH_EVAL = DepthEvalConfig(max_depth=None, post_clip_max=None, align=DepthAlign.SCALE)
_ARRAYS = {"depth": 3, "intrinsic": 3, "extrinsic": 3, "camera_to_world": 3}


class GroundTruthError(ValueError):
    """A ground-truth file that is unreadable or does not match the frames; the message names the file."""


@dataclasses.dataclass(frozen=True)
class GroundTruth:
    depth: np.ndarray  # [S, H, W] metres, 0 where there is no surface
    intrinsic: np.ndarray  # [S, 3, 3]
    extrinsic: np.ndarray  # [S, 3, 4] OpenCV world-to-camera
    names: tuple[str, ...] | None = None  # image file names, input order
    meta: dict = dataclasses.field(default_factory=dict)
    path: str = ""

    @property
    def frames(self) -> int:
        return self.depth.shape[0]

    @property
    def height(self) -> int:
        return self.depth.shape[1]

    @property
    def width(self) -> int:
        return self.depth.shape[2]

    @property
    def camera_to_world(self) -> np.ndarray:
        return camera_to_world(self.extrinsic)  # [S, 4, 4] float64

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.depth) & (self.depth > 0)  # [S, H, W]

    def world_points(self) -> np.ndarray:
        """[S, H, W, 3] float64 world points of the valid pixels (NaN elsewhere)."""
        c2w = self.camera_to_world
        pts = np.stack([unproject_depth(np.where(v, d, 0.0), k, c) for d, v, k, c in
                        zip(self.depth, self.valid, self.intrinsic, c2w)])
        return np.where(self.valid[..., None], pts, np.nan)

    def select(self, ids) -> GroundTruth:
        ids = list(ids)
        names = None if self.names is None else tuple(self.names[i] for i in ids)
        return dataclasses.replace(self, depth=self.depth[ids], intrinsic=self.intrinsic[ids],
                                   extrinsic=self.extrinsic[ids], names=names)


def save_ground_truth(path, depth, intrinsic, extrinsic, names=None, meta: dict | None = None,
                      depth_dtype=np.float16) -> None:
    """Write the file (compressed; cameras float32). `extrinsic` [S, 3, 4] world-to-camera."""
    depth = np.asarray(depth, depth_dtype)
    extrinsic = np.asarray(extrinsic, np.float64)[:, :3, :4]
    arrays = dict(depth=depth, intrinsic=np.asarray(intrinsic, np.float32),
                  extrinsic=extrinsic.astype(np.float32),
                  camera_to_world=camera_to_world(extrinsic).astype(np.float32),
                  meta=np.array(json.dumps({"format": FORMAT, "version": VERSION, **(meta or {})})))
    if names is not None:
        arrays["names"] = np.array([str(n) for n in names])
    _check_arrays(os.fspath(path), arrays)
    np.savez_compressed(path, **arrays)


def load_ground_truth(path) -> GroundTruth:
    """Read and check a ground-truth file; every problem is a `GroundTruthError` naming the file."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise GroundTruthError(f"ground truth not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise GroundTruthError(f"cannot read ground truth {path}: {e} (expected an .npz, see "
                               "stac_jax/ground_truth.py)") from None
    _check_arrays(path, arrays)
    try:
        meta = json.loads(str(arrays["meta"]))
    except json.JSONDecodeError as e:
        raise GroundTruthError(f"ground truth {path}: its meta is not JSON: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise GroundTruthError(f"ground truth {path}: meta says {meta!r}, expected format {FORMAT!r} version "
                               f"{VERSION}")
    names = tuple(str(n) for n in arrays["names"]) if "names" in arrays else None
    return GroundTruth(arrays["depth"].astype(np.float32), arrays["intrinsic"].astype(np.float64),
                       arrays["extrinsic"].astype(np.float64), names, meta, path)


def _check_arrays(path: str, arrays: dict) -> None:
    missing = [k for k in (*_ARRAYS, "meta") if k not in arrays]
    if missing:
        raise GroundTruthError(f"ground truth {path} lacks {', '.join(missing)} (it has "
                               f"{', '.join(sorted(arrays)) or 'nothing'})")
    depth = arrays["depth"]
    if depth.ndim != 3:
        raise GroundTruthError(f"ground truth {path}: depth must be [S, H, W], got shape {depth.shape}")
    s = depth.shape[0]
    want = {"intrinsic": (s, 3, 3), "extrinsic": (s, 3, 4), "camera_to_world": (s, 4, 4)}
    for key, shape in want.items():
        if arrays[key].shape != shape:
            raise GroundTruthError(f"ground truth {path}: {key} must be {list(shape)} for its {s} depth maps, got "
                                   f"{list(arrays[key].shape)}")
    if "names" in arrays and arrays["names"].shape != (s,):
        raise GroundTruthError(f"ground truth {path}: names must hold {s} entries, got shape "
                               f"{arrays['names'].shape}")
    for key in _ARRAYS:
        if not np.issubdtype(arrays[key].dtype, np.floating):
            raise GroundTruthError(f"ground truth {path}: {key} must be floating point, got {arrays[key].dtype}")
        if key != "depth" and not np.all(np.isfinite(arrays[key])):
            raise GroundTruthError(f"ground truth {path}: {key} has non-finite values")
    if np.any(np.nan_to_num(depth, nan=0.0) < 0):
        raise GroundTruthError(f"ground truth {path}: depth has negative values")
    inverse = camera_to_world(arrays["extrinsic"].astype(np.float64))
    if not np.allclose(inverse, arrays["camera_to_world"], atol=1e-3):
        raise GroundTruthError(f"ground truth {path}: camera_to_world is not the inverse of extrinsic "
                               "(world-to-camera)")


def find_ground_truth(inputs) -> str | None:
    """The `ground_truth.npz` of a folder input, if it has one (the bundled sample does)."""
    if isinstance(inputs, (str, os.PathLike)) and os.path.isdir(inputs):
        path = os.path.join(os.fspath(inputs), FILE_NAME)
        return path if os.path.isfile(path) else None
    return None


def match_frames(gt: GroundTruth, source, total: int) -> GroundTruth:
    """The entries of the frames `source` selected (`--start/--stride/--max-frames`), after checking that the
    file describes these frames: one entry per input frame (`total`, before selection), the same image names
    when it has them, and the frame size the model sees."""
    if gt.frames != total:
        raise GroundTruthError(f"ground truth {gt.path} has {gt.frames} frames but the input has {total} "
                               f"(before --start/--stride/--max-frames): it must hold one entry per input frame")
    if gt.names is not None and source.kind == "images":
        for i, f in zip(source.frame_ids, source.files):
            if os.path.basename(f) != gt.names[i]:
                raise GroundTruthError(f"ground truth {gt.path} does not match the frames: input frame {i} is "
                                       f"{os.path.basename(f)}, the ground truth's is {gt.names[i]}")
    if (gt.height, gt.width) != (source.height, source.width):
        raise GroundTruthError(f"ground truth {gt.path} is for {gt.height}x{gt.width} frames, but the model sees "
                               f"these at {source.height}x{source.width}: give depth and intrinsics at that size")
    return gt.select(source.frame_ids)


# -- the error -------------------------------------------------------------------------------------------------


def _depth_error(gt: GroundTruth, pred_depth: np.ndarray) -> dict:
    pred = np.asarray(pred_depth, np.float64)
    ok = gt.valid & np.isfinite(pred)
    m = depth_metrics(np.where(ok, pred, 1.0), np.where(ok, gt.depth, 0.0), DEPTH_EVAL)
    return {"abs_rel": m.abs_rel, "delta_125": m.delta_125, "rmse_m": m.rmse, "scale": m.scale,
            "pixels": m.valid_pixels, "pixels_non_finite": int(np.sum(gt.valid & ~np.isfinite(pred)))}


def _camera_error(gt: GroundTruth, pred_extrinsic: np.ndarray) -> dict:
    gt_c2w = gt.camera_to_world
    centres = gt_c2w[:, :3, 3]
    length = float(np.sum(np.linalg.norm(np.diff(centres, axis=0), axis=1)))
    # the ATE of a prediction without motion (every centre at one point; Sim(3) puts it at the GT centroid)
    static = float(np.sqrt(np.mean(np.sum((centres - centres.mean(axis=0)) ** 2, axis=1))))
    out = {"path_length_m": length, "ate_no_motion_m": static}
    if gt.frames < 3:
        return {**out, "skipped": f"needs at least 3 frames, got {gt.frames}"}
    pred_c2w = camera_to_world(pred_extrinsic)
    if not np.all(np.isfinite(pred_c2w)):
        return {**out, "skipped": "the predicted poses are not finite"}
    try:
        m = pose_metrics(gt_c2w, pred_c2w)
        out.update(ate_m=m.ate, rpe_trans_m=m.rpe_trans, rpe_rot_deg=m.rpe_rot)
    except ValueError:  # predicted centres (nearly) coincide: the best Sim(3) shrinks them to the GT centroid
        out.update(ate_m=static, rpe_trans_m=float("nan"), rpe_rot_deg=float("nan"), degenerate=True)
    out["ate_percent"] = 100.0 * out["ate_m"] / length if length > 0 else float("nan")
    return out


def _points_error(gt: GroundTruth, pred_points: np.ndarray) -> dict:
    pred = np.asarray(pred_points)
    s, h, w = gt.depth.shape
    k = max(1, math.ceil(math.sqrt(s * h * w / MAX_CLOUD_POINTS)))  # pixel stride of the subsample
    valid = (gt.valid & np.isfinite(pred).all(axis=-1))[:, ::k, ::k]
    if not valid.any():
        return {"skipped": "no pixel with both a valid ground truth and a finite prediction"}
    window = min(valid.shape[1], valid.shape[2]) // 2 * 2
    try:
        m = recon_metrics(gt.world_points()[:, ::k, ::k], valid, gt.camera_to_world[0], pred[:, ::k, ::k],
                          ReconEvalConfig(window=window))
    except ValueError as e:
        return {"skipped": str(e)}
    return {"acc_m": m.acc, "comp_m": m.comp, "nc": m.nc, "points": m.num_points, "pixel_stride": k}


def score(gt: GroundTruth, pred_depth, pred_points, pred_extrinsic) -> dict:
    """The error of a prediction ([S, H, W] depth, [S, H, W, 3] world points, [S, 3, 4] world-to-camera) against
    the ground truth of the same S frames. JSON-ready."""
    pred_depth, pred_points = np.asarray(pred_depth), np.asarray(pred_points)
    if pred_depth.shape != gt.depth.shape or pred_points.shape != gt.depth.shape + (3,):
        raise GroundTruthError(f"prediction {pred_depth.shape} / {pred_points.shape} does not match the ground "
                               f"truth {gt.depth.shape}")
    return {"file": gt.path, "frames": gt.frames, "depth": _depth_error(gt, pred_depth),
            "camera": _camera_error(gt, np.asarray(pred_extrinsic)), "points": _points_error(gt, pred_points)}


def report_lines(err: dict) -> list[str]:
    """The printed form of `score`'s dict."""
    d, c, p = err["depth"], err["camera"], err["points"]
    lines = [f"error against the ground truth ({err['file']}, {err['frames']} frames):"]
    extra = f", {d['pixels_non_finite']} pixels non-finite" if d["pixels_non_finite"] else ""
    lines.append(f"  depth   AbsRel {d['abs_rel']:.3f}  delta<1.25 {d['delta_125']:.3f}  RMSE {d['rmse_m']:.3f} m "
                 f"(one scale for the whole sequence{extra})")
    if "skipped" in c:
        lines.append(f"  camera  not scored: {c['skipped']}")
    else:
        note = "; the predicted centres coincide" if c.get("degenerate") else ""
        lines.append(f"  camera  ATE {c['ate_m']:.3f} m = {c['ate_percent']:.1f}% of the {c['path_length_m']:.2f} m "
                     f"path  RPE {c['rpe_trans_m']:.3f} m / {c['rpe_rot_deg']:.2f} deg per frame "
                     f"(Sim(3)-aligned{note}; no motion would score {c['ate_no_motion_m']:.3f} m)")
    if "skipped" in p:
        lines.append(f"  points  not scored: {p['skipped']}")
    else:
        source = POINT_SOURCE_NAMES[p.get("source", "head")]
        lines.append(f"  points  Acc {p['acc_m']:.3f} m  Comp {p['comp_m']:.3f} m  NC {p['nc']:.3f} "
                     f"({source}, median-scaled + ICP, {p['points']} points)")
    return lines
