"""Can STAC's retrieval find the first visit's voxels on a revisit? How far the model's own points move between visits.

    PYTHONPATH=bench:. python bench/revisit_drift.py [--checkpoint DIR] [--scenes 12] [--scene-seed 1016000] \
        [--policies stac,full,window8] [--out bench/results/revisit_drift.json]

The long loops of `bench/quality_vs_memory.py` orbit with a period of `frames / loops` frames (100 at 300 frames
and 3 loops): frame i and frame i + period are taken from the same camera pose and see the same surfaces at the
same pixels. STAC puts each confident patch token into the voxel of its predicted point (the point head's, at
the patch centre, in the model's units: the first camera's frame at the model's scale), and retrieves for the next
step the voxels within `retrieval_radius` voxels of the chunk's predicted points. So on a revisit it finds the
voxel a patch was merged into on the first visit only if the model puts the same surface point at nearly the same
place both times. For every patch of every frame of the later loops this measures that: the distance between its
predicted point and the same patch's predicted point one (and two) periods earlier (a self-consistent model: 0), in
the model's units and in voxels, and the fraction of patches whose two voxels lie within the retrieval radius of
each other (Chebyshev distance of the voxel indices <= radius): those for which retrieval can reach the voxel of
their first visit. For the patches that pass STAC's confidence gate both times (the only ones given a voxel) and
for all patches. Per policy, since the cache changes what the model predicts. Writes the JSON to --out.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np

import quality_vs_memory as qvm  # bench/ is on sys.path when this script runs
import stac_jax
from stac_jax.cache.stac import patch_points
from stac_jax.config import StacOptions
from stac_jax.eval.harness import stream_sequence
from stac_jax.eval.synthetic.scene import TexturePattern

DEFAULT_JSON = os.path.join(os.path.dirname(__file__), "out", "revisit_drift.json")


@dataclasses.dataclass(frozen=True)
class PairStats:
    """Distances between the predicted points of one patch `lag` frames apart, over the pairs of a stream."""

    lag: int
    pairs: int  # patch pairs counted
    median: float  # model units
    p25: float
    p75: float
    median_voxels: float
    within_radius: float  # fraction of pairs whose voxels are <= radius apart (Chebyshev, in voxel indices)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def pair_stats(points: np.ndarray, ok: np.ndarray, lag: int, voxel_size: float, radius: int) -> PairStats:
    """points [S, N, 3] per-patch predictions, ok [S, N] bool: every pair (frame i, patch n), (i - lag, n) with
    both ok."""
    if points.ndim != 3 or points.shape[-1] != 3 or ok.shape != points.shape[:2]:
        raise ValueError(f"points must be [S, N, 3] and ok [S, N], got {points.shape} and {ok.shape}")
    if not 0 < lag < points.shape[0]:
        raise ValueError(f"lag must be in (0, {points.shape[0]}), got {lag}")
    now, before = points[lag:], points[:-lag]
    both = ok[lag:] & ok[:-lag]
    dist = np.linalg.norm(now - before, axis=-1)[both]
    cells = np.abs(np.floor(now / voxel_size) - np.floor(before / voxel_size)).max(axis=-1)[both]
    if dist.size == 0:
        return PairStats(lag, 0, *(float("nan"),) * 5)
    q25, q50, q75 = np.percentile(dist, [25, 50, 75])
    return PairStats(lag, int(dist.size), float(q50), float(q25), float(q75), float(q50 / voxel_size),
                     float(np.mean(cells <= radius)))


def period_of(frames: int, loops: float) -> int:
    """Frames per orbit; refused unless whole (the pairs must be the same pose)."""
    period = frames / loops
    if abs(period - round(period)) > 1e-9 or round(period) >= frames:
        raise ValueError(f"frames / loops must be a whole number of frames below frames, got {period}")
    return int(round(period))


def run_one(model, stream, policy, period: int, dtype: str) -> dict:
    cache = policy.cache_config(len(stream.frames), None)
    options = cache.stac_options or StacOptions()  # a frame policy: STAC's defaults say what its voxels would be
    chunk = cache.default_chunk_size()
    log, confs = [], []
    t0 = time.perf_counter()
    out = stream_sequence(stream.frames, model, cache, qvm.recording_stream(log, confs), chunk_size=chunk,
                          dtype=dtype, keep_points=True, warmup=chunk)
    conf = np.stack([np.asarray(c, np.float32).reshape(stream.frames.shape[1:3]) for c in confs])
    points = np.asarray(out.world_points, np.float32).reshape(*stream.frames.shape[:3], 3)
    pts, cf = (np.asarray(a) for a in patch_points(points, conf, model.config.patch_size))
    gated = cf > options.conf_threshold
    every = np.ones_like(gated)
    res = dict(policy=policy.name, scene_seed=stream.seed, chunk=chunk, seconds=time.perf_counter() - t0,
               gate_pass=float(gated.mean()),
               median_point_norm=float(np.median(np.linalg.norm(pts, axis=-1))))
    for lag in (period, 2 * period):
        if lag < len(stream.frames):
            res[f"gated_lag{lag}"] = pair_stats(pts, gated, lag, options.voxel_size, options.retrieval_radius).as_dict()
            res[f"all_lag{lag}"] = pair_stats(pts, every, lag, options.voxel_size, options.retrieval_radius).as_dict()
    return res


def summarise(runs: list[dict]) -> dict:
    """Means over the scenes of each per-scene number."""
    keys = [k for k in runs[0] if k.startswith(("gated_lag", "all_lag"))]
    out = dict(scenes=len(runs), gate_pass=float(np.mean([r["gate_pass"] for r in runs])),
               median_point_norm=float(np.mean([r["median_point_norm"] for r in runs])))
    for k in keys:
        out[k] = {f: float(np.nanmean([r[k][f] for r in runs])) for f in ("median", "median_voxels", "within_radius")}
    return out


def main(argv=None) -> dict:
    args = parse_args(argv)
    period = args.period
    options = StacOptions()
    model = stac_jax.load(args.checkpoint)
    policies = [qvm.BY_NAME[n] for n in args.policies]
    runs = {p.name: [] for p in policies}
    for i in range(args.scenes):
        stream = qvm.make_long_stream(args.scene_seed + i, args.frames, args.height, args.width, args.loops,
                                      TexturePattern(args.texture))
        for p in policies:
            r = run_one(model, stream, p, period, args.dtype)
            runs[p.name].append(r)
            lag = f"gated_lag{period}"
            print(f"seed {stream.seed} {p.name}: gate pass {r['gate_pass']:.2f}, revisit drift (gated) median "
                  f"{r[lag]['median']:.3f} units = {r[lag]['median_voxels']:.1f} voxels, within radius "
                  f"{r[lag]['within_radius']:.2f} ({r['seconds']:.0f} s)", flush=True)
    result = dict(config=dict(checkpoint=os.path.abspath(args.checkpoint), frames=args.frames, loops=args.loops,
                              period=period, height=args.height, width=args.width, texture=args.texture,
                              scene_seed=args.scene_seed, scenes=args.scenes, dtype=args.dtype,
                              voxel_size=options.voxel_size, retrieval_radius=options.retrieval_radius,
                              conf_threshold=options.conf_threshold),
                  runs=runs, summary={name: summarise(r) for name, r in runs.items()})
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    qvm.save_json(args.out, result)
    for name, s in result["summary"].items():
        print(name, {k: v for k, v in s.items()})
    print(f"wrote {args.out}")
    return result


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="stac_jax checkpoint (default: the shipped demo model)")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--loops", type=float, default=3.0)
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--scene-seed", type=int, default=qvm.synth.HELD_OUT_START)
    ap.add_argument("--height", type=int, default=112)
    ap.add_argument("--width", type=int, default=112)
    ap.add_argument("--texture", choices=[p.value for p in TexturePattern], default=qvm.SAMPLE_PATTERN.value)
    ap.add_argument("--policies", type=lambda s: [n for n in s.split(",") if n], default=["stac", "full", "window8"])
    ap.add_argument("--dtype", default="float32", choices=sorted(qvm.DTYPES))
    ap.add_argument("--out", default=DEFAULT_JSON)
    args = ap.parse_args(argv)
    unknown = [n for n in args.policies if n not in qvm.BY_NAME or qvm.BY_NAME[n].kind == "window_eq"]
    if unknown or not args.policies:
        raise SystemExit(f"unknown policies {unknown}; choose from "
                         f"{[n for n, p in qvm.BY_NAME.items() if p.kind != 'window_eq']}")
    if args.scenes < 1:
        ap.error("--scenes must be >= 1")
    try:
        args.period = period_of(args.frames, args.loops)
    except ValueError as err:
        ap.error(f"--frames {args.frames} --loops {args.loops}: {err}")
    if args.checkpoint is None:
        from stac_jax.cli import DEMO_CHECKPOINT

        args.checkpoint = DEMO_CHECKPOINT
    return args


if __name__ == "__main__":
    main()
