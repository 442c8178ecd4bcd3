"""Is the camera head what fails? Train only the camera head on a trained trunk (issue 8 diagnostics).

    PYTHONPATH=bench:. python bench/train_camera_head_pilot.py --checkpoint runs/x/final --steps 600

`bench/train_pose_probe.py` can find the pose in the last aggregator layer's camera token of a model whose camera
head still predicts a constant (docs/TRAINING.md, session 16). This trains the camera head alone on that frozen
trunk (the gradient flows through the head only; aggregator, depth and point heads unchanged) with the usual
camera loss, on fresh training sequences, in two variants from the same trunk:

* `kept`: the checkpoint's own camera head, trained on;
* `fresh`: a freshly initialised camera head (`train.loop.init_params`, seed `--init-seed`).

Each is scored on held-out sequences against the image-blind constants, before and after. A head that learns
here while the full training kept it constant means the trunk was not the limit. Writes --out (JSON), prints it.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import stac_jax
from stac_jax.attention import AttentionImpl
from stac_jax.eval.synthetic.scene import TexturePattern
from stac_jax.eval.synthetic.training import Split
from stac_jax.model.vggt import CausalVGGT
from stac_jax.train.data import DataConfig, make_batch, to_device
from stac_jax.train.forward import causal_forward
from stac_jax.train.losses import LossConfig, camera_loss
from stac_jax.train.loop import init_params
from stac_jax.train.optim import OptimConfig, make_optimizer
from train_camera_overfit import const_baseline  # bench/ is on sys.path when this script runs

VARIANTS = ("kept", "fresh")


def make_fns(model: CausalVGGT, trunk_params, loss_cfg: LossConfig, optimizer):
    """(jitted step over the camera head's params, jitted held-out scorer) with everything else frozen."""
    def forward(head, images):
        return causal_forward(model, {**trunk_params, "camera_head": head}, images, 1)

    def loss_fn(head, batch):
        cam = camera_loss(forward(head, batch.images).pose_iters, batch.pose_enc, loss_cfg)
        return cam["camera"], cam

    @jax.jit
    def step(head, opt_state, batch):
        (_, cam), grads = jax.value_and_grad(loss_fn, has_aux=True)(head, batch)
        updates, opt_state = optimizer.update(grads, opt_state, head)
        return jax.tree.map(lambda p, u: p + u, head, updates), opt_state, cam

    @jax.jit
    def score(head, batch):
        out = forward(head, batch.images)
        cam = camera_loss(out.pose_iters, batch.pose_enc, loss_cfg)
        return cam["T"], cam["R"], out.pose_enc

    return step, score


def heldout_scores(score, head, batches) -> dict:
    rows, poses = [], []
    for batch in batches:
        t, r, pose = score(head, batch)
        rows.append([float(t), float(r)])
        poses.append(np.asarray(pose[0]))
    mean, poses = np.mean(rows, axis=0), np.stack(poses)
    return {"T": float(mean[0]), "R": float(mean[1]),
            "pred_T_std_across_sequences": float(np.mean(np.std(poses[:, 1:, :3], axis=0)))}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--max-step-deg", type=float, default=30.0)
    ap.add_argument("--texture", default="noise", choices=[t.value for t in TexturePattern])
    ap.add_argument("--heldout", type=int, default=48)
    ap.add_argument("--data-seed", type=int, default=7,
                    help="which block of the training split the walk goes through (0-19: train.data.DATA_SEEDS)")
    ap.add_argument("--init-seed", type=int, default=3)
    ap.add_argument("--out", default="bench/out/train_camera_head_pilot.json")
    args = ap.parse_args()
    loaded = stac_jax.load(args.checkpoint)
    cfg = loaded.config
    data = DataConfig(frames=args.frames, height=cfg.img_size, width=cfg.img_size, max_step_deg=args.max_step_deg,
                      texture=TexturePattern(args.texture), seed=args.data_seed)
    heldout = [to_device(make_batch(data, i, Split.HELD_OUT)) for i in range(args.heldout)]
    poses = np.stack([np.asarray(b.pose_enc[0]) for b in heldout])
    model = CausalVGGT(cfg, jnp.float32, attention=AttentionImpl.XLA_DENSE)
    params = jax.tree.map(jnp.asarray, loaded.params)
    loss_cfg = LossConfig()
    optimizer = make_optimizer(OptimConfig(lr=args.lr, warmup_steps=20), args.steps)
    step, score = make_fns(model, params, loss_cfg, optimizer)
    result = {"args": vars(args), "constant_baseline_heldout": const_baseline(poses), "runs": []}
    print("held-out constants", result["constant_baseline_heldout"], flush=True)
    for variant in args.variants:
        head = params["camera_head"] if variant == "kept" else init_params(cfg, args.init_seed)["camera_head"]
        before = heldout_scores(score, head, heldout)
        opt_state = optimizer.init(head)
        start, log = time.perf_counter(), []
        for i in range(args.steps):
            head, opt_state, cam = step(head, opt_state, to_device(make_batch(data, i)))
            log.append({"T": float(cam["T"]), "R": float(cam["R"])})
            if (i + 1) % 100 == 0:
                tail = {k: round(float(np.median([r[k] for r in log[-100:]])), 4) for k in log[-1]}
                print(f"{variant} step {i + 1} {tail} {time.perf_counter() - start:.0f} s", flush=True)
        run = {"variant": variant, "train_seconds": time.perf_counter() - start, "heldout_before": before,
               "heldout_after": heldout_scores(score, head, heldout),
               "train_last100": {k: float(np.median([r[k] for r in log[-100:]])) for k in log[-1]}}
        print(json.dumps(run), flush=True)
        result["runs"].append(run)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
