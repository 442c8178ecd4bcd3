"""Long STAC streams: 10,000 frames of the bundled tiny model, and a 300-frame room orbit at 518×392.

    python bench/stac_long_stream.py tiny  [--frames 10000] [--max-voxels 32] [--every 100]
    python bench/stac_long_stream.py orbit [--frames 300] [--lap 300] [--layers 1] [--max-voxels 0] [--out JSON]

`tiny`: the bundled tiny model (random weights) on CPU through `stac_jax.Session`, frames cycling through the
bundled samples with a drift (a camera that revisits), a deliberately small voxel table so the full-store policy
(evict least recently used) is engaged. Checks one compilation, constant `device_bytes`, finite outputs, and
prints the evicted voxel / dropped token counts.

`orbit`: `StacPolicy.update` alone on synthetic outputs (random keys, uniform column sums, world points of a camera
orbiting inside a 3×3×3 room, one lap per `--lap` frames (default `--frames`: one lap); see bench/stac_update.py) at 518×392, chunk 4, bf16. The
table logic (voxels, eviction, dropping) does not depend on the depth, so `--layers 1` runs it quickly with the
voxel capacity V that the DEFAULT budget (`StacOptions.store_budget_bytes`) buys at the released size (L=24, bf16)
unless `--max-voxels` is given. Prints active voxels, kv_bytes_total, evicted voxels and dropped tokens per step.

Both write JSON under bench/out/.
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
from stac_jax.config import CameraCacheMode, ModelConfig, StacOptions  # noqa: E402


def write_json(path, obj):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(path + ".tmp", path)
    print(f"wrote {path}")


def run_tiny(args):
    from stac_memory import frames_for  # the bundled frames with a drift

    from stac_jax.cli import TINY_CHECKPOINT
    from stac_jax.session import clear_step_cache

    model = stac_jax.load(TINY_CHECKPOINT)
    base = frames_for(64, (56, 70))
    clear_step_cache()
    cache = stac_jax.CacheConfig.stac(max_voxels=args.max_voxels, conf_threshold=1.0)
    session = stac_jax.Session(model, cache=cache)
    rows, device_bytes, finite = [], set(), True
    t0 = time.perf_counter()
    for i in range(args.frames):
        for r in session.push(base[i % len(base)]):
            device_bytes.add(r.stats["device_bytes"])
            finite &= bool(np.all(np.isfinite(r.world_points)) and np.all(np.isfinite(r.pose_enc)))
            if r.index % args.every == args.every - 1:
                s = r.stats
                rows.append(dict(index=r.index, step_ms=s["step_ms"], active_voxels=s["active_voxels"],
                                 evicted_voxels=s["evicted_voxels"], dropped_tokens=s["dropped_tokens"],
                                 kv_bytes_total=int(s["kv_bytes_total"]), device_bytes=s["device_bytes"]))
                print(f"frame {r.index + 1:6d}  {s['step_ms']:7.1f} ms/step  voxels {s['active_voxels']:4d}  "
                      f"evicted {s['evicted_voxels']:7d}  dropped {s['dropped_tokens']:7d}  "
                      f"kv_total {s['kv_bytes_total'] / 1e6:7.2f} MB  traces {session.traces}", flush=True)
    session.flush()
    res = dict(frames=args.frames, traces=session.traces, device_bytes=sorted(device_bytes), finite=finite,
               wall_s=time.perf_counter() - t0, max_voxels=args.max_voxels, series=rows)
    print(f"{args.frames} frames in {res['wall_s']:.0f} s: {session.traces} compilation(s), device_bytes "
          f"{sorted(device_bytes)}, finite {finite}, evicted voxels {rows[-1]['evicted_voxels'] if rows else 0}")
    write_json(os.path.join(ROOT, "bench", "out", "stac_long_stream_tiny.json"), res)


def run_orbit(args):
    from stac_update import synth_out

    from stac_jax.cache.stac import StacPolicy
    from stac_jax.step import StreamShape

    released = ModelConfig.released()
    dtype = jnp.bfloat16
    default = StacOptions()
    v_default = default.voxel_slots(released.depth, released.num_heads, released.head_dim, dtype)
    v = args.max_voxels or v_default
    cfg = dataclasses.replace(released, depth=args.layers,
                              dpt_layers=tuple(min(i, args.layers - 1) for i in released.dpt_layers))
    policy = StacPolicy(cfg, stac_jax.CacheConfig.stac(max_voxels=v, store_budget_bytes=1 << 50),
                        CameraCacheMode.PER_ITERATION, dtype)
    h, w, chunk = 392, 518, 4
    shape = StreamShape(1, chunk, h, w)
    cache = jax.jit(lambda: policy.init(shape))()  # distinct buffers (donatable) without a second copy
    step = jax.jit(lambda c, o, fi: policy.update(c, o, fi, jnp.ones(fi.shape, bool), shape), donate_argnums=(0,))
    entry_released = released.depth * released.num_heads * released.head_dim * 2 * jnp.dtype(dtype).itemsize
    rows = []
    key = jax.random.PRNGKey(0)
    for i in range(args.frames // chunk):
        key, sub = jax.random.split(key)
        out = synth_out(cfg, cache, i * chunk, chunk, h, w, "room", args.lap, 0.05, 1, dtype, sub)
        fi = jnp.arange(i * chunk, (i + 1) * chunk, dtype=jnp.int32)[None]
        cache, stats = step(cache, out, fi)
        s = {k: int(np.asarray(x)[0]) for k, x in stats.items()}
        # voxel entries per (layer, head) x released per-entry bytes over all layers = released-size store bytes
        per_lh = (s["merged_entries"] + s["buffered_entries"]) / (cfg.depth * cfg.num_heads)
        s["voxel_bytes_released"] = int(per_lh * entry_released)
        rows.append(dict(frames=(i + 1) * chunk, **s))
        print(f"frames {(i + 1) * chunk:4d}  voxels {s['active_voxels']:6d}  evicted {s['evicted_voxels']:7d}  "
              f"dropped {s['dropped_tokens']:7d}  voxel entries/(l,h) {per_lh:8.0f}  "
              f"(released bf16 store {s['voxel_bytes_released'] / 1e9:5.2f} GB)", flush=True)
    res = dict(frames=args.frames, lap=args.lap, layers=args.layers, voxel_slots=v, default_voxel_slots=v_default,
               default_budget_bytes=default.store_budget_bytes, series=rows)
    write_json(args.out or os.path.join(ROOT, "bench", "out", "stac_long_stream_orbit.json"), res)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=["tiny", "orbit"])
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--max-voxels", type=int, default=None)
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument("--layers", type=int, default=1)
    ap.add_argument("--out", default=None, help="orbit: JSON path (default bench/out/stac_long_stream_orbit.json)")
    ap.add_argument("--lap", type=int, default=None, help="orbit: frames per lap of the room (default --frames)")
    args = ap.parse_args()
    if args.mode == "tiny":
        args.frames = args.frames or 10_000
        args.max_voxels = args.max_voxels or 32
        run_tiny(args)
    else:
        args.frames = args.frames or 300
        args.max_voxels = args.max_voxels or 0
        args.lap = args.lap or args.frames
        run_orbit(args)


if __name__ == "__main__":
    main()
