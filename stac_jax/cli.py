"""`stac-jax` command line: reconstruct | view | eval | train."""
from __future__ import annotations

import argparse
import os
import sys

ASSETS = os.path.join(os.path.dirname(__file__), "assets")
DEMO_FRAMES = os.path.join(ASSETS, "sample_frames")  # 16 frames of a held-out synthetic room + ground_truth.npz
DEMO_CHECKPOINT = os.path.join(ASSETS, "synthetic_model")  # the trained Causal-VGGT (docs/TRAINING.md)
TINY_CHECKPOINT = os.path.join(ASSETS, "tiny_stream3r")  # the random upstream tiny model (parity fixture)
TINY_FRAMES = os.path.join(ASSETS, "tiny_frames")  # 8 frames of 56x70: quick runs of the tiny model


def _version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError, version

        return version("stac-jax")
    except PackageNotFoundError:  # not installed (run from a checkout)
        from stac_jax import __version__

        return __version__


def _add_reconstruct(sub):
    p = sub.add_parser("reconstruct", help="stream images or a video into points, cameras, depths and a preview")
    p.add_argument("inputs", nargs="*", default=[DEMO_FRAMES],
                   help="a folder of images, a glob ('frames/*.jpg'), image files, or one video file "
                        "(default: the bundled sample frames)")
    p.add_argument("--checkpoint", default=DEMO_CHECKPOINT,
                   help="converted checkpoint directory (default: the bundled small model trained on synthetic "
                        "rooms)")
    p.add_argument("--out", required=True, help="output folder (written atomically)")
    p.add_argument("--cache", default="stac", help="stac | stac:NAME=VALUE,... (StacOptions fields) | window:N | full (default stac: bounded memory)")
    p.add_argument("--start", type=int, default=0, help="first frame (index into the sorted images / the video)")
    p.add_argument("--stride", type=int, default=1, help="use every N-th frame")
    p.add_argument("--max-frames", type=int, default=None, help="use at most this many frames")
    p.add_argument("--chunk-size", type=int, default=None, help="frames per step (default: 4 for stac, else 1)")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--conf-percentile", type=float, default=50.0,
                   help="per frame, keep points above this confidence percentile, in [0, 100)")
    p.add_argument("--max-points", type=int, default=2_000_000,
                   help="bound of points.ply: the voxel grid coarsens to stay under it (bounded host memory)")
    p.add_argument("--mode", default="crop", choices=["crop", "pad"], help="preprocessing of non-/14 sizes")
    p.add_argument("--points-from", default="depth", choices=["depth", "head"],
                   help="points.ply and the scored cloud: depth maps unprojected with the predicted cameras "
                        "(default, as VGGT's demos) or the point head's world points")
    p.add_argument("--checkpoint-every", type=int, default=64,
                   help="frames between resume checkpoints (at chunk boundaries)")
    p.add_argument("--force", action="store_true", help="replace existing results (or an interrupted run) whole")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run of the same --out")
    p.add_argument("--ground-truth", default=None, metavar="FILE",
                   help="ground_truth.npz of the input frames (format: stac_jax/ground_truth.py): print the error "
                        "against it and add it to stats.json (default: the input folder's ground_truth.npz, if "
                        "any, as the bundled sample has)")
    p.add_argument("--no-ground-truth", action="store_true", help="do not score against a ground truth")
    p.add_argument("--no-progress", action="store_true")


def _add_view(sub):
    p = sub.add_parser("view", help="serve a reconstruction in the browser (viser)")
    p.add_argument("out", help="a folder written by `stac-jax reconstruct`")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--max-points", type=int, default=500_000, help="points sent to the browser")


def _run_reconstruct(args) -> int:
    from stac_jax.export.point_source import parse_point_source
    from stac_jax.ground_truth import report_lines
    from stac_jax.reconstruct import AUTO, JobOptions, reconstruct

    if args.no_ground_truth and args.ground_truth is not None:
        raise ValueError("--ground-truth and --no-ground-truth exclude each other")
    truth = None if args.no_ground_truth else (args.ground_truth or AUTO)
    inputs = args.inputs[0] if len(args.inputs) == 1 else args.inputs
    options = JobOptions(cache=args.cache, chunk_size=args.chunk_size, dtype=args.dtype,
                         conf_percentile=args.conf_percentile, mode=args.mode, max_voxels=args.max_points,
                         checkpoint_every=args.checkpoint_every, points_from=parse_point_source(args.points_from))
    try:
        stats = reconstruct(inputs, args.checkpoint, args.out, options, start=args.start, stride=args.stride,
                            max_frames=args.max_frames, force=args.force, resume=args.resume,
                            progress=not args.no_progress, ground_truth=truth)
    except KeyboardInterrupt:
        print(f"interrupted: continue with the same command and --resume (or start again with --force)",
              file=sys.stderr)
        return 130
    print(f"wrote {args.out}: {stats['frames']} frames, {stats['points_written']} points, "
          f"{stats['fps']:.2f} frames/s (points.ply, trajectory.txt, sparse/0/, scene.glb, preview.png, "
          "frames/, stats.json)")
    if "ground_truth" in stats:
        print("\n".join(report_lines(stats["ground_truth"])))
    if os.path.abspath(args.checkpoint) == os.path.abspath(TINY_CHECKPOINT):
        print("note: the tiny model has RANDOM weights, so the geometry is meaningless; convert the released "
              "checkpoint (see README) for real reconstructions")
    elif os.path.abspath(args.checkpoint) == os.path.abspath(DEMO_CHECKPOINT):
        print("note: the bundled model is small and was trained only on synthetic rooms (docs/TRAINING.md); for "
              "real photos and videos convert a released checkpoint (see README)")
    return 0


def _run_view(args) -> int:
    try:
        import viser  # noqa: F401
    except ImportError:
        raise ValueError("stac-jax view needs viser: pip install 'stac-jax[view]'") from None
    from stac_jax.viewer import serve

    serve(args.out, port=args.port, max_points=args.max_points)
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["train"]:  # its own parser (stac_jax/train/cli.py)
        from stac_jax.train.cli import main as train_main

        return train_main(argv[1:])
    ap = argparse.ArgumentParser(prog="stac-jax", description="STAC streaming 3D reconstruction in JAX")
    ap.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = ap.add_subparsers(dest="command", required=True)
    _add_reconstruct(sub)
    _add_view(sub)
    sub.add_parser("train", help="train a small Causal-VGGT on synthetic scenes (`stac-jax train --help`)")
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
        if args.command == "view":
            return _run_view(args)
        if args.command == "eval" and run_eval_cli is not None:
            return int(run_eval_cli(args) or 0)
    except (ValueError, TypeError, OSError) as e:  # one clean line for every bad input or path
        print(f"error: {e}", file=sys.stderr)
        return 2
    ap.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
