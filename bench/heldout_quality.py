"""Issue 8's model targets on held-out synthetic sequences: depth AbsRel and δ<1.25 (one scale per sequence), ATE
as a percentage of the path (Sim(3)), point Acc — for one or more checkpoints, side by side on the same sequences.

    PYTHONPATH=. python bench/heldout_quality.py [--checkpoint DIR ...] [--sequences 24] [--frames 16]
        [--first-seed 1002000] [--texture periodic|noise] [--max-step-deg 60] [--cache full|stac|...]

Sequences: `make_sequence` of the held-out seeds HELD_OUT_START + 2000 + i by default (never drawn in training; not the
sample, not tests/test_demo.py's OTHER_SEED), at the model's training size, with the sample's texture and camera
steps unless told (`stac_jax.sample.SAMPLE_PATTERN`, `SAMPLE_MAX_STEP_DEG`), streamed with the full cache in
chunks of 1 (the training forward's causality), or with `--cache SPEC` (`stac`, `stac:NAME=VALUE`, `window:N`: the
`stac-jax reconstruct --cache` syntax) in that policy's own chunks, as the demo streams. The same scoring as
`stac-jax reconstruct` (`ground_truth.score`).
`--training-seeds` scores training seeds instead (from `--first-seed`, which is then a training seed; a data
seed's rooms are `stac_jax.train.data.sequence_seed`), for a gap between the rooms trained on and unseen ones.
Writes bench/out/heldout_quality.json (means and medians per checkpoint, and every sequence's numbers).
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np

import stac_jax
from stac_jax.cli import DEMO_CHECKPOINT
from stac_jax.config import CacheConfig
from stac_jax.eval.synthetic.scene import TexturePattern
from stac_jax.eval.synthetic.training import HELD_OUT_START, make_sequence
from stac_jax.ground_truth import GroundTruth, score
from stac_jax.sample import SAMPLE_MAX_STEP_DEG, SAMPLE_PATTERN

FIRST_SEED = HELD_OUT_START + 2000
HELD_OUT_END = 2**31  # seeds are int32 (stac_jax.eval.synthetic.training: [HELD_OUT_START, 2**31) held out)
TARGETS = {"abs_rel": 0.10, "delta_125": 0.90, "ate_percent": 5.0}


def held_out_seeds(first: int, count: int) -> list[int]:
    """The `count` consecutive seeds from `first`; refused if any of them is a training seed."""
    if first < HELD_OUT_START:
        raise ValueError(f"--first-seed {first} is a training seed (the held-out seeds start at {HELD_OUT_START})")
    return _seed_run(first, count, HELD_OUT_END, "the last seed")


def training_seeds(first: int, count: int) -> list[int]:
    """The `count` consecutive training seeds from `first` (`--training-seeds`: a score on rooms a model may have
    trained on, to set beside the held-out one); refused if any of them is held out."""
    if first < 0:
        raise ValueError(f"--first-seed must be >= 0, got {first}")
    return _seed_run(first, count, HELD_OUT_START, "the last training seed")


def _seed_run(first: int, count: int, end: int, last: str) -> list[int]:
    """[first, first + count), refused if empty or if it reaches `end` (`last` names the seed before it)."""
    if count < 1:
        raise ValueError(f"--sequences must be >= 1, got {count}")
    if first + count > end:
        raise ValueError(f"seeds {first}..{first + count - 1} pass {last} {end - 1}")
    return list(range(first, first + count))


def _truth(seq) -> GroundTruth:
    return GroundTruth(np.where(seq.valid, seq.depth, 0.0), seq.intrinsic.astype(np.float64),
                       seq.extrinsic.astype(np.float64))


def stream_setup(cache: str, frames: int) -> tuple[CacheConfig, int | None]:
    """The cache and chunk size a sequence streams with: `full` is the full cache in chunks of 1 (the training
    forward's causality); any other spec is `CacheConfig.parse`d and streams in its policy's own chunks (None)."""
    if cache == "full":
        return CacheConfig.full(frames), 1
    return CacheConfig.parse(cache, max_frames=frames), None


def evaluate(model, seeds, frames: int, size: int, pattern: TexturePattern = SAMPLE_PATTERN,
             max_step_deg: float = SAMPLE_MAX_STEP_DEG, cache: str = "full") -> list[dict]:
    config, chunk_size = stream_setup(cache, frames)
    rows = []
    for seed in seeds:
        seq = make_sequence(seed, frames, size, size, max_step_deg, pattern)
        out = list(stac_jax.stream(list(seq.images), model, config, chunk_size))
        pred = {f: np.stack([np.asarray(getattr(r, f)) for r in out]) for f in ("depth", "world_points", "extrinsic")}
        err = score(_truth(seq), pred["depth"], pred["world_points"], pred["extrinsic"])
        cam = err["camera"]
        rows.append(dict(seed=seed, abs_rel=err["depth"]["abs_rel"], delta_125=err["depth"]["delta_125"],
                         ate_percent=cam.get("ate_percent", float("nan")), ate_m=cam.get("ate_m", float("nan")),
                         ate_no_motion_percent=(100.0 * cam["ate_no_motion_m"] / cam["path_length_m"]
                                                if cam["path_length_m"] > 0 else float("nan")),
                         rpe_rot_deg=cam.get("rpe_rot_deg", float("nan")),
                         acc_m=err["points"].get("acc_m", float("nan"))))
    return rows


def summarise(rows: list[dict]) -> dict:
    keys = ("abs_rel", "delta_125", "ate_percent", "ate_no_motion_percent", "ate_m", "rpe_rot_deg", "acc_m")
    return {**{f"{k}_mean": float(np.nanmean([r[k] for r in rows])) for k in keys},
            **{f"{k}_median": float(np.nanmedian([r[k] for r in rows])) for k in keys}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", action="append", default=None, help="stac_jax checkpoint (repeatable; "
                    "default: the shipped model)")
    ap.add_argument("--sequences", type=int, default=24)
    ap.add_argument("--first-seed", type=int, default=FIRST_SEED,
                    help=f"seed of the first sequence (default {FIRST_SEED}; a held-out seed, >= {HELD_OUT_START})")
    ap.add_argument("--training-seeds", action="store_true",
                    help="score training seeds from --first-seed instead (a train/held-out gap: memorisation)")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--texture", choices=[p.value for p in TexturePattern], default=SAMPLE_PATTERN.value)
    ap.add_argument("--max-step-deg", type=float, default=SAMPLE_MAX_STEP_DEG)
    ap.add_argument("--cache", default="full",
                    help="full (chunks of 1, the default) or a `stac-jax reconstruct --cache` spec in its own chunks")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "heldout_quality.json"))
    args = ap.parse_args()
    pattern = TexturePattern(args.texture)
    try:
        stream_setup(args.cache, args.frames)
        seeds = (training_seeds if args.training_seeds else held_out_seeds)(args.first_seed, args.sequences)
    except ValueError as err:
        ap.error(str(err))
    results = {}
    for path in args.checkpoint or [DEMO_CHECKPOINT]:
        model = stac_jax.load(path)
        rows = evaluate(model, seeds, args.frames, model.config.img_size, pattern, args.max_step_deg, args.cache)
        results[path] = dict(summary=summarise(rows), sequences=rows)
        s = results[path]["summary"]
        print(f"{path}: AbsRel {s['abs_rel_mean']:.3f} (median {s['abs_rel_median']:.3f})  "
              f"delta<1.25 {s['delta_125_mean']:.3f}  ATE {s['ate_percent_mean']:.1f}% (median "
              f"{s['ate_percent_median']:.1f}%; no motion {s['ate_no_motion_percent_mean']:.1f}%)  "
              f"RPE rot {s['rpe_rot_deg_mean']:.2f} deg  Acc {s['acc_m_mean']:.3f} m",
              flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    cache_label = "full, chunk 1" if args.cache == "full" else f"{args.cache}, its own chunks"
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(dict(split="train" if args.training_seeds else "held_out", seeds=seeds, frames=args.frames,
                       texture=pattern.value, max_step_deg=args.max_step_deg, cache=cache_label,
                       targets=TARGETS, results=results),
                  f, indent=1)
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
