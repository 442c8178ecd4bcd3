"""Would the camera head learn if the patch tokens held what a pose is read from? Oracle pilots (issue 8).

    PYTHONPATH=bench:. python bench/train_oracle_pilot.py --oracles pose flow --steps 1500

Every pilot of docs/TRAINING.md (sessions 8-15) ends with a camera that predicts a constant, and the sessions
traced it to the trunk: it finds matches, but computes no displacement from them. This asks the question from
the other end. Each pilot trains the usual objective (depth, points, camera; no match loss) from the same
initialisation on the same fresh sequences as `train_match_pilot.py`, but adds privileged ground truth to every
patch token as it leaves the encoder (a flax method interceptor on `DinoEncoder`; no parameter, nothing in the
library changed), in training and in the held-out scoring alike:

* `pose`: the frame's own ground-truth pose encoding (9 channels, standardised): what the camera head outputs.
  If the camera does not learn even then, the path from patch tokens to the camera head is what fails.
* `flow`: each patch's true flow to the previous frame, in patches, and a flag for "has a match" (3 channels):
  what sessions 13-15 tried to make the trunk compute. If the camera learns from this, computing the flow is the
  whole problem; if not, the chaining of frame-to-frame motion into a pose relative to frame 0 also fails.
  `--flow-noise S` adds Gaussian noise of std S patches to that flow (training and scoring), to ask how good a
  flow the trunk must compute: S = 0.52 gives a mean squared error of 0.55 (R² ≈ 0.4 at 112 px), what the flow
  loss's channels reach after 1500 steps (`train_match_pilot.py --flow-weight 1`). `--frame-noise S` adds noise
  of std S shared by all patches of a frame, which does not average out over the frame: S = 0.45 leaves R² 0.44
  of the frames' mean flow, and with `--flow-noise 0.35` R² 0.28 per patch: what the trunk's own flow channels
  reach after 4500 steps.
* `none`: no injection (the control; equals `train_match_pilot.py --weights 0` on the same settings).

A pilot that reads pose scores below the held-out image-blind constants. Writes --out (JSON) and prints it.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from stac_jax.attention import AttentionImpl
from stac_jax.eval.synthetic.training import Split
from stac_jax.model.encoder import DinoEncoder
from stac_jax.model.vggt import CausalVGGT
from stac_jax.train.data import DataConfig, make_batch, to_device
from stac_jax.train.forward import causal_forward
from stac_jax.train.losses import LossConfig, camera_loss, total_loss
from stac_jax.train.loop import TrainConfig, fresh_state
from stac_jax.train.optim import OptimConfig, make_optimizer
from stac_jax.train.sizes import ModelSize
from train_camera_overfit import const_baseline  # bench/ is on sys.path when this script runs

ORACLES = ("none", "pose", "flow")


def oracle_channels(oracle: str, batch, pose_mean, pose_std, patches: int):
    """[B·S, M, k] the privileged features added to each patch token (k = 0 for 'none')."""
    b, s = batch.pose_enc.shape[:2]
    if oracle == "none":
        return jnp.zeros((b * s, patches, 0), jnp.float32)
    if oracle == "pose":
        pose = (batch.pose_enc - pose_mean) / pose_std  # [B, S, 9]
        return jnp.broadcast_to(pose.reshape(b * s, 1, 9), (b * s, patches, 9))
    flow = jnp.where(batch.flow_valid[..., None], batch.flow, 0.0)  # [B, S·M, 2]
    flag = batch.flow_valid[..., None].astype(jnp.float32)
    return jnp.concatenate([flow, flag], axis=-1).reshape(b * s, patches, 3)


def injecting(extra):
    """A flax interceptor adding extra [N, M, k] to the first k channels of `DinoEncoder`'s output."""
    def interceptor(next_fun, args, kwargs, context):
        out = next_fun(*args, **kwargs)
        if isinstance(context.module, DinoEncoder) and context.method_name == "__call__" and extra.shape[-1]:
            out = out.at[..., :extra.shape[-1]].add(extra.astype(out.dtype))
        return out
    return interceptor


