"""Can the relative pose of two synthetic frames be read from their pixels at all? A classical check per texture.

    PYTHONPATH=. python bench/texture_matchability.py --sequences 12     # needs opencv-python-headless

For held-out sequences of the training generator (`make_sequence`, 112×112, 8 frames, steps <= 30°) and each
texture pattern (`TexturePattern`), SIFT features (on the 2× upsampled grey frame), Lowe's ratio test and
PnP-RANSAC with the **ground-truth** depth of the earlier frame: for each consecutive pair, the RANSAC inliers and
the error of the recovered relative rotation (degrees) and translation (in the room's metres, against the true
step's length). Nothing here is learnt: it says whether the frames hold the correspondences that a pose is read
from, which the trained model has to find too. Writes --out (JSON) and prints it.
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np

from stac_jax.eval.synthetic.scene import TexturePattern
from stac_jax.eval.synthetic.training import HELD_OUT_START, make_sequence


def relative_pose_errors(seq, cv2) -> list[dict]:
    """Per consecutive pair (t-1, t): inliers, rotation error (deg), translation error and the true step (m)."""
    sift, matcher = cv2.SIFT_create(nfeatures=2000, contrastThreshold=0.01), cv2.BFMatcher()
    size = seq.images.shape[1]

    def features(image):
        grey = cv2.cvtColor(np.round(image * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
        keys, desc = sift.detectAndCompute(cv2.resize(grey, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC), None)
        return np.array([k.pt for k in keys], np.float64).reshape(-1, 2) / 2, desc

    feats = [features(image) for image in seq.images]
    out = []
    for t in range(1, len(seq.images)):
        (pts0, desc0), (pts1, desc1) = feats[t - 1], feats[t]
        pairs = [m for m, n in matcher.knnMatch(desc1, desc0, k=2) if m.distance < 0.8 * n.distance] \
            if desc0 is not None and desc1 is not None and len(desc0) > 1 else []
        w2c = [np.vstack([seq.extrinsic[i], [0, 0, 0, 1]]).astype(np.float64) for i in (t - 1, t)]
        truth = w2c[1] @ np.linalg.inv(w2c[0])
        row = {"pair": t, "matches": len(pairs), "inliers": 0, "rot_err_deg": 180.0,
               "trans_err": float("nan"), "true_step": float(np.linalg.norm(truth[:3, 3]))}
        if len(pairs) >= 6:
            query = pts1[[m.queryIdx for m in pairs]]
            ref = pts0[[m.trainIdx for m in pairs]]
            pix = np.clip(np.round(ref).astype(int), 0, size - 1)
            depth = np.where(seq.valid[t - 1], seq.depth[t - 1], 0.0)[pix[:, 1], pix[:, 0]]
            keep = depth > 0
            rays = (np.linalg.inv(seq.intrinsic[t - 1]) @ np.c_[ref, np.ones(len(ref))].T).T
            ok, rvec, tvec, inliers = cv2.solvePnPRansac((rays * depth[:, None])[keep], query[keep],
                                                         seq.intrinsic[t].astype(np.float64), None,
                                                         reprojectionError=2.0, iterationsCount=500)
            if ok and inliers is not None:
                rot = cv2.Rodrigues(rvec)[0]
                cos = np.clip((np.trace(rot.T @ truth[:3, :3]) - 1) / 2, -1, 1)
                row.update(inliers=int(len(inliers)), rot_err_deg=float(np.degrees(np.arccos(cos))),
                           trans_err=float(np.linalg.norm(tvec[:, 0] - truth[:3, 3])))
        out.append(row)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sequences", type=int, default=12)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--res", type=int, default=112)
    ap.add_argument("--max-step-deg", type=float, default=30.0)
    ap.add_argument("--out", default="bench/out/texture_matchability.json")
    args = ap.parse_args()
    try:
        import cv2
    except ImportError:
        raise SystemExit("this check needs OpenCV: pip install opencv-python-headless") from None
    result = {"args": vars(args), "patterns": {}}
    for pattern in TexturePattern:
        rows = [row for i in range(args.sequences) for row in relative_pose_errors(
            make_sequence(HELD_OUT_START + 3000 + i, args.frames, args.res, args.res, args.max_step_deg, pattern),
            cv2)]
        rot = np.array([r["rot_err_deg"] for r in rows])
        result["patterns"][pattern.value] = {
            "pairs": len(rows), "median_inliers": float(np.median([r["inliers"] for r in rows])),
            "median_rot_err_deg": float(np.median(rot)), "pairs_within_2deg": float(np.mean(rot < 2.0)),
            "median_trans_err_over_step": float(np.nanmedian([r["trans_err"] / r["true_step"] for r in rows])),
            "pairs_list": rows}
        summary = {k: v for k, v in result["patterns"][pattern.value].items() if k != "pairs_list"}
        print(pattern.value, summary, flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
