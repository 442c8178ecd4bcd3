"""Where a training step's time goes: value-and-grad of the step's pieces, each jitted alone, timed interleaved.

    PYTHONPATH=. python bench/train_step_profile.py --size small --frames 8 --height 112 --width 112 --repeats 3

Pieces (all forward + backward, float32, the training model with XLA_DENSE attention, the masked forward):
  full       the whole objective (what the train step differentiates, without the optimiser update)
  trunk      encoder + aggregator only (objective: a fixed random projection of the kept layers)
  camera     the camera head on fixed aggregator outputs (objective: the camera loss)
  depth      the depth DPT head on fixed aggregator outputs + its losses
  points     the point DPT head on fixed aggregator outputs + its losses
  losses     the pixel losses alone on fixed predictions (gradient w.r.t. the predictions)
Each piece is compiled first; then repeat r of every piece runs before repeat r + 1 of any. Wall and process
CPU time (all threads) per run; medians printed and saved to bench/out/train_step_profile.json.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from stac_jax.attention import AttentionImpl
from stac_jax.model.aggregator import Aggregator, GlobalContext
from stac_jax.model.camera_head import CameraHead
from stac_jax.model.dpt_head import DPTHead
from stac_jax.model.vggt import CausalVGGT
from stac_jax.train.data import Batch, DataConfig, make_batch, to_device
from stac_jax.train.forward import _empty_contexts, causal_forward
from stac_jax.train.loop import init_params
from stac_jax.train.losses import LossConfig, camera_loss, regression_loss, total_loss
from stac_jax.train.sizes import ModelSize, model_config


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="small")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--height", type=int, default=112)
    ap.add_argument("--width", type=int, default=112)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pieces", nargs="+", default=["full", "trunk", "camera", "depth", "points", "losses"])
    ap.add_argument("--out", default="bench/out/train_step_profile.json")
    args = ap.parse_args()
    cfg = model_config(ModelSize(args.size), img_size=max(args.height, args.width))
    data = DataConfig(batch=1, frames=args.frames, height=args.height, width=args.width)
    b = to_device(make_batch(data, 0))
    params = init_params(cfg, 0)
    model = CausalVGGT(cfg, attention=AttentionImpl.XLA_DENSE)
    lcfg = LossConfig()
    s, hh, ww = args.frames, args.height, args.width
    p = cfg.tokens_per_frame(hh, ww)
    agg0, cam0 = _empty_contexts(cfg, 1, 0, p, jnp.float32)
    is_first = jnp.broadcast_to(jnp.arange(s) == 0, (1, s))
    keep = tuple(cfg.dpt_layers) + (cfg.depth - 1,)
    agg_mod = Aggregator(cfg, jnp.float32, AttentionImpl.XLA_DENSE)
    dpt = dict(features=cfg.dpt_features, out_channels=cfg.dpt_out_channels, layers=cfg.dpt_layers,
               patch=cfg.patch_size, patch_start_idx=cfg.patch_start_idx)
    depth_head, point_head = DPTHead(output_dim=2, activation="exp", **dpt), DPTHead(output_dim=4, activation="inv_log", **dpt)
    cam_head = CameraHead(2 * cfg.embed_dim, cfg.cam_heads, cfg.cam_trunk_depth, cfg.cam_iterations,
                          impl=AttentionImpl.XLA_DENSE)

    agg_out = jax.jit(lambda pr: agg_mod.apply({"params": pr["aggregator"]}, b.images, is_first, agg0, False, None,
                                               keep, 1).layers)(params)
    layers = [None if x is None else x for x in agg_out]
    rng = np.random.default_rng(0)
    proj = [None if x is None else jnp.asarray(rng.normal(size=x.shape[-1]), jnp.float32) for x in layers]
    n = s
    mask = b.valid.reshape(n, hh, ww)

    def full(pr):
        return total_loss(causal_forward(model, pr, b.images, 1), b, lcfg)[0]

    def trunk(pr):
        ls = agg_mod.apply({"params": pr["aggregator"]}, b.images, is_first, agg0, False, None, keep, 1).layers
        return sum(jnp.mean(x @ w) for x, w in zip(ls, proj) if x is not None)

    def camera(pr):
        out = cam_head.apply({"params": pr["camera_head"]}, layers[-1][:, :, 0], cam0, None, 1)
        return camera_loss(out.pose_enc, b.pose_enc, lcfg)["camera"]

    def head(pr, name, mod, gt, c):
        pred, conf = mod.apply({"params": pr[name]}, layers, hh, ww)
        r = regression_loss(pred.reshape(n, hh, ww, c), gt.reshape(n, hh, ww, c), mask, conf.reshape(n, hh, ww), lcfg)
        return r["conf"] + r["reg"] + r["grad"]

    pred0 = b.depth.reshape(n, hh, ww, 1) * 1.1 + 0.01
    pts0 = b.world_points.reshape(n, hh, ww, 3) * 0.9

    def pix_losses(x):
        d, pt, c = x
        r1 = regression_loss(d, b.depth.reshape(n, hh, ww, 1), mask, c, lcfg)
        r2 = regression_loss(pt, b.world_points.reshape(n, hh, ww, 3), mask, c, lcfg)
        return sum(r1.values()) + sum(r2.values())

    pieces = {
        "full": (full, params), "trunk": (trunk, params), "camera": (camera, params),
        "depth": (lambda pr: head(pr, "depth_head", depth_head, b.depth, 1), params),
        "points": (lambda pr: head(pr, "point_head", point_head, b.world_points, 3), params),
        "losses": (pix_losses, (pred0, pts0, jnp.full((n, hh, ww), 1.5, jnp.float32))),
    }
    compiled, rows = {}, {}
    for name in args.pieces:
        fn, x = pieces[name]
        t0, c0 = time.perf_counter(), time.process_time()
        compiled[name] = jax.jit(jax.value_and_grad(fn)).lower(x).compile()
        rows[name] = {"compile_s": time.perf_counter() - t0, "compile_cpu_s": time.process_time() - c0,
                      "wall_s": [], "cpu_s": []}
        print(name, "compiled", round(rows[name]["compile_s"], 1), flush=True)
    for r in range(args.repeats + 1):
        for name in args.pieces:
            x = pieces[name][1]
            t, c = time.perf_counter(), time.process_time()
            jax.block_until_ready(compiled[name](x))
            rows[name]["wall_s"].append(time.perf_counter() - t)
            rows[name]["cpu_s"].append(time.process_time() - c)
    for name, row in rows.items():
        row["wall_s_median"] = float(np.median(row["wall_s"][1:]))
        row["cpu_s_median"] = float(np.median(row["cpu_s"][1:]))
        print(json.dumps({"piece": name, "wall_s": round(row["wall_s_median"], 3), "cpu_s": round(row["cpu_s_median"], 3)}),
              flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"size": args.size, "data": data.__dict__, "jax": jax.__version__, "pieces": rows}, f, indent=1)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
