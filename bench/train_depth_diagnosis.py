"""Where a trained model's depth error comes from, on held-out synthetic sequences (issue 8 diagnostics).

    PYTHONPATH=. python bench/train_depth_diagnosis.py [--checkpoint DIR ...] [--sequences 12] [--frames 16]

For each checkpoint, full cache, chunk 1, the held-out seeds of bench/heldout_quality.py:

* depth AbsRel by frame index, with the sequence's one L1 scale (the issue's metric) and with each frame's own
  scale: is the error in the per-frame scale (drift) or in the shape of each depth map, and does it grow past
  the training sequences' length?
* AbsRel (own scale) at GT depth edges (|Δ log depth| > 0.05 to a neighbour, dilated 3 px) and elsewhere;
* the image-blind baseline: one constant depth map (the per-pixel geometric mean over 200 training sequences),
  scaled per frame: what a model that ignores the image scores;
* the predicted horizontal FoV against the true one (mean absolute error, correlation).

Writes bench/out/train_depth_diagnosis.json.
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np
from scipy import ndimage

import stac_jax
from stac_jax.cli import DEMO_CHECKPOINT
from stac_jax.eval.depth_metrics import fit_scale_l1
from stac_jax.eval.synthetic.training import HELD_OUT_START, Split, make_sequence
from stac_jax.train.data import DataConfig, make_batch

FIRST_SEED = HELD_OUT_START + 2000  # bench/heldout_quality.py's sequences


def _abs_rel(pred, gt):
    return float(np.mean(np.abs(pred - gt) / gt))


def constant_depth_map(size: int, sequences: int = 200) -> np.ndarray:
    """[H, W] per-pixel geometric mean of the normalised training depth maps (an image-blind predictor)."""
    data = DataConfig(frames=4, height=size, width=size, max_step_deg=15.0)
    log_sum, count = np.zeros((size, size)), np.zeros((size, size))
    for step in range(sequences):
        b = make_batch(data, step, Split.TRAIN)
        log_sum += np.where(b.valid[0], np.log(np.maximum(b.depth[0], 1e-6)), 0.0).sum(0)
        count += b.valid[0].sum(0)
    return np.exp(log_sum / np.maximum(count, 1))


def diagnose(model, seeds, frames: int, size: int, constant: np.ndarray) -> dict:
    by_frame_seq, by_frame_own, edge, flat, blind, fov = [], [], [0.0, 0], [0.0, 0], [], []
    for seed in seeds:
        seq = make_sequence(seed, frames, size, size)
        out = list(stac_jax.stream(list(seq.images), model, stac_jax.CacheConfig.full(frames), 1))
        pred = np.stack([np.asarray(r.depth) for r in out]).astype(np.float64).reshape(frames, size, size)
        focal = np.array([float(np.asarray(r.intrinsic)[0, 0]) for r in out])
        gt = seq.depth.astype(np.float64)
        valid = seq.valid & (gt > 0)
        seq_scale = fit_scale_l1(pred[valid], gt[valid])
        row_seq, row_own = [], []
        for k in range(frames):
            p, g = pred[k][valid[k]], gt[k][valid[k]]
            own = fit_scale_l1(p, g)
            row_seq.append(_abs_rel(seq_scale * p, g))
            row_own.append(_abs_rel(own * p, g))
            rel = np.abs(own * pred[k] - gt[k]) / np.maximum(gt[k], 1e-9)
            log_gt = np.log(np.maximum(gt[k], 1e-3))
            jump = np.maximum(np.abs(np.diff(log_gt, axis=0, prepend=log_gt[:1])),
                              np.abs(np.diff(log_gt, axis=1, prepend=log_gt[:, :1])))
            at_edge = ndimage.binary_dilation(jump > 0.05, iterations=3)
            for acc, mask in ((edge, valid[k] & at_edge), (flat, valid[k] & ~at_edge)):
                acc[0] += float(rel[mask].sum())
                acc[1] += int(mask.sum())
            c = constant[valid[k]]
            blind.append(_abs_rel(fit_scale_l1(c, g) * c, g))
        by_frame_seq.append(row_seq)
        by_frame_own.append(row_own)
        true_fov = 2 * np.degrees(np.arctan(size / 2 / seq.intrinsic[0][0, 0]))
        fov.append((true_fov, float(np.mean(2 * np.degrees(np.arctan(size / 2 / focal))))))
    fov = np.array(fov)
    return {"abs_rel_by_frame_sequence_scale": np.mean(by_frame_seq, 0).tolist(),
            "abs_rel_by_frame_own_scale": np.mean(by_frame_own, 0).tolist(),
            "abs_rel_sequence_scale": float(np.mean(by_frame_seq)), "abs_rel_own_scale": float(np.mean(by_frame_own)),
            "abs_rel_own_scale_at_edges": edge[0] / max(edge[1], 1), "abs_rel_own_scale_off_edges": flat[0] / max(flat[1], 1),
            "edge_pixel_fraction": edge[1] / max(edge[1] + flat[1], 1),
            "abs_rel_constant_map_own_scale": float(np.mean(blind)),
            "fov_true_deg": fov[:, 0].tolist(), "fov_pred_deg": fov[:, 1].tolist(),
            "fov_mae_deg": float(np.mean(np.abs(fov[:, 0] - fov[:, 1]))),
            "fov_pred_std_deg": float(np.std(fov[:, 1])),
            "fov_corr": float(np.corrcoef(fov[:, 0], fov[:, 1])[0, 1]) if np.std(fov[:, 1]) > 0 else float("nan")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", action="append", default=None, help="stac_jax checkpoint (repeatable)")
    ap.add_argument("--sequences", type=int, default=12)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--out", default="bench/out/train_depth_diagnosis.json")
    args = ap.parse_args()
    checkpoints = args.checkpoint or [DEMO_CHECKPOINT]
    seeds = [FIRST_SEED + i for i in range(args.sequences)]
    results = {}
    constant = None
    for path in checkpoints:
        model = stac_jax.load(path)
        size = model.config.img_size
        if constant is None:
            constant = constant_depth_map(size)
        results[str(path)] = diagnose(model, seeds, args.frames, size, constant)
        r = results[str(path)]
        print(f"{path}: AbsRel {r['abs_rel_sequence_scale']:.3f} (sequence scale), {r['abs_rel_own_scale']:.3f} "
              f"(each frame's scale); at edges {r['abs_rel_own_scale_at_edges']:.3f}, off edges "
              f"{r['abs_rel_own_scale_off_edges']:.3f} ({100 * r['edge_pixel_fraction']:.0f}% of pixels); "
              f"constant map {r['abs_rel_constant_map_own_scale']:.3f}; FoV error {r['fov_mae_deg']:.1f} deg, "
              f"prediction std {r['fov_pred_std_deg']:.2f} deg, corr {r['fov_corr']:.2f}", flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"seeds": seeds, "frames": args.frames, "cache": "full, chunk 1", "results": results}, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
