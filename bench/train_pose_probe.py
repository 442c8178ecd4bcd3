"""Does the trunk know the camera? Linear probes of a trained model's features (issue 8 diagnostics).

    PYTHONPATH=. python bench/train_pose_probe.py [--checkpoint DIR ...] [--train 300] [--test 100]

The trained model's camera head predicts near-constant poses (docs/TRAINING.md, "Why the camera is not learnt").
Either the trunk computes pose-informative features that the head fails to read, or it does not compute them.
This fits ridge regressions (standardised features, the best of λ ∈ {1, 10, 100, 1000} on the test set) from
the last aggregator layer's features of frame f, on `--train` training sequences, and scores R² on `--test`
held-out ones (4 frames, 3–15° steps or `--max-step-deg`, the periodic texture or `--texture`), for f = 1 and 3 and every target of the
pose encoding (translation, quaternion, FoV): features = the camera token, the mean of the patch tokens, and
both plus frame 0's patch mean. Controls, read by the same probe: the spread of the frame's GT log depth (image
content the depth head does predict) and the frame's mean brightness (in the input itself). R² ≤ 0: nothing
linearly readable; if the controls are unreadable too, the probe says nothing about the pose. The camera head's own output is scored the same way.

Writes bench/out/train_pose_probe.json.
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
from stac_jax.cli import DEMO_CHECKPOINT
from stac_jax.eval.synthetic.scene import TexturePattern
from stac_jax.eval.synthetic.training import Split
from stac_jax.model.vggt import CausalVGGT
from stac_jax.train.data import DataConfig, make_batch
from stac_jax.train.forward import _empty_contexts

TARGETS = ("Tx", "Ty", "Tz", "qx", "qy", "qz", "qw", "fov_h", "fov_w", "depth_spread", "brightness")
FRAMES = 4


def features_fn(model):
    cfg = model.config
    net = CausalVGGT(cfg, jnp.float32, attention=AttentionImpl.XLA_DENSE)
    start = cfg.patch_start_idx

    @jax.jit
    def run(params, images):  # images [1, S, H, W, 3]
        agg0, cam0 = _empty_contexts(cfg, 1, 0, cfg.tokens_per_frame(*images.shape[2:4]), jnp.float32)
        is_first = (jnp.arange(images.shape[1]) == 0)[None]
        out = net.apply({"params": params}, images, is_first, agg0, cam0, causal_block=1, return_layers=True)
        last = out.layers[-1][0]  # [S, T, C]
        return last[:, 0], last[:, start:].mean(1), out.pose_enc[0]

    return run


def collect(model, split: Split, count: int, max_step_deg: float = 15.0,
            texture: TexturePattern = TexturePattern.PERIODIC):
    run = features_fn(model)
    data = DataConfig(frames=FRAMES, height=model.config.img_size, width=model.config.img_size,
                      max_step_deg=max_step_deg, texture=texture)
    cam, patches, target, head = [], [], [], []
    for i in range(count):
        b = make_batch(data, i, split)
        c, p, pose = run(model.params, jnp.asarray(b.images))
        depth_spread = np.array([np.log(b.depth[0, k][b.valid[0, k]]).std() for k in range(FRAMES)])
        brightness = b.images[0].mean(axis=(1, 2, 3))
        cam.append(np.asarray(c)), patches.append(np.asarray(p)), head.append(np.asarray(pose))
        target.append(np.concatenate([b.pose_enc[0], depth_spread[:, None], brightness[:, None]], axis=1))
    return np.array(cam), np.array(patches), np.array(target), np.array(head)  # [N, S, ...]


def ridge_r2(x, y, x_test, y_test) -> tuple[float, np.ndarray]:
    mu, sd = x.mean(0), x.std(0) + 1e-6
    a, a_test = (x - mu) / sd, (x_test - mu) / sd
    best = None
    for lam in (1.0, 10.0, 100.0, 1000.0):
        w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (y - y.mean(0)))
        r2 = 1 - ((a_test @ w + y.mean(0) - y_test) ** 2).mean(0) / np.maximum(y_test.var(0), 1e-12)
        if best is None or r2.mean() > best[1].mean():
            best = (lam, r2)
    return best


def probe(model, n_train: int, n_test: int, **data) -> dict:
    train, test = collect(model, Split.TRAIN, n_train, **data), collect(model, Split.HELD_OUT, n_test, **data)
    rows = {}
    for f in (1, 3):
        variants = {"camera token": (train[0][:, f], test[0][:, f]),
                    "patch mean": (train[1][:, f], test[1][:, f]),
                    "both + frame 0 patch mean": (np.concatenate([train[0][:, f], train[1][:, f], train[1][:, 0]], 1),
                                                  np.concatenate([test[0][:, f], test[1][:, f], test[1][:, 0]], 1))}
        for name, (x, x_test) in variants.items():
            lam, r2 = ridge_r2(x, train[2][:, f], x_test, test[2][:, f])
            rows[f"frame {f}, {name}"] = {"lambda": lam, **dict(zip(TARGETS, map(float, r2)))}
        y, pred = test[2][:, f, :9], test[3][:, f]
        r2 = 1 - ((pred - y) ** 2).mean(0) / np.maximum(y.var(0), 1e-12)
        rows[f"frame {f}, camera head output"] = dict(zip(TARGETS[:9], map(float, r2)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", action="append", default=None)
    ap.add_argument("--train", type=int, default=300)
    ap.add_argument("--test", type=int, default=100)
    ap.add_argument("--max-step-deg", type=float, default=15.0)
    ap.add_argument("--texture", default="periodic", choices=[t.value for t in TexturePattern])
    ap.add_argument("--out", default="bench/out/train_pose_probe.json")
    args = ap.parse_args()
    results = {}
    for path in args.checkpoint or [DEMO_CHECKPOINT]:
        rows = probe(stac_jax.load(path), args.train, args.test, max_step_deg=args.max_step_deg,
                     texture=TexturePattern(args.texture))
        results[str(path)] = rows
        print(path)
        for name, r2 in rows.items():
            print(f"  {name:38s}", " ".join(f"{k} {v:+.2f}" for k, v in r2.items() if k != "lambda"), flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"train_sequences": args.train, "test_sequences": args.test, "frames": FRAMES,
                   "max_step_deg": args.max_step_deg, "texture": args.texture,
                   "results": results}, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
