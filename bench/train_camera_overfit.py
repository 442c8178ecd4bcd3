"""Can the camera head fit poses at all? Train on a fixed cycle of N sequences and compare the camera loss terms on
those sequences with the best image-blind constants (frame 0 exact, one median for every later frame).

    PYTHONPATH=. python bench/train_camera_overfit.py --size tiny --frames 4 --res 56 --sequences 8 --steps 600

A model whose camera loss on its own training set stays at the constant baseline cannot read pose from the
images at all (a structural problem); one that fits them but not held-out sequences needs more data / steps.
Prints the loss terms every 100 steps and saves bench/out/train_camera_overfit.json.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import jax.numpy as jnp
import numpy as np

from stac_jax.train.data import Batch, DataConfig, make_batch, to_device
from stac_jax.train.loop import TrainConfig, fresh_state, train_step_for
from stac_jax.train.losses import LossConfig
from stac_jax.train.optim import OptimConfig
from stac_jax.train.sizes import ModelSize


def const_baseline(poses):
    """poses [N, S, 9] -> L1 of the image-blind constants for T, R, FL."""
    g = np.median(poses[:, 1:].reshape(-1, 9), axis=0)
    t = np.concatenate([np.abs(poses[:, :1, :3]).ravel(), np.abs(poses[:, 1:, :3] - g[:3]).ravel()]).mean()
    r = np.concatenate([np.abs(poses[:, :1, 3:7] - [0, 0, 0, 1]).ravel(), np.abs(poses[:, 1:, 3:7] - g[3:7]).ravel()]).mean()
    f = np.abs(poses[..., 7:] - np.median(poses[..., 7:])).mean()
    return {"T": float(t), "R": float(r), "FL": float(f)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="tiny")
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--res", type=int, default=56)
    ap.add_argument("--sequences", type=int, default=8)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--camera-only", action="store_true", help="depth and point loss weights 0")
    ap.add_argument("--out", default="bench/out/train_camera_overfit.json")
    args = ap.parse_args()
    data = DataConfig(batch=1, frames=args.frames, height=args.res, width=args.res)
    loss = LossConfig(depth_weight=0.0, point_weight=0.0) if args.camera_only else LossConfig()
    cfg = TrainConfig(size=ModelSize(args.size), data=data, loss=loss, steps=args.steps,
                      optim=OptimConfig(lr=args.lr, warmup_steps=20))
    _, step = train_step_for(cfg)
    params, opt = fresh_state(cfg)
    batches = [to_device(make_batch(data, i)) for i in range(args.sequences)]
    base = const_baseline(np.stack([np.asarray(b.pose_enc[0]) for b in batches]))
    print("constant baseline on these sequences", base, flush=True)
    hist, t0 = [], time.perf_counter()
    window = []
    for i in range(args.steps):
        params, opt, m = step(params, opt, batches[i % args.sequences])
        window.append({k: float(m[f"camera_{k}"]) for k in ("T", "R", "FL")})
        if (i + 1) % 100 == 0:
            mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
            hist.append({"step": i + 1, **mean})
            print(i + 1, {k: round(v, 4) for k, v in mean.items()}, f"{time.perf_counter() - t0:.0f} s", flush=True)
            window = []
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"args": vars(args), "baseline": base, "history": hist}, f, indent=1)


if __name__ == "__main__":
    main()
