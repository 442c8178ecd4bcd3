"""What a trained model's camera head predicts on held-out training-distribution sequences, against baselines.

    PYTHONPATH=. python bench/train_camera_diagnosis.py --checkpoint stac_jax/assets/synthetic_model --sequences 24

For each held-out sequence (data.py's normalisation: first camera = identity, mean point distance 1) the training
forward's pose encoding is compared with the ground truth, per frame index: the L1 of translation and quaternion
(the loss's terms), the same L1 of the best constant per frame index (the median over the sequences: a model
that ignores the images) and of one constant for every frame (a model that does not know the frame index
either: there is no temporal position), the correlation of predicted and true translation components across sequences, and the
spread (std over sequences) of the predictions against that of the targets. Also the gradient norm of each loss
term (camera T / R / FoV, depth, points) with respect to the camera head's and the aggregator's params, on one
batch: whether the translation signal is tiny. Saves bench/out/train_camera_diagnosis.json.
"""
from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

import stac_jax
from stac_jax.attention import AttentionImpl
from stac_jax.eval.synthetic.training import Split
from stac_jax.model.vggt import CausalVGGT
from stac_jax.train.data import Batch, DataConfig, make_batch, to_device
from stac_jax.train.forward import causal_forward
from stac_jax.train.losses import LossConfig, total_loss


def rot_deg(qa, qb):
    qa = qa / np.linalg.norm(qa, axis=-1, keepdims=True)
    qb = qb / np.linalg.norm(qb, axis=-1, keepdims=True)
    return np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(qa * qb, -1)), 0, 1)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default="stac_jax/assets/synthetic_model")
    ap.add_argument("--sequences", type=int, default=24)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--size", type=int, default=112)
    ap.add_argument("--max-step-deg", type=float, default=60.0,
                    help="largest camera step per frame of the held-out sequences (as stac_jax.train's flag)")
    ap.add_argument("--out", default="bench/out/train_camera_diagnosis.json")
    args = ap.parse_args()
    m = stac_jax.load(args.checkpoint)
    model = CausalVGGT(m.config, attention=AttentionImpl.XLA_DENSE)
    data = DataConfig(batch=1, frames=args.frames, height=args.size, width=args.size,
                      max_step_deg=args.max_step_deg)
    fwd = jax.jit(lambda p, x: causal_forward(model, p, x, 1).pose_enc)
    pred, gt = [], []
    for i in range(args.sequences):
        b = make_batch(data, i, Split.HELD_OUT)
        pred.append(np.asarray(fwd(m.params, jnp.asarray(b.images)))[0])
        gt.append(b.pose_enc[0])
    pred, gt = np.stack(pred), np.stack(gt)  # [N, S, 9]
    med = np.median(gt, axis=0, keepdims=True)
    glob = np.median(gt[:, 1:].reshape(-1, 9), axis=0)  # one constant for every frame > 0 (no frame index)
    res = {"checkpoint": args.checkpoint, "sequences": args.sequences, "frames": args.frames, "per_frame": []}
    for f in range(1, args.frames):
        pt, gtt = pred[:, f, :3], gt[:, f, :3]
        corr = [float(np.corrcoef(pt[:, c], gtt[:, c])[0, 1]) for c in range(3)]
        res["per_frame"].append({
            "frame": f, "T_l1_model": float(np.abs(pt - gtt).mean()), "T_l1_const": float(np.abs(med[0, f, :3] - gtt).mean()),
            "T_l1_zero": float(np.abs(gtt).mean()), "T_l1_global_const": float(np.abs(glob[:3] - gtt).mean()),
            "T_corr_xyz": corr,
            "T_pred_std": float(pt.std(0).mean()), "T_gt_std": float(gtt.std(0).mean()),
            "R_l1_model": float(np.abs(pred[:, f, 3:7] - gt[:, f, 3:7]).mean()),
            "R_l1_const": float(np.abs(med[0, f, 3:7] - gt[:, f, 3:7]).mean()),
            "R_deg_model": float(rot_deg(pred[:, f, 3:7], gt[:, f, 3:7]).mean()),
            "R_deg_const": float(rot_deg(np.broadcast_to(med[0, f, 3:7], gt[:, f, 3:7].shape), gt[:, f, 3:7]).mean()),
            "R_deg_identity": float(rot_deg(np.broadcast_to([0, 0, 0, 1.0], gt[:, f, 3:7].shape), gt[:, f, 3:7]).mean()),
        })
        print(json.dumps({k: (np.round(v, 3).tolist() if isinstance(v, list) else round(v, 3))
                          for k, v in res["per_frame"][-1].items()}), flush=True)
    # gradient norm of each loss term w.r.t. the camera head and the aggregator
    b = to_device(make_batch(data, 0, Split.HELD_OUT))
    cfg = LossConfig()

    def term(params, name):
        _, parts = total_loss(causal_forward(model, params, b.images, 1), b, cfg)
        if name == "depth":
            return parts["depth_conf"] + parts["depth_reg"] + parts["depth_grad"]
        if name == "points":
            return parts["point_conf"] + parts["point_reg"] + parts["point_grad"]
        return cfg.camera_weight * parts[name]

    names = ("camera_T", "camera_R", "camera_FL", "depth", "points")

    def norms(params):  # one program: every term's gradient norm per top-level module
        out = {}
        for name in names:
            g = jax.grad(lambda p: term(p, name))(params)
            out[name] = {k: jnp.sqrt(sum(jnp.sum(x * x) for x in jax.tree.leaves(g[k]))) for k in g}
        return out

    grads = jax.tree.map(float, jax.jit(norms)(m.params))
    for name in names:
        print(name, {k: round(v, 4) for k, v in grads[name].items()}, flush=True)
    res["grad_norms"] = grads
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(res, f, indent=1)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
