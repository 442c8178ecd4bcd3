"""The bundled demo: sample frames with their ground truth, and the trained default model.

    python -m stac_jax.sample frames                 # re-render stac_jax/assets/sample_frames/ (deterministic)
    python -m stac_jax.sample model EXPORT_DIR       # copy a trained export (stac_jax.train's final/) into
                                                     # stac_jax/assets/synthetic_model/, the default model
    python -m stac_jax.sample readme out/demo/stats.json   # quote that run's error in README.md (from a checkout)

The sample is `SAMPLE_FRAMES` frames of the randomised synthetic room of seed `SAMPLE_SEED`
(`stac_jax.eval.synthetic.training.make_sequence`), a held-out seed (>= 10**6: never drawn in training), at
the model's training size. It was chosen by looking at the scenes, not at the model's error on them: a room
with several boxes; with the noise texture and camera steps <= 30 degrees (SAMPLE_PATTERN, SAMPLE_MAX_STEP_DEG)
the camera turns ~9 degrees per frame (about 140 degrees round the room in 16 frames, a 5.5 m path).
`ground_truth.npz` next to the PNGs is its exact ground truth (`stac_jax.ground_truth`), so
`stac-jax reconstruct` on the sample prints its own error.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import textwrap

import numpy as np

from stac_jax.eval.synthetic.scene import TexturePattern
from stac_jax.eval.synthetic.training import HELD_OUT_START, make_sequence
from stac_jax.ground_truth import FILE_NAME, save_ground_truth

ASSETS = os.path.join(os.path.dirname(__file__), "assets")
SAMPLE_DIR = os.path.join(ASSETS, "sample_frames")
MODEL_DIR = os.path.join(ASSETS, "synthetic_model")
SAMPLE_SEED = 1_000_506  # held out (>= HELD_OUT_START)
SAMPLE_FRAMES = 16  # 4 chunks of 4 (STAC's default chunk)
SAMPLE_SIZE = 112  # the shipped model's training frame size (H = W)
# the held-out rooms the shipped model is shown and judged on (the sample, bench/heldout_quality.py,
# bench/quality_vs_memory.py): the surfaces' texture and the largest camera step per frame (`random_loop`)
SAMPLE_PATTERN = TexturePattern.NOISE
SAMPLE_MAX_STEP_DEG = 30.0
MAX_MODEL_BYTES = 40 * 2**20


def frame_name(i: int) -> str:
    return f"frame_{i:03d}.png"


def render_sample(seed: int = SAMPLE_SEED, frames: int = SAMPLE_FRAMES, size: int = SAMPLE_SIZE,
                  pattern: TexturePattern = SAMPLE_PATTERN, max_step_deg: float = SAMPLE_MAX_STEP_DEG):
    """-> (uint8 frames [S, H, W, 3], the `TrainSequence` with its ground truth)."""
    if seed < HELD_OUT_START:
        raise ValueError(f"seed {seed} is a training seed; the sample must be held out (>= {HELD_OUT_START})")
    seq = make_sequence(seed, frames, size, size, max_step_deg, TexturePattern(pattern))
    return np.clip(np.round(seq.images * 255.0), 0, 255).astype(np.uint8), seq


def write_sample(out_dir=SAMPLE_DIR, seed: int = SAMPLE_SEED, frames: int = SAMPLE_FRAMES,
                 size: int = SAMPLE_SIZE, pattern: TexturePattern = SAMPLE_PATTERN,
                 max_step_deg: float = SAMPLE_MAX_STEP_DEG) -> list[str]:
    """Write `frame_NNN.png` and `ground_truth.npz` into `out_dir`, replacing the PNGs and ground truth that
    were there (nothing else in it is touched). Returns the written paths."""
    from PIL import Image

    pattern = TexturePattern(pattern)
    images, seq = render_sample(seed, frames, size, pattern, max_step_deg)
    os.makedirs(out_dir, exist_ok=True)
    for name in os.listdir(out_dir):
        if (name.startswith("frame_") and name.endswith(".png")) or name == FILE_NAME:
            os.remove(os.path.join(out_dir, name))
    names = [frame_name(i) for i in range(frames)]
    paths = []
    for name, img in zip(names, images):
        paths.append(os.path.join(out_dir, name))
        Image.fromarray(img).save(paths[-1], optimize=True)
    depth = np.where(seq.valid, seq.depth, 0.0)
    meta = {"generator": "stac_jax.eval.synthetic.training.make_sequence", "seed": seed, "split": "held_out",
            "frames": frames, "height": size, "width": size, "texture": pattern.value,
            "max_step_deg": float(max_step_deg), "units": "metres",
            "made_by": "python -m stac_jax.sample frames"}
    paths.append(os.path.join(out_dir, FILE_NAME))
    save_ground_truth(paths[-1], depth, seq.intrinsic, seq.extrinsic, names, meta)
    return paths


def _tree_bytes(path: str) -> int:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(path) for f in files)


def install_model(export_dir, dest=MODEL_DIR) -> dict:
    """Copy a stac-jax checkpoint (a training run's `final/`) to `dest` after checking that it loads and fits the
    repository (<= 40 MB); records where it came from in its `stac_jax.json`. Returns that description."""
    import stac_jax
    from stac_jax.checkpoint import META, read_meta

    export_dir = os.fspath(export_dir)
    meta = read_meta(export_dir)  # a clear error for a directory that is not a checkpoint
    size = _tree_bytes(export_dir)
    if size > MAX_MODEL_BYTES:
        raise ValueError(f"{export_dir} holds {size / 2**20:.1f} MiB; the bundled model must be <= 40 MiB")
    stac_jax.load(export_dir)  # params restore against the config
    training = meta.get("training", {})
    meta["source"] = (f"stac_jax.train ({training.get('total_steps', training.get('steps', '?'))} steps) on randomised synthetic rooms at "
                      f"{training.get('config', {}).get('data', {}).get('height', '?')}px (docs/TRAINING.md); "
                      "never trained on real images")
    partial = os.path.abspath(dest) + ".partial"
    shutil.rmtree(partial, ignore_errors=True)
    shutil.copytree(export_dir, partial)
    with open(os.path.join(partial, META), "w") as f:
        json.dump(meta, f, indent=1)
    stac_jax.load(partial)
    old = os.path.abspath(dest) + ".old"
    if os.path.exists(dest):
        os.rename(dest, old)
    os.rename(partial, dest)
    shutil.rmtree(old, ignore_errors=True)
    return meta


README_START, README_END = "<!-- demo-error", "<!-- /demo-error -->"


def readme_block(stats: dict) -> str:
    """The README's quote of the first command's error (`stats`: its stats.json)."""
    from stac_jax.ground_truth import report_lines

    err = dict(stats["ground_truth"])
    err["file"] = ".../stac_jax/assets/sample_frames/" + FILE_NAME
    d, c, p = err["depth"], err["camera"], err["points"]
    steps = read_model_steps(stats["checkpoint"])
    met = [d["abs_rel"] <= 0.10, d["delta_125"] >= 0.90, c.get("ate_percent", float("inf")) <= 5.0]
    verdict = ("meets all three" if all(met) else f"meets {sum(met)} of the three" if any(met) else "meets none")
    prose = (f"That is depth AbsRel {d['abs_rel']:.3f} and δ<1.25 {d['delta_125']:.3f} after one scale for the whole "
        f"sequence, camera ATE {c['ate_percent']:.1f}% of the {c['path_length_m']:.2f} m path after a Sim(3) "
        f"alignment (a prediction without motion scores {c['ate_no_motion_m']:.2f} m, this one {c['ate_m']:.2f} m), "
        f"and the accuracy / completeness of the cloud ({CLOUD_NAMES[p.get('source', 'head')]}: Acc "
        f"{p['acc_m']:.2f} m, Comp {p['comp_m']:.2f} m) "
        f"after median scaling and ICP, for the model after {steps} training steps. Issue 8's targets for held-out "
        f"sequences (AbsRel <= 0.10, δ<1.25 >= 0.90, ATE <= 5%): this sample {verdict}.")
    return "\n".join(["```", *report_lines(err), "```", "", textwrap.fill(prose, 115, break_on_hyphens=False), ""])


CLOUD_NAMES = {"depth": "the depth maps unprojected with the predicted cameras", "head": "the point head's"}


def read_model_steps(checkpoint) -> int | str:
    from stac_jax.checkpoint import read_meta

    training = read_meta(checkpoint).get("training", {})
    return training.get("total_steps", training.get("steps", "?"))


def update_readme(stats_path, readme: str = "README.md") -> None:
    """Replace the README's quoted error (between its demo-error markers) with the run's of `stats_path`."""
    with open(stats_path) as f:
        stats = json.load(f)
    if "ground_truth" not in stats:
        raise ValueError(f"{stats_path} has no ground_truth: run `stac-jax reconstruct --out out/demo` first")
    with open(readme) as f:
        text = f.read()
    i, j = text.find(README_START), text.find(README_END)
    if i < 0 or j < i:
        raise ValueError(f"{readme} has no {README_START} ... {README_END} markers")
    i = text.index("\n", i) + 1
    with open(readme, "w") as f:
        f.write(text[:i] + readme_block(stats) + "\n" + text[j:])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m stac_jax.sample", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    f = sub.add_parser("frames", help="render the sample frames and their ground truth")
    f.add_argument("--out", default=SAMPLE_DIR)
    f.add_argument("--seed", type=int, default=SAMPLE_SEED)
    f.add_argument("--frames", type=int, default=SAMPLE_FRAMES)
    f.add_argument("--size", type=int, default=SAMPLE_SIZE)
    f.add_argument("--texture", choices=[p.value for p in TexturePattern], default=SAMPLE_PATTERN.value)
    f.add_argument("--max-step-deg", type=float, default=SAMPLE_MAX_STEP_DEG)
    m = sub.add_parser("model", help="install a trained export as the bundled default model")
    m.add_argument("export", help="a stac-jax checkpoint directory, e.g. a training run's final/")
    m.add_argument("--out", default=MODEL_DIR)
    r = sub.add_parser("readme", help="quote a run's error on the sample in README.md (run from the repository)")
    r.add_argument("stats", help="stats.json of `stac-jax reconstruct --out out/demo`")
    r.add_argument("--readme", default="README.md")
    args = ap.parse_args(argv)
    try:
        if args.what == "frames":
            paths = write_sample(args.out, args.seed, args.frames, args.size, TexturePattern(args.texture),
                                 args.max_step_deg)
            total = sum(os.path.getsize(p) for p in paths)
            print(f"wrote {len(paths) - 1} frames and {FILE_NAME} to {args.out} ({total / 1024:.0f} KiB, seed "
                  f"{args.seed})")
        elif args.what == "readme":
            update_readme(args.stats, args.readme)
            print(f"updated {args.readme} from {args.stats}")
        else:
            meta = install_model(args.export, args.out)
            print(f"installed {args.export} as {args.out} ({_tree_bytes(args.out) / 2**20:.1f} MiB): "
                  f"{meta['source']}")
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
