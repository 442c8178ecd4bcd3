"""Does correspondence supervision (`--match-weight`, train/matching.py) stop the camera head's collapse?

    PYTHONPATH=. python bench/train_match_pilot.py --size tiny --res 56 --frames 4 --steps 1500 --weights 0 1

Trains one model per match weight from the same initialisation on the same fresh training sequences (one
process, one after the other), then scores each on held-out sequences: the camera loss terms of the last
iteration (translation T, rotation R, FoV) against the best image-blind constants of those sequences
(train_camera_overfit.const_baseline: frame 0 exact, one median for every later frame), the spread of the
predicted translation across sequences, and the supervised head's match hit rate (its best earlier key is a true
correspondence). A model that reads pose scores below the constants. The flow probes ask whether the features
hold what a pose is read from: a ridge probe (fit on half the held-out patches, R² on the other half) from a
patch token's features, after the supervised layer, the flow loss's layer and the last layer, to its true flow to the previous
frame (in patches). What the head matches: over the patches with a match in the previous frame, its hit rate
there against the same grid position's (attention by position alone), and on the patches that moved, against two
matchers that learn nothing (the cosine of its input tokens, the raw pixels' cross-correlation); and how much
of the true flow the attention pattern itself points to (R² of its mean and best key's offset). The flow loss's
two channels are scored per patch and averaged over each frame's matched patches against the frame's true mean
flow (what a pan's rotation is read from). Writes --out
(JSON) and prints it; `--save DIR` keeps each run's params as a checkpoint, `--evaluate CHECKPOINT` re-scores one.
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
from stac_jax.model.vggt import CausalVGGT
from stac_jax.train.data import DataConfig, make_batch, to_device
from stac_jax.train.forward import causal_forward
from stac_jax.train.losses import LossConfig, camera_loss
from stac_jax.train.loop import TrainConfig, fresh_state, train_step_for
from stac_jax.train.matching import match_logits, match_loss
from stac_jax.train.optim import OptimConfig
from stac_jax.train.sizes import ModelSize
from stac_jax.eval.synthetic.training import Split
from train_camera_overfit import const_baseline  # bench/ is on sys.path when this script runs

F32 = jnp.float32


def flow_probe(features, flows) -> float:
    """Held-out R² of a ridge probe from patch features [N, C] to their true flow [N, 2] (first half fits)."""
    half = len(features) // 2
    x = np.concatenate([features, np.ones((len(features), 1))], axis=1)
    w = np.linalg.solve(x[:half].T @ x[:half] + 1e-2 * np.eye(x.shape[1]), x[:half].T @ flows[:half])
    resid = flows[half:] - x[half:] @ w
    return float(1.0 - np.sum(resid ** 2) / np.sum((flows[half:] - flows[half:].mean(axis=0)) ** 2))


def attended_flow(logits, frames: int, grid: tuple[int, int]):
    """logits [S·M, S·M] of the supervised head -> ([S·M, 2], [S·M, 2]): where its attention over the previous
    frame's patches points (the attention-weighted mean grid position there; and its best key's) minus the query's
    own position, in patches: the flow the attention pattern itself encodes, before any value or projection."""
    m = grid[0] * grid[1]
    own = jnp.stack([jnp.repeat(jnp.arange(grid[0]), grid[1]), jnp.tile(jnp.arange(grid[1]), grid[0])], 1)  # [M, 2]
    soft, hard = [jnp.zeros((m, 2))], [jnp.zeros((m, 2))]
    for frame in range(1, frames):
        block = logits[frame * m:(frame + 1) * m, (frame - 1) * m:frame * m]  # [M, M] queries here, keys before
        soft.append(jax.nn.softmax(block, axis=-1) @ own.astype(F32) - own)
        hard.append((own[jnp.argmax(block, axis=-1)] - own).astype(F32))
    return jnp.concatenate(soft), jnp.concatenate(hard)


def previous_frame_hits(logits, targets, frames: int, grid: tuple[int, int]):
    """Over the patches that have a match in the previous frame: how many the head's best key there is a match
    for, how many the same grid position there is a match for (what attending by position alone gets, the RoPE
    prior), how many patches; and of those whose same position is no match (they moved), how many the head finds
    and how many there are: [5] int."""
    m = grid[0] * grid[1]
    head = same = count = moved_head = moved_count = 0
    for frame in range(1, frames):
        block = targets[frame * m:(frame + 1) * m, (frame - 1) * m:frame * m]  # [M, M]
        has = jnp.any(block, axis=-1)
        best = jnp.argmax(logits[frame * m:(frame + 1) * m, (frame - 1) * m:frame * m], axis=-1)
        found = jnp.take_along_axis(block, best[:, None], axis=-1)[:, 0] & has
        head += jnp.sum(found)
        same += jnp.sum(jnp.diagonal(block) & has)
        count += jnp.sum(has)
        moved = has & ~jnp.diagonal(block)
        moved_head += jnp.sum(found & moved)
        moved_count += jnp.sum(moved)
    return jnp.stack([head, same, count, moved_head, moved_count])


def previous_frame_summary(counts) -> dict:
    head, same, count, moved_head, moved_count = (int(x) for x in counts)
    return {"previous_frame_hit": head / max(count, 1), "same_position_hit": same / max(count, 1),
            "moved_fraction": moved_count / max(count, 1), "moved_hit": moved_head / max(moved_count, 1)}


def raw_pixel_hits(batches, frames: int, patch: int) -> dict:
    """The same counts for a matcher with no learning: each patch's best previous-frame patch by normalised
    cross-correlation of the raw RGB pixels (a baseline: how far content alone finds a moved patch)."""
    counts = np.zeros(5, np.int64)
    for batch in batches:
        images = np.asarray(batch.images[0])  # [S, H, W, 3]
        s, h, w, c = images.shape
        gh, gw = h // patch, w // patch
        tiles = images.reshape(s, gh, patch, gw, patch, c).transpose(0, 1, 3, 2, 4, 5).reshape(s, gh * gw, -1)
        tiles = tiles - tiles.mean(axis=-1, keepdims=True)
        tiles /= np.linalg.norm(tiles, axis=-1, keepdims=True) + 1e-6
        m = gh * gw
        logits = np.full((s * m, s * m), -np.inf, np.float32)
        for frame in range(1, s):
            logits[frame * m:(frame + 1) * m, (frame - 1) * m:frame * m] = tiles[frame] @ tiles[frame - 1].T
        counts += np.asarray(previous_frame_hits(jnp.asarray(logits), batch.matches[0], frames, (gh, gw)))
    return previous_frame_summary(counts)


def frame_slope(got, want) -> list[float]:
    """Per axis, the least-squares slope of got [N, 2] on want [N, 2] (both centred): 1 if the motion is
    estimated at its true size, < 1 if it is shrunk toward zero."""
    got, want = got - got.mean(axis=0), want - want.mean(axis=0)
    return [float(np.sum(got[:, a] * want[:, a]) / np.sum(want[:, a] ** 2)) for a in range(2)]


def r2(got, want) -> float:
    """1 − SSE / SST of predictions got [N, 2] against want [N, 2] (no fit)."""
    return float(1.0 - np.sum((got - want) ** 2) / np.sum((want - want.mean(axis=0)) ** 2))


def logit_bound(params, layer: int) -> float:
    """The largest logit q·k/√D the layer's q/k-norms allow: a LayerNorm output γ⊙n + β (‖n‖ = √D) has norm at
    most max|γ|·√D + ‖β‖; at γ = 1, β = 0 the bound is √D (4 for `tiny`'s D = 16)."""
    attn = params["aggregator"]["layers"]["global_blocks"]["attn"]

    def norm_bound(name):
        gamma, beta = (np.asarray(attn[name][key][layer]) for key in ("scale", "bias"))
        return np.abs(gamma).max() * np.sqrt(gamma.size) + np.linalg.norm(beta)

    return float(norm_bound("q_norm") * norm_bound("k_norm") / np.sqrt(attn["q_norm"]["scale"].shape[-1]))


def evaluate(cfg: TrainConfig, params, batches) -> dict:
    """Held-out camera terms, prediction spread and match hit rate of `params`."""
    model = CausalVGGT(cfg.model, np.float32, attention=AttentionImpl.XLA_DENSE)
    patch = cfg.model.patch_size
    grid = (cfg.data.height // patch, cfg.data.width // patch)
    layer, head = cfg.loss.match_layer, cfg.loss.match_head

    @jax.jit
    def run(params, batch):
        out = causal_forward(model, params, batch.images, cfg.chunk, return_layers=True)
        cam = camera_loss(out.pose_iters, batch.pose_enc, cfg.loss)
        ce, hit = match_loss(params, cfg.model, layer, head, out.layers[layer], out.agg_k[layer], batch.matches, grid)
        logits, earlier = match_logits(params, cfg.model, layer, head, out.layers[layer], out.agg_k[layer], grid)
        prob = jax.nn.softmax(jnp.where(earlier, logits, -jnp.inf), axis=-1)
        has = jnp.any(batch.matches, axis=-1)
        mass = jnp.sum(jnp.where(has, jnp.sum(jnp.where(batch.matches, prob, 0.0), -1), 0.0)) / jnp.sum(has)
        top = jnp.sum(jnp.where(has, jnp.max(jnp.where(earlier, logits, -jnp.inf), -1), 0.0)) / jnp.sum(has)
        tokens = out.layers[layer][0, :, cfg.model.patch_start_idx:, :cfg.model.embed_dim]  # the head's input [S, M, C]
        tokens = tokens - jnp.mean(tokens, axis=-1, keepdims=True)
        tokens = (tokens / jnp.linalg.norm(tokens, axis=-1, keepdims=True)).reshape(-1, tokens.shape[-1])
        cosine = previous_frame_hits(tokens @ tokens.T, batch.matches[0], cfg.data.frames, grid)
        return ((cam["T"], cam["R"], cam["FL"], ce, hit, mass, top), out.pose_enc, out.layers[layer],
                out.layers[cfg.loss.flow_at], out.layers[-1],
                attended_flow(logits[0], cfg.data.frames, grid), previous_frame_hits(logits[0], batch.matches[0],
                                                                             cfg.data.frames, grid), cosine)

    rows, poses, probe, attended = [], [], {"match_layer": ([], []), "flow_layer": ([], []), "last_layer": ([], [])}, ([], [], [])
    prev_hits, cosine_hits, frame_means, channel_values = [], [], ([], []), []
    for batch in batches:
        scores, pose, here, flow_here, last, seen, hits, cosine = run(params, batch)
        prev_hits.append(np.asarray(hits))
        cosine_hits.append(np.asarray(cosine))
        rows.append([float(x) for x in scores])
        poses.append(np.asarray(pose[0]))
        flow, has = np.asarray(batch.flow[0]), np.asarray(batch.flow_valid[0])
        which, flow = np.flatnonzero(has), flow[has]
        soft, hard = seen
        attended[0].append(np.asarray(soft)[which])
        attended[1].append(np.asarray(hard)[which])
        attended[2].append(flow)
        m = grid[0] * grid[1]
        # the flow loss's two channels, averaged over each later frame's matched patches, against the true mean flow
        channels = np.asarray(flow_here[0])[:, cfg.model.patch_start_idx:, cfg.model.embed_dim:cfg.model.embed_dim + 2]
        true_flow, valid = np.asarray(batch.flow[0]).reshape(cfg.data.frames, m, 2), has.reshape(cfg.data.frames, m)
        channel_values.append(channels.reshape(-1, 2)[which])
        for frame in range(1, cfg.data.frames):
            if valid[frame].any():
                frame_means[0].append(channels[frame][valid[frame]].mean(axis=0))
                frame_means[1].append(true_flow[frame][valid[frame]].mean(axis=0))
        for name, tokens in (("match_layer", here), ("flow_layer", flow_here), ("last_layer", last)):
            tok = np.asarray(tokens[0])[:, cfg.model.patch_start_idx:].reshape(cfg.data.frames * m, -1)
            probe[name][0].append(tok[which])
            probe[name][1].append(flow)
    mean = np.mean(rows, axis=0)
    poses = np.stack(poses)  # [N, S, 9]
    return {"T": mean[0], "R": mean[1], "FL": mean[2], "match_ce": mean[3], "match_hit": mean[4],
            "match_mass": mean[5], "match_top_logit": mean[6], "logit_bound": logit_bound(params, layer),
            **previous_frame_summary(np.sum(prev_hits, axis=0)),
            "token_cosine_matcher": previous_frame_summary(np.sum(cosine_hits, axis=0)),
            "attended_flow_r2": r2(np.concatenate(attended[0]), np.concatenate(attended[2])),
            "best_key_flow_r2": r2(np.concatenate(attended[1]), np.concatenate(attended[2])),
            "flow_channels_r2": r2(np.concatenate(channel_values), np.concatenate(attended[2])),
            "frame_mean_flow_r2": r2(np.stack(frame_means[0]), np.stack(frame_means[1])),
            "frame_mean_flow_slope": frame_slope(np.stack(frame_means[0]), np.stack(frame_means[1])),
            "frame_mean_flow_corr": [float(np.corrcoef(np.stack(frame_means[0])[:, a], np.stack(frame_means[1])[:, a])[0, 1])
                                     for a in range(2)],
            "pred_T_std_across_sequences": float(np.mean(np.std(poses[:, 1:, :3], axis=0))),
            **{f"flow_probe_r2_{name}": flow_probe(np.concatenate(x), np.concatenate(y))
               for name, (x, y) in probe.items()}}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="tiny")
    ap.add_argument("--res", type=int, default=56)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--max-step-deg", type=float, default=15.0)
    ap.add_argument("--weights", type=float, nargs="+", default=[0.0, 1.0])
    ap.add_argument("--layer", type=int, default=0)
    ap.add_argument("--focal-weight", type=float, default=LossConfig.focal_weight)
    ap.add_argument("--camera-weight", type=float, default=LossConfig.camera_weight)
    ap.add_argument("--pos-embed-std", type=float, default=0.02)
    ap.add_argument("--pos-embed-init", default="normal", choices=["normal", "sincos"])
    ap.add_argument("--moved-only", action="store_true", help="the match loss on moved patches only")
    ap.add_argument("--contrast-weight", type=float, default=0.0, help="also the contrastive loss (matching)")
    ap.add_argument("--radius", type=int, default=0, help="the match softmax within this many patches (0: all)")
    ap.add_argument("--layer-scale-init", type=float, default=0.01)
    ap.add_argument("--qk-norm-init", type=float, default=1.0)
    ap.add_argument("--flow-weight", type=float, default=0.0, help="also the flow loss (train/matching.flow_loss)")
    ap.add_argument("--flow-layer", type=int, default=-1, help="the layer the flow loss reads (-1: --layer)")
    ap.add_argument("--texture", default="periodic", choices=["periodic", "noise"])
    ap.add_argument("--heldout", type=int, default=48)
    ap.add_argument("--out", default="bench/out/train_match_pilot.json")
    ap.add_argument("--save", default=None, metavar="DIR", help="also save each run's params as DIR/weight-W")
    ap.add_argument("--evaluate", default=None, metavar="CHECKPOINT",
                    help="no training: score this checkpoint (a --save output) under the given settings")
    args = ap.parse_args()
    data = DataConfig(frames=args.frames, height=args.res, width=args.res, max_step_deg=args.max_step_deg,
                      matches=True, texture=args.texture)
    heldout = [to_device(make_batch(data, i, Split.HELD_OUT)) for i in range(args.heldout)]
    base = const_baseline(np.stack([np.asarray(b.pose_enc[0]) for b in heldout]))
    result = {"args": vars(args), "constant_baseline_heldout": base,
              "target_T_std_across_sequences": float(np.mean(np.std(np.stack(
                  [np.asarray(b.pose_enc[0, 1:, :3]) for b in heldout]), axis=0))), "runs": []}
    result["raw_pixel_matcher_heldout"] = raw_pixel_hits(heldout, args.frames, 14)
    print("held-out constants", base, "raw-pixel matcher", result["raw_pixel_matcher_heldout"], flush=True)
    for weight in args.weights:
        cfg = TrainConfig(size=ModelSize(args.size), data=data, steps=args.steps,
                          loss=LossConfig(match_weight=weight, match_layer=args.layer, match_moved_only=args.moved_only,
                                          match_radius=args.radius, contrast_weight=args.contrast_weight, flow_weight=args.flow_weight,
                                          flow_layer=args.flow_layer,
                                          focal_weight=args.focal_weight, camera_weight=args.camera_weight),
                          optim=OptimConfig(lr=args.lr, warmup_steps=50), pos_embed_std=args.pos_embed_std,
                          pos_embed_init=args.pos_embed_init, layer_scale_init=args.layer_scale_init,
                          qk_norm_init=args.qk_norm_init)
        if args.evaluate:
            import stac_jax

            run = {"checkpoint": args.evaluate, "heldout": evaluate(cfg, stac_jax.load(args.evaluate).params, heldout)}
            print(json.dumps(run), flush=True)
            result["runs"].append(run)
            continue
        _, step = train_step_for(cfg)
        params, opt = fresh_state(cfg)
        start, log = time.perf_counter(), []
        for i in range(args.steps):
            params, opt, m = step(params, opt, to_device(make_batch(data, i)))
            log.append({k: float(m[k]) for k in ("camera_T", "camera_R", "depth_reg")} |
                       ({"match_hit": float(m["match_hit"]), "flow_mse": float(m["flow_mse"]),
                         "contrast_hit": float(m["contrast_hit"])} if cfg.loss.uses_matches else {}))
            if (i + 1) % 250 == 0:
                tail = {k: round(float(np.median([r[k] for r in log[-250:]])), 4) for k in log[-1]}
                print(f"weight {weight} step {i + 1} {tail} {time.perf_counter() - start:.0f} s", flush=True)
        run = {"match_weight": weight, "train_seconds": time.perf_counter() - start,
               "train_last250": {k: float(np.median([r[k] for r in log[-250:]])) for k in log[-1]},
               "heldout": evaluate(cfg, params, heldout),
               "layer_scale_mean_abs": {kind: [round(float(x), 4) for x in np.abs(np.asarray(
                   params["aggregator"]["layers"][kind]["ls1"]["gamma"])).mean(axis=-1)]
                   for kind in ("frame_blocks", "global_blocks")},
               "qk_norm_scale_mean_abs": [round(float(x), 4) for x in np.abs(np.asarray(
                   params["aggregator"]["layers"]["global_blocks"]["attn"]["q_norm"]["scale"])).mean(axis=-1)]}
        print(json.dumps(run), flush=True)
        if args.save:
            from stac_jax.checkpoint import save
            from stac_jax.config import ModelKind

            save(os.path.join(args.save, f"weight-{weight:g}"), params, cfg.model, ModelKind.STREAM3R, overwrite=True)
        result["runs"].append(run)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
