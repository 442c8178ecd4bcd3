"""Which output makes the better point cloud: the point head, or the depth map unprojected with the predicted camera?

    PYTHONPATH=. python bench/points_source.py [--checkpoint DIR] [--frames DIR] [--out bench/out/points_source.json]
    PYTHONPATH=. python bench/points_source.py --heldout 24     # bench/heldout_quality.py's 24 held-out sequences

Streams the frames (default: the bundled sample, which has a `ground_truth.npz`) with the default job's cache (STAC,
4-frame chunks) and scores two point clouds of the same run against the ground truth with `ground_truth.score`
(median scale + ICP, the README's protocol): the point head's `world_points`, and each frame's depth unprojected
with its predicted intrinsics and extrinsics (`model.geometry.unproject_depth`; VGGT's demo offers both and
defaults to the depth branch). `stac-jax reconstruct` exports the point head's cloud; this says what the other one
would score. `--heldout N` scores bench/heldout_quality.py's first N held-out sequences (16 frames each) instead of
the frames folder, and reports the means. Writes the JSON to --out and prints it.
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np

import heldout_quality as hq  # bench/ is on sys.path when this script runs
import stac_jax
from stac_jax.cli import DEMO_CHECKPOINT, DEMO_FRAMES
from stac_jax.eval.synthetic.training import make_sequence
from stac_jax.ground_truth import FILE_NAME, load_ground_truth, score
from stac_jax.io import list_images, read_rgb
from stac_jax.model.geometry import unproject_depth


def stream(model, images) -> dict[str, np.ndarray]:
    """depth [S, H, W], world_points [S, H, W, 3], extrinsic [S, 3, 4], intrinsic [S, 3, 3] of the default job."""
    results = list(stac_jax.stream(list(images), model, stac_jax.CacheConfig.stac(), 4))
    fields = ("depth", "world_points", "extrinsic", "intrinsic")
    return {f: np.stack([np.asarray(getattr(r, f)) for r in results]) for f in fields}


def depth_points(pred: dict[str, np.ndarray]) -> np.ndarray:
    """Each frame's depth map unprojected with its own predicted camera: [S, H, W, 3] in the first camera's frame."""
    intrinsic = pred["intrinsic"]
    if not np.all(np.isfinite(intrinsic)) or np.any(intrinsic[:, [0, 1], [0, 1]] <= 0):
        raise ValueError("the model predicted a non-finite or non-positive focal length; the depth branch needs one")
    return np.stack([unproject_depth(d, e, k) for d, e, k in zip(pred["depth"], pred["extrinsic"], intrinsic)])


def score_both(truth, pred: dict[str, np.ndarray]) -> dict:
    """The point error of the point head's cloud and of the depth branch's, for one sequence."""
    return {name: score(truth, pred["depth"], points, pred["extrinsic"])["points"]
            for name, points in (("point_head", pred["world_points"]), ("depth_and_camera", depth_points(pred)))}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=DEMO_CHECKPOINT)
    ap.add_argument("--frames", default=DEMO_FRAMES, help=f"a folder of frames with its {FILE_NAME}")
    ap.add_argument("--heldout", type=int, default=0, help="score this many held-out sequences instead")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "points_source.json"))
    args = ap.parse_args(argv)
    model = stac_jax.load(args.checkpoint)
    result = {"checkpoint": os.path.abspath(args.checkpoint), "cache": "stac", "chunk": 4,
              "protocol": "ground_truth.score: median scale + ICP"}
    if args.heldout:
        size = model.config.img_size
        per_seq = []
        for i in range(args.heldout):
            seq = make_sequence(hq.FIRST_SEED + i, 16, size, size)
            per_seq.append({"seed": hq.FIRST_SEED + i, **score_both(hq._truth(seq), stream(model, seq.images))})
        result["sequences"] = per_seq
        for name in ("point_head", "depth_and_camera"):
            result[name] = {k: float(np.mean([s[name][k] for s in per_seq])) for k in ("acc_m", "comp_m", "nc")}
            result[name]["points"] = f"mean of {len(per_seq)} sequences"
    else:
        truth = load_ground_truth(os.path.join(args.frames, FILE_NAME))
        images = [read_rgb(path) for path in list_images(args.frames)]
        result["frames"] = os.path.abspath(args.frames)
        result.update(score_both(truth, stream(model, images)))
    result["acc_ratio_depth_over_head"] = result["depth_and_camera"]["acc_m"] / result["point_head"]["acc_m"]
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    for name in ("point_head", "depth_and_camera"):
        p = result[name]
        count = f"{p['points']} points" if isinstance(p["points"], int) else p["points"]
        print(f"{name:17s} Acc {p['acc_m']:.3f} m  Comp {p['comp_m']:.3f} m  NC {p['nc']:.3f}  ({count})")
    print(f"Acc depth+camera / point head = {result['acc_ratio_depth_over_head']:.3f}; wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
