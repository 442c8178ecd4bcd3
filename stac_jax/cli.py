"""`stac-jax` command line: reconstruct | eval."""
from __future__ import annotations

import argparse
import os
import sys

ASSETS = os.path.join(os.path.dirname(__file__), "assets")
DEMO_FRAMES = os.path.join(ASSETS, "sample_frames")
DEMO_CHECKPOINT = os.path.join(ASSETS, "tiny_stream3r")


def _add_reconstruct(sub):
    p = sub.add_parser("reconstruct", help="stream a folder of images into points, trajectory and depths")
    p.add_argument("images_dir", nargs="?", default=DEMO_FRAMES, help="folder of images (default: bundled sample)")
    p.add_argument("--checkpoint", default=DEMO_CHECKPOINT,
                   help="converted checkpoint directory (default: the bundled tiny random model)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--cache", default="full", help="full | window:N | stac (default full)")
    p.add_argument("--max-frames", type=int, default=None, help="capacity of the full cache (default: #images)")
    p.add_argument("--chunk-size", type=int, default=None, help="frames per step (default: 4 for stac, else 1)")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--conf-percentile", type=float, default=50.0, help="keep points above this confidence percentile")
    p.add_argument("--mode", default="crop", choices=["crop", "pad"], help="preprocessing of non-/14 sizes")
    p.add_argument("--force", action="store_true", help="write into a non-empty output directory")
    p.add_argument("--no-progress", action="store_true")


def _run_reconstruct(args) -> int:
    from stac_jax.config import CacheConfig
    from stac_jax.io import list_images
    from stac_jax.reconstruct import reconstruct

    n = len(list_images(args.images_dir))
    cache = CacheConfig.parse(args.cache, max_frames=args.max_frames or max(n, 1))
    stats = reconstruct(args.images_dir, args.checkpoint, args.out, cache, chunk_size=args.chunk_size,
                        dtype=args.dtype, conf_percentile=args.conf_percentile, mode=args.mode, force=args.force,
                        progress=not args.no_progress)
    print(f"wrote {args.out}: {stats['frames']} frames, {stats['points_written']} points, "
          f"{stats['fps']:.2f} frames/s (points.ply, trajectory.txt, depth/, stats.json)")
    if os.path.abspath(args.checkpoint) == os.path.abspath(DEMO_CHECKPOINT):
        print("note: the bundled model is a tiny RANDOM model, so the geometry is meaningless; convert the released "
              "checkpoint (see README) for real reconstructions")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="stac-jax", description="STAC streaming 3D reconstruction in JAX")
    sub = ap.add_subparsers(dest="command", required=True)
    _add_reconstruct(sub)
    try:
        from stac_jax.eval.harness import add_eval_subparser, run_eval_cli
    except ImportError:
        run_eval_cli = None
    else:
        add_eval_subparser(sub)
    args = ap.parse_args(argv)
    try:
        if args.command == "reconstruct":
            return _run_reconstruct(args)
        if args.command == "eval" and run_eval_cli is not None:
            return int(run_eval_cli(args) or 0)
    except (ValueError, TypeError, FileExistsError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    ap.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
