"""Where does the time of one `StacPolicy.update` go? Times each part, jitted on its own, at a given size.

    PYTHONPATH=. python bench/stac_update_profile.py [--layers 24 --heads 16 --size 392x518] [--scene room]
                                                     [--warm 2] [--repeats 2]

Warms the cache with `--warm` full updates of `bench/stac_update.py`'s synthetic outputs (scene `--scene`), then,
on the next chunk, times the parts of `StacPolicy.update` separately (each jitted alone, median of `--repeats`):
voxels (patch points, voxelize, assign_slots), temporal (scores, window, anchors, eviction), merge (Algorithm 1 on
the evicted tokens), retrieve (neighbour slots, touch, gather), and the whole update. Prints process CPU time
(a shared machine's load inflates wall time) and the flops/bytes XLA's cost analysis gives for each part, and writes bench/out/stac_update_profile.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "bench"))
if "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = "--xla_cpu_use_thunk_runtime=false"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import stac_jax  # noqa: E402
from stac_jax.cache.stac import StacPolicy  # noqa: E402
from stac_jax.config import CameraCacheMode, ModelConfig  # noqa: E402
from stac_jax.step import StreamShape  # noqa: E402
from stac_update import synth_out  # noqa: E402


def timed(name, fn, args, repeats, rows):
    """Compiles fn(*args) with args[0] donated (as in the step), runs it `repeats` times on fresh copies of
    args[0], records compile/run seconds and XLA's cost analysis."""
    jfn = jax.jit(fn, donate_argnums=(0,))
    t0 = time.perf_counter()
    comp = jfn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    times, cpus = [], []
    for _ in range(repeats):
        first = jax.block_until_ready(jax.tree.map(lambda x: jnp.array(x, copy=True), args[0]))
        t0, c0 = time.perf_counter(), time.process_time()
        res = jax.block_until_ready(comp(first, *args[1:]))
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    cost = comp.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else (cost or {})
    row = dict(part=name, run_s=float(np.median(times)), cpu_s=float(np.median(cpus)), compile_s=compile_s,
               flops=float(cost.get("flops", -1)), bytes_accessed=float(cost.get("bytes accessed", -1)))
    rows.append(row)
    print(f"  {name:10s} run {row['run_s']:8.3f} s  cpu {row['cpu_s']:8.3f} s  compile {compile_s:6.1f} s  flops {row['flops']:.3g}  "
          f"bytes {row['bytes_accessed']:.3g}", flush=True)
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--layers", type=int, default=24)
    ap.add_argument("--heads", type=int, default=16)
    ap.add_argument("--size", default="392x518")
    ap.add_argument("--chunk", type=int, default=4)
    ap.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    ap.add_argument("--budget-gb", type=float, default=0.5)
    ap.add_argument("--scene", choices=["room", "collapse", "spread"], default="room")
    ap.add_argument("--warm", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--lap", type=int, default=300)
    ap.add_argument("--parts", default="voxels,temporal,merge,retrieve,update")
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "out", "stac_update_profile.json"))
    args = ap.parse_args()
    height, width = (int(x) for x in args.size.split("x"))
    rel = ModelConfig.released()
    cfg = dataclasses.replace(rel, depth=args.layers, num_heads=args.heads, embed_dim=64 * args.heads,
                              enc_heads=args.heads, cam_heads=args.heads,
                              dpt_layers=tuple(min(i, args.layers - 1) for i in rel.dpt_layers))
    dtype = jnp.dtype(args.dtype)
    opts = stac_jax.CacheConfig.stac(store_budget_bytes=int(args.budget_gb * 1e9))
    policy = StacPolicy(cfg, opts, CameraCacheMode.PER_ITERATION, dtype)
    shape = StreamShape(1, args.chunk, height, width)
    cache = policy.init(shape)
    V = policy.voxel_slots()
    p = cfg.tokens_per_frame(height, width)
    n_spread = min(V, 4 * args.chunk * (p - cfg.patch_start_idx))
    print(f"L={cfg.depth} H={cfg.num_heads} {height}x{width} P={p} chunk {args.chunk} {args.dtype} V={V} "
          f"scene {args.scene}", flush=True)
    voxel_size = opts.stac_options.voxel_size

    def chunk(i, key):
        out = synth_out(cfg, cache, i * args.chunk, args.chunk, height, width, args.scene, args.lap, voxel_size,
                        n_spread, dtype, key)
        fi = jnp.arange(i * args.chunk, (i + 1) * args.chunk, dtype=jnp.int32)[None]
        return out, fi, jnp.ones(fi.shape, bool)

    step = jax.jit(lambda c, o, fi, fv: policy.update(c, o, fi, fv, shape), donate_argnums=(0,))
    key = jax.random.PRNGKey(0)
    for i in range(args.warm):
        key, sub = jax.random.split(key)
        t0 = time.perf_counter()
        cache, stats = step(cache, *chunk(i, sub))
        jax.block_until_ready(cache)
        print(f"  warm step {i}: {time.perf_counter() - t0:.1f} s, voxels {int(stats['active_voxels'][0])}",
              flush=True)
    key, sub = jax.random.split(key)
    out, fi, fv = chunk(args.warm, sub)
    o = policy.o
    r = policy.sizes(height, width)[3]
    stream_ok = jnp.any(fv, axis=1)
    now = jnp.max(jnp.where(fv, fi, -1), axis=1)
    parts = args.parts.split(",")
    rows = []
    store = cache.extra.store
    vox = timed("voxels", lambda st, out: policy._chunk_voxels(st, out, fv, now), (store, out), args.repeats, rows)
    store2, tok_slot, tok_code, ijk, has = vox
    if "temporal" in parts or "merge" in parts:
        tmp = timed("temporal", lambda c, out, s, cd: policy._temporal(c, out, fi, fv, stream_ok, s, cd),
                    (cache, out, tok_slot, tok_code), args.repeats, rows)
    if "merge" in parts:
        ev = (tmp.ev_slot, tmp.ev_code, tmp.ev_row, tmp.ev_score)
        n_ev = np.asarray(tmp.ev_slot >= 0).sum(-1)
        rows_ev = np.asarray(tmp.ev_slot).reshape(-1, tmp.ev_slot.shape[-1])
        biggest = max([np.bincount(x[x >= 0]).max() for x in rows_ev if (x >= 0).any()] or [0])
        print(f"  evicted tokens with a voxel per (layer, head): {n_ev.mean():.0f}; largest group {biggest}",
              flush=True)
        del tmp
        store3 = timed("merge", lambda st, ok, ov, *e: policy._merge_evicted(st, tmp_like(*e), ok, ov),
                       (store2, cache.agg.k, cache.agg.v) + ev,
                       args.repeats, rows)
        del store3
    if "retrieve" in parts:
        timed("retrieve", lambda st, ijk, has: policy._retrieve(st, ijk, has, now, r), (store2, ijk, has),
              args.repeats, rows)
    del store2
    if "update" in parts:
        timed("update", lambda c, out: policy.update(c, out, fi, fv, shape), (cache, out), args.repeats, rows)
    total = {x["part"]: x["run_s"] for x in rows}
    print("parts sum (without update): %.3f s" % sum(v for k, v in total.items() if k != "update"))
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(dict(L=cfg.depth, H=cfg.num_heads, size=[height, width], V=V, scene=args.scene, parts=rows), fh,
                  indent=1)
    print(f"wrote {args.out}")


class _Ev:
    def __init__(self, ev_slot, ev_code, ev_row, ev_score):
        self.ev_slot, self.ev_code, self.ev_row, self.ev_score = ev_slot, ev_code, ev_row, ev_score


def tmp_like(*e):
    return _Ev(*e)


if __name__ == "__main__":
    main()
