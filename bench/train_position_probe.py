"""Do a trained model's patch tokens know where they are? Ridge probes of every aggregator layer's output.

    PYTHONPATH=. python bench/train_position_probe.py CHECKPOINT [CHECKPOINT ...] [--res 112 --frames 4]

For each checkpoint and layer, on held-out sequences (max camera step 30°): the R² of a linear (ridge) probe from a
patch token's features to its own grid position (row, column), and to its true flow to the previous frame (in
patches, train/matching.flow_targets), fit on the first half of the sequences and scored on the second; and from
each later frame's camera token to its pose encoding's translation and quaternion (`camera_r2`; features
standardised, ridge λ = 4 × the frames fitted, so that 2C features cannot memorise a few frames: pure noise scores
about −0.03 at 96 sequences). A pose is read from where matched points are; with R² ≈ 0 for the own position, the attention's output (the matched
tokens' values) cannot say where the match is. Writes --out (JSON) and prints a line per layer.
"""
from __future__ import annotations

import argparse
import json
import os

import jax
import numpy as np

import stac_jax
from stac_jax.attention import AttentionImpl
from stac_jax.eval.synthetic.training import Split
from stac_jax.model.vggt import CausalVGGT
from stac_jax.train.data import DataConfig, make_batch, to_device
from stac_jax.train.forward import causal_forward
from train_match_pilot import flow_probe  # bench/ is on sys.path when this script runs


def camera_probe(features, targets) -> float:
    """Held-out R² of a ridge probe from camera tokens [N, 2C] to pose targets [N, 7] (first half fits; features
    standardised and targets centred on it, the intercept unpenalised; λ = 4 × its size)."""
    half = len(features) // 2
    mean, std, centre = features[:half].mean(axis=0), features[:half].std(axis=0) + 1e-6, targets[:half].mean(axis=0)
    x = (features - mean) / std
    w = np.linalg.solve(x[:half].T @ x[:half] + 4 * half * np.eye(x.shape[1]), x[:half].T @ (targets[:half] - centre))
    resid = targets[half:] - centre - x[half:] @ w
    return float(1.0 - np.sum(resid ** 2) / np.sum((targets[half:] - targets[half:].mean(axis=0)) ** 2))


def probe(checkpoint, data: DataConfig, sequences: int) -> list[dict]:
    model = stac_jax.load(checkpoint)
    cfg = model.config
    params = model.params  # stac_jax.load gives the model's layer-stacked layout
    net = CausalVGGT(cfg, attention=AttentionImpl.XLA_DENSE)
    layers_of = jax.jit(lambda p, x: causal_forward(net, p, x, 1, return_layers=True).layers)
    grid = (data.height // cfg.patch_size, data.width // cfg.patch_size)
    m = grid[0] * grid[1]
    own = np.stack([np.repeat(np.arange(grid[0]), grid[1]), np.tile(np.arange(grid[1]), grid[0])], 1)  # [M, 2]
    feats, flow_feats, positions, flows = [[] for _ in range(cfg.depth)], [[] for _ in range(cfg.depth)], [], []
    cams, poses = [[] for _ in range(cfg.depth)], []
    for i in range(sequences):
        batch = to_device(make_batch(data, i, Split.HELD_OUT))
        layers = layers_of(params, batch.images)
        flow, has = np.asarray(batch.flow[0]), np.asarray(batch.flow_valid[0])
        which, flow = np.flatnonzero(has), flow[has]
        positions.append(np.tile(own, (data.frames, 1)).astype(np.float64))
        flows.append(flow)
        poses.append(np.asarray(batch.pose_enc[0, 1:, :7], np.float64))  # [S-1, 7] translation, quaternion
        for layer in range(cfg.depth):
            cams[layer].append(np.asarray(layers[layer][0])[1:, 0])  # the camera token of frames 1..S-1
            tokens = np.asarray(layers[layer][0])[:, cfg.patch_start_idx:].reshape(data.frames * m, -1)
            feats[layer].append(tokens)
            flow_feats[layer].append(tokens[which])
    return [{"layer": layer, "own_position_r2": flow_probe(np.concatenate(feats[layer]), np.concatenate(positions)),
             "flow_r2": flow_probe(np.concatenate(flow_feats[layer]), np.concatenate(flows)),
             "camera_r2": camera_probe(np.concatenate(cams[layer]), np.concatenate(poses))}
            for layer in range(cfg.depth)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--res", type=int, default=112)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--sequences", type=int, default=96)
    ap.add_argument("--out", default="bench/out/train_position_probe.json")
    args = ap.parse_args()
    data = DataConfig(frames=args.frames, height=args.res, width=args.res, max_step_deg=30.0, matches=True)
    result = {"args": vars(args), "probes": {}}
    for ckpt in args.checkpoints:
        rows = probe(ckpt, data, args.sequences)
        result["probes"][ckpt] = rows
        for r in rows:
            print(f"{ckpt} layer {r['layer']}: own-position R2 {r['own_position_r2']:.3f}  flow R2 {r['flow_r2']:.3f}  "
                  f"camera R2 {r['camera_r2']:.3f}",
                  flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
