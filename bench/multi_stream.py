"""Frames per second for B streams advancing together in one compiled step, and the gain of the pipelined
(asynchronous) host loop over the synchronous one, measured side by side in one run.

    python bench/multi_stream.py                       # tiny bundled model + a mid-size random model (C=256, L=8)
    python bench/multi_stream.py --models tiny --batches 1 2 4 8 --frames 24 --cache window:4

For each model and each B in --batches, `stac_jax.stream_many` streams B videos of --frames uint8 frames each
(the bundled sample frames, cycled; stream i rolled by i pixels so the videos differ) with chunk --chunk. A first
pass compiles and warms up; then the timed passes alternate `overlap=True` (chunk k+1 read, preprocessed and
dispatched before chunk k's outputs are copied to the host) and `overlap=False` (dispatch, wait, convert, read),
over every B inside each of --repeats rounds, so all configurations see the same machine load. frames/s = B * frames / wall time of one pass (median).

Prints a table and writes JSON to bench/out/multi_stream.json.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import statistics
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

import stac_jax  # noqa: E402
from stac_jax.checkpoint import Model, param_shapes  # noqa: E402
from bench.stream_latency import make_frames  # noqa: E402
from stac_jax.cli import TINY_CHECKPOINT  # noqa: E402

OUT = ROOT / "bench" / "out"
MID = stac_jax.ModelConfig(embed_dim=256, depth=8, num_heads=4, enc_depth=4, enc_heads=4, dpt_features=64,
                           dpt_out_channels=(32, 64, 128, 128), dpt_layers=(1, 3, 5, 7), cam_trunk_depth=2,
                           cam_heads=4)


def random_model(cfg: stac_jax.ModelConfig, seed: int = 0) -> Model:
    """Random weights (N(0, 0.02); norm scales 1) of the right shapes: enough to time a forward pass."""
    rng = np.random.default_rng(seed)

    def leaf(path, s):
        if jax.tree_util.keystr(path).endswith("['scale']"):
            return np.ones(s.shape, np.float32)
        return (0.02 * rng.standard_normal(s.shape)).astype(np.float32)

    return Model(jax.tree_util.tree_map_with_path(leaf, param_shapes(cfg, stacked=True)), cfg)  # the model layout


def videos(b: int, n: int, height: int, width: int) -> list[list[np.ndarray]]:
    """b different videos of n uint8 frames (stream i: the sample frames rolled by i pixels)."""
    frames = make_frames(n, height, width)
    return [[np.roll(f, i, axis=1) for f in frames] for i in range(b)]


def one_pass(model, vids, cache, chunk, overlap) -> float:
    start = time.perf_counter()
    count = sum(1 for _ in stac_jax.stream_many(vids, model, cache=cache, chunk_size=chunk, overlap=overlap))
    wall = time.perf_counter() - start
    assert count == sum(len(v) for v in vids)
    return wall


def bench_model(name, model, args) -> list[dict]:
    """Compile every B first, then time the passes interleaved (B and overlap vary inside each repeat), so every
    configuration sees the same machine load."""
    cache = stac_jax.CacheConfig.parse(args.cache, max_frames=args.frames)
    vids, compile_s = {}, {}
    for b in args.batches:
        vids[b] = videos(b, args.frames, args.height, args.width)
        t0 = time.perf_counter()
        one_pass(model, [v[: args.chunk] for v in vids[b]], cache, args.chunk, True)  # compile + warm up
        compile_s[b] = time.perf_counter() - t0
    walls = {(b, o): [] for b in args.batches for o in (True, False)}
    for _ in range(args.repeats):
        for b in args.batches:
            for overlap in (True, False):
                walls[b, overlap].append(one_pass(model, vids[b], cache, args.chunk, overlap))
    rows = []
    for b in args.batches:
        fa, fs = (b * args.frames / statistics.median(walls[b, o]) for o in (True, False))
        rows.append(dict(model=name, cache=args.cache, batch=b, fps_async=fa, fps_sync=fs, async_gain=fa / fs,
                         compile_s=compile_s[b], walls_async=walls[b, True], walls_sync=walls[b, False]))
    for r in rows:
        r["speedup_vs_b1"] = r["fps_async"] / rows[0]["fps_async"]
        r["speedup_vs_b1_sync"] = r["fps_sync"] / rows[0]["fps_sync"]
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", default=["tiny", "mid"], choices=["tiny", "mid"])
    p.add_argument("--batches", nargs="+", type=int, default=[1, 2, 4, 8])
    p.add_argument("--frames", type=int, default=16, help="frames per stream")
    p.add_argument("--chunk", type=int, default=4)
    p.add_argument("--cache", default="stac", help="full | window:N | stac (default stac)")
    p.add_argument("--height", type=int, default=56)
    p.add_argument("--width", type=int, default=70)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=str(OUT / "multi_stream.json"))
    args = p.parse_args(argv)
    models = {"tiny": lambda: stac_jax.load(TINY_CHECKPOINT), "mid": lambda: random_model(MID)}
    rows = []
    for name in args.models:
        rows += bench_model(name, models[name](), args)
    print("\nmodel cache     B  fr/s async  fr/s sync  xB=1 (async, sync)  async/sync")
    for r in rows:
        print(f"{r['model']:5s} {r['cache']:8s} {r['batch']:2d}  {r['fps_async']:10.1f} {r['fps_sync']:10.1f}  "
              f"{r['speedup_vs_b1']:5.2f} {r['speedup_vs_b1_sync']:5.2f}  {r['async_gain']:10.2f}")
    meta = dict(machine=platform.platform(), cpus=os.cpu_count(), jax=jax.__version__, backend=jax.default_backend(),
                load_avg=os.getloadavg(), args=vars(args), date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