def make_step(cfg: TrainConfig, oracle: str, pose_mean, pose_std, patches: int):
    model = CausalVGGT(cfg.model, jnp.float32, attention=AttentionImpl.XLA_DENSE)
    optimizer = make_optimizer(cfg.optim, cfg.steps)

    def forward(params, batch):
        with nn.intercept_methods(injecting(oracle_channels(oracle, batch, pose_mean, pose_std, patches))):
            return causal_forward(model, params, batch.images, cfg.chunk)

    def loss_fn(params, batch):
        return total_loss(forward(params, batch), batch, cfg.loss)

    @jax.jit
    def step(params, opt_state, batch):
        (_, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return jax.tree.map(lambda p, u: p + u, params, updates), opt_state, parts

    @jax.jit
    def score(params, batch):
        out = forward(params, batch)
        cam = camera_loss(out.pose_iters, batch.pose_enc, cfg.loss)
        return cam["T"], cam["R"], cam["FL"], out.pose_enc

    return optimizer, step, score


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--oracles", nargs="+", default=["pose", "flow"], choices=ORACLES)
    ap.add_argument("--size", default="tiny")
    ap.add_argument("--res", type=int, default=112)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--max-step-deg", type=float, default=30.0)
    ap.add_argument("--texture", default="noise", choices=["periodic", "noise"])
    ap.add_argument("--heldout", type=int, default=48)
    ap.add_argument("--flow-noise", type=float, default=0.0, help="std (patches) of noise on the flow oracle")
    ap.add_argument("--frame-noise", type=float, default=0.0,
                    help="std (patches) of noise on the flow oracle shared by the patches of a frame")
    ap.add_argument("--out", default="bench/out/train_oracle_pilot.json")
    args = ap.parse_args()
    data = DataConfig(frames=args.frames, height=args.res, width=args.res, max_step_deg=args.max_step_deg,
                      matches=True, texture=args.texture)
    patches = (args.res // 14) ** 2
    heldout = [to_device(make_batch(data, i, Split.HELD_OUT)) for i in range(args.heldout)]
    poses = np.stack([np.asarray(b.pose_enc[0]) for b in heldout])
    # the standardisation of the pose oracle comes from training sequences, never the held-out ones
    train_poses = np.concatenate([make_batch(data, 10_000 + i).pose_enc.reshape(-1, 9) for i in range(64)])
    pose_mean, pose_std = train_poses.mean(axis=0), train_poses.std(axis=0) + 1e-3
    result = {"args": vars(args), "constant_baseline_heldout": const_baseline(poses),
              "target_T_std_across_sequences": float(np.mean(np.std(poses[:, 1:, :3], axis=0))), "runs": []}
    print("held-out constants", result["constant_baseline_heldout"], flush=True)
    for oracle in args.oracles:
        cfg = TrainConfig(size=ModelSize(args.size), data=data, steps=args.steps, loss=LossConfig(),
                          optim=OptimConfig(lr=args.lr, warmup_steps=50))
        _, step, score = make_step(cfg, oracle, jnp.asarray(pose_mean), jnp.asarray(pose_std), patches)
        params, opt = fresh_state(cfg)
        rng = np.random.default_rng(1)

        def noisy(batch):
            if oracle != "flow" or not (args.flow_noise or args.frame_noise):
                return batch
            b, n, _ = batch.flow.shape
            shared = rng.standard_normal((b, args.frames, 1, 2), np.float32)
            shared = np.broadcast_to(shared, (b, args.frames, n // args.frames, 2)).reshape(b, n, 2)
            return batch._replace(flow=batch.flow + args.flow_noise * rng.standard_normal(batch.flow.shape, np.float32)
                                  + args.frame_noise * shared)

        start, log = time.perf_counter(), []
        for i in range(args.steps):
            params, opt, parts = step(params, opt, to_device(noisy(make_batch(data, i))))
            log.append({k: float(parts[k]) for k in ("camera_T", "camera_R", "depth_reg")})
            if (i + 1) % 250 == 0:
                tail = {k: round(float(np.median([r[k] for r in log[-250:]])), 4) for k in log[-1]}
                print(f"oracle {oracle} step {i + 1} {tail} {time.perf_counter() - start:.0f} s", flush=True)
        rows, predicted = [], []
        rng = np.random.default_rng(2)  # the held-out noise differs from the training noise
        clean, seen, frame_clean, frame_seen = [], [], [], []
        for batch in heldout:
            valid = np.asarray(batch.flow_valid[0])
            clean.append(np.asarray(batch.flow[0])[valid])
            true_flow = np.asarray(batch.flow[0])
            batch = noisy(batch)
            seen.append(np.asarray(batch.flow[0])[valid])
            for frame in range(1, args.frames):
                here = slice(frame * patches, (frame + 1) * patches)
                if valid[here].any():
                    frame_clean.append(true_flow[here][valid[here]].mean(axis=0))
                    frame_seen.append(np.asarray(batch.flow[0])[here][valid[here]].mean(axis=0))
            t, r, fl, pose = score(params, batch)
            rows.append([float(t), float(r), float(fl)])
            predicted.append(np.asarray(pose[0]))
        mean = np.mean(rows, axis=0)
        predicted = np.stack(predicted)
        run = {"oracle": oracle, "train_seconds": time.perf_counter() - start,
               "train_last250": {k: float(np.median([r[k] for r in log[-250:]])) for k in log[-1]},
               "heldout": {"T": mean[0], "R": mean[1], "FL": mean[2],
                           "oracle_flow_r2": float(1 - np.sum((np.concatenate(seen) - np.concatenate(clean)) ** 2)
                                                   / np.sum((np.concatenate(clean) - np.concatenate(clean).mean(0)) ** 2)),
                           "oracle_frame_mean_flow_r2": float(1 - np.sum((np.stack(frame_seen) - np.stack(frame_clean)) ** 2)
                                                              / np.sum((np.stack(frame_clean) - np.stack(frame_clean).mean(0)) ** 2)),
                           "pred_T_std_across_sequences": float(np.mean(np.std(predicted[:, 1:, :3], axis=0))),
                           "pred_T_corr": [float(np.corrcoef(predicted[:, 1:, a].ravel(), poses[:, 1:, a].ravel())[0, 1])
                                           for a in range(3)]}}
        print(json.dumps(run), flush=True)
        result["runs"].append(run)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
