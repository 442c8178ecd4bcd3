"""`python -m stac_jax.train`: train a small Causal-VGGT on randomised synthetic sequences.

    python -m stac_jax.train --out runs/small --steps 3000 --model-size small --frames 8 --height 112 --width 112
    python -m stac_jax.train --out runs/small --steps 3000 ... --resume        # continue a killed run

Writes OUT/final (a stac_jax checkpoint: `stac_jax.load(OUT/final)`), OUT/log.json (losses per step) and
resumable training state under OUT/state.
"""
from __future__ import annotations

import argparse
import sys

from stac_jax.eval.synthetic.scene import TexturePattern
from stac_jax.train.data import SCALE_FROM, DataConfig, DataWalk
from stac_jax.train.forward import METHODS
from stac_jax.train.loop import DTYPES, SecondLength, TrainConfig, Trainable, train
from stac_jax.train.losses import LossConfig, RotationLoss
from stac_jax.train.optim import OptimConfig
from stac_jax.train.sizes import ModelSize


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="stac-jax train", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="run directory (created; must be empty unless --resume)")
    p.add_argument("--steps", type=int, required=True, help="total optimiser steps of the run")
    p.add_argument("--model-size", default="small", choices=[s.value for s in ModelSize])
    p.add_argument("--frames", type=int, default=8, help="frames per training sequence (S)")
    p.add_argument("--height", type=int, default=112, help="frame height, a multiple of 14")
    p.add_argument("--width", type=int, default=112, help="frame width, a multiple of 14")
    p.add_argument("--batch", type=int, default=1, help="sequences per step (B)")
    p.add_argument("--chunk", type=int, default=1, help="frames per causal chunk (1 = frame-causal)")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--warmup", type=int, default=100, help="linear warmup steps before the cosine decay")
    p.add_argument("--dtype", default="float32", choices=sorted(DTYPES), help="aggregator compute dtype")
    p.add_argument("--remat", action="store_true", help="recompute activations in the backward pass (scan only)")
    p.add_argument("--forward", default="masked", choices=list(METHODS),
                   help="causal forward: one block-causally masked pass over the sequence, or a scan of chunks")
    p.add_argument("--head-frames", type=int, default=0, metavar="K",
                   help="train the depth and point heads on K random frames of each sequence (new ones each step; "
                        "the trunk and camera head still see every frame); 0: all frames")
    p.add_argument("--second-frames", type=int, default=0, metavar="S2",
                   help="interleave a second sequence length: every --second-every-th step trains on S2-frame "
                        "sequences (0: one length)")
    p.add_argument("--second-chunk", type=int, default=None,
                   help="causal chunk of the second length's steps (default 1)")
    p.add_argument("--second-head-frames", type=int, default=None, metavar="K2",
                   help="the second length's --head-frames (0, the default: all its frames)")
    p.add_argument("--second-every", type=int, default=None, metavar="N",
                   help="steps N-1, 2N-1, ... take the second length (2, the default: alternate)")
    p.add_argument("--second-max-step-deg", type=float, default=None, metavar="DEG",
                   help="the second length's --max-step-deg (default: the run's)")
    p.add_argument("--camera-weight", type=float, default=LossConfig.camera_weight,
                   help="weight of the camera (pose encoding) loss against depth and points (1 each)")
    p.add_argument("--depth-weight", type=float, default=LossConfig.depth_weight,
                   help="weight of the depth terms (conf + reg + grad)")
    p.add_argument("--point-weight", type=float, default=LossConfig.point_weight,
                   help="weight of the point-map terms (conf + reg + grad)")
    p.add_argument("--focal-weight", type=float, default=LossConfig.focal_weight,
                   help="weight of the FoV term inside the camera loss (translation and rotation: 1)")
    p.add_argument("--rotation-loss", default=RotationLoss.SIGNED.value, choices=[r.value for r in RotationLoss],
                   help="the camera loss's quaternion term: L1 to the w >= 0 quaternion (VGGT's), or to the nearer "
                        "of q and -q (no jump where the camera passes 180 degrees from the first frame)")
    p.add_argument("--match-weight", type=float, default=0.0,
                   help="weight of the correspondence loss on one global-attention head (train/matching.py); 0: off")
    p.add_argument("--flow-weight", type=float, default=0.0,
                   help="weight of the flow loss: two channels of that layer's output = each patch's true flow")
    p.add_argument("--match-layer", type=int, default=0, help="the aggregator layer the match loss supervises")
    p.add_argument("--flow-layer", type=int, default=-1,
                   help="the aggregator layer whose output the flow loss reads (-1: the match layer)")
    p.add_argument("--match-head", type=int, default=0, help="the head of that layer")
    p.add_argument("--match-moved-only", action="store_true",
                   help="the match loss counts only patches whose match moved off their grid position")
    p.add_argument("--contrast-weight", type=float, default=0.0,
                   help="a contrastive loss between the true correspondences' tokens at the match layer's input")
    p.add_argument("--contrast-temperature", type=float, default=0.1)
    p.add_argument("--match-radius", type=int, default=0,
                   help="> 0: the match softmax runs over earlier patches within this many patches of the query's")
    p.add_argument("--data-seed", type=int, default=0,
                   help="which block of 50,000 training rooms the run walks (0-19; give each piece of a chain its own)")
    p.add_argument("--data-walk", default=DataWalk.BLOCKS.value, choices=[w.value for w in DataWalk],
                   help="'shifted': the walk of the runs before session 22 (to rerun their recipes exactly)")
    p.add_argument("--max-step-deg", type=float, default=60.0,
                   help="largest camera step per frame of the synthetic paths (3-60 degrees, log-uniform from 3)")
    p.add_argument("--texture", default="periodic", choices=[t.value for t in TexturePattern],
                   help="the rooms' surfaces: periodic (checker + sinusoids) or noise (aperiodic value noise)")
    p.add_argument("--scale-from", default="first", choices=list(SCALE_FROM),
                   help="normalisation unit: mean point distance of the first frame (causal) or of all frames (VGGT)")
    p.add_argument("--init-seed", type=int, default=0)
    p.add_argument("--pos-embed-init", default="normal", choices=["normal", "sincos"],
                   help="the fresh encoder position table: normal draws, or a 2D sin-cos table (MAE)")
    p.add_argument("--pos-embed-std", type=float, default=0.02,
                   help="std of the fresh encoder position table (DINOv2's 0.02; docs/TRAINING.md, session 13)")
    p.add_argument("--layer-scale-init", type=float, default=0.01,
                   help="the fresh LayerScale gammas (VGGT's 0.01; 1: full residual branches; TRAINING.md, session 14)")
    p.add_argument("--qk-norm-init", type=float, default=1.0,
                   help="the fresh q/k-norm scales (1; attention logits are bounded by its square times sqrt(D))")
    p.add_argument("--train-only", default="all", choices=[t.value for t in Trainable],
                   help="update only these params on the frozen rest of --init-from (camera-head: the camera head, "
                        "docs/TRAINING.md, session 16; depth-head, dense-heads: the depth head, or depth and point "
                        "heads, session 27)")
    p.add_argument("--init-from", default=None, metavar="CHECKPOINT",
                   help="start from this stac_jax checkpoint's params (fine-tuning; fresh optimiser state)")
    p.add_argument("--checkpoint-every", type=int, default=50)
    p.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="checkpoint and stop after this long (resume later with --resume)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The run's TrainConfig from the parsed command line (ValueError on an invalid combination)."""
    second_options = {name: value for name, value in (("chunk", args.second_chunk),
                                                      ("head_frames", args.second_head_frames),
                                                      ("every", args.second_every),
                                                      ("max_step_deg", args.second_max_step_deg)) if value is not None}
    if second_options and not args.second_frames:
        flags = ", ".join("--second-" + name.replace("_", "-") for name in second_options)
        raise ValueError(f"{flags} set the second sequence length, which needs --second-frames S2")
    if args.train_only != Trainable.ALL.value and args.init_from is None:
        raise ValueError(f"--train-only {args.train_only} freezes every other param: it needs --init-from CKPT "
                         "(a trained model to keep), not a random initialisation")
    loss = LossConfig(camera_weight=args.camera_weight, focal_weight=args.focal_weight,
                      depth_weight=args.depth_weight, point_weight=args.point_weight,
                      match_weight=args.match_weight, match_layer=args.match_layer,
                      flow_weight=args.flow_weight, flow_layer=args.flow_layer,
                      match_head=args.match_head, match_moved_only=args.match_moved_only,
                      match_radius=args.match_radius, contrast_weight=args.contrast_weight,
                      contrast_temperature=args.contrast_temperature,
                      rotation_loss=RotationLoss(args.rotation_loss))
    return TrainConfig(size=ModelSize(args.model_size),
                       data=DataConfig(batch=args.batch, frames=args.frames, height=args.height, width=args.width,
                                       seed=args.data_seed, walk=DataWalk(args.data_walk), scale_from=args.scale_from,
                                       max_step_deg=args.max_step_deg, head_frames=args.head_frames,
                                       matches=loss.uses_matches, texture=TexturePattern(args.texture)),
                       optim=OptimConfig(lr=args.lr, warmup_steps=args.warmup),
                       loss=loss,
                       steps=args.steps, chunk=args.chunk, dtype=args.dtype, remat=args.remat, forward=args.forward,
                       init_seed=args.init_seed, init_from=args.init_from, pos_embed_std=args.pos_embed_std,
                       pos_embed_init=args.pos_embed_init, layer_scale_init=args.layer_scale_init,
                       qk_norm_init=args.qk_norm_init, trainable=Trainable(args.train_only),
                       second=(SecondLength(args.second_frames, **second_options) if args.second_frames else None),
                       checkpoint_every=args.checkpoint_every)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
        result = train(cfg, args.out, resume=args.resume, time_limit_s=args.time_limit)
    except (ValueError, FileExistsError, FloatingPointError) as e:
        print(f"stac-jax train: error: {e}", file=sys.stderr)
        return 2
    if result.final is None:
        print(f"stopped at step {result.step}/{cfg.steps}; continue with --resume")
    else:
        print(f"wrote {result.final} (stac_jax.load) and {result.final.parent / 'log.json'}")
    return 0
