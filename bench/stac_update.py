"""Time `StacPolicy.update` alone (jitted, cache donated) at the released size, with synthetic model outputs.

    python bench/stac_update.py [--steps 20] [--chunk 4] [--dtype float32] [--budget-gb 0.5] [--scene room]
                                [--collapse] [--capacity-x 4] [--forward [--forward-reps 3]] [--baseline DIR]
                                [--layers 24] [--size 392x518] [--score-decay per_frame|per_step]

Synthetic outputs (no model): random keys/values, uniform column sums, and world points of a pinhole camera
(60° horizontal field of view) orbiting inside a 3×3×3 box room (radius 0.5, looking outward, one lap every
`--lap` frames), so every patch lands on a wall. Scenes: `room` (the orbit), `collapse` (every point of every frame
at one place: every evicted token of a chunk shares ONE voxel, issue 11's worst case) and `spread` (patch i of frame
f in grid voxel (f·patches + i) mod min(V, 4·chunk·patches): every token of a chunk in its own voxel when the store
holds that many, cycling over a fixed set so nothing is evicted once warm).
`--collapse` runs the room, collapse and spread scenes side by side in this one process (`--scenes` picks a subset;
`--interleave` runs step i of every scene before step i+1, so a shared machine's load hits every scene alike).
`--capacity-x K` also runs the room scene with K× the budget (capacity independence).
`--scores random` draws every key's attention column sum at random (uniform: all equal, so every anchor score
ties, the selection's easiest case).
`--forward` also times the forward pass of a chunk of a random model of the same size (`--layers` aggregator
layers; random parameters from `jax.eval_shape` + a fast random init; jitted, compile excluded, median of
`--forward-reps` runs), after the update runs, and prints update / forward (wall and process CPU time).
`--baseline DIR` loads another checkout's `stac_jax/cache` (e.g. `git archive <commit> stac_jax | tar -x -C DIR`)
and runs its update beside this one's, interleaved step by step in this process (old / new ratios on a shared
machine). Every step also records process CPU time (`update_cpu_s`).

Prints per-step update time, compile time, peak RSS, active voxels, evicted voxels and dropped tokens; writes
bench/out/stac_update.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import sys
import time
from typing import NamedTuple

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
if "XLA_FLAGS" not in os.environ:  # the classic CPU runtime compiles loops much faster on JAX 0.10
    os.environ["XLA_FLAGS"] = "--xla_cpu_use_thunk_runtime=false"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import stac_jax  # noqa: E402
from stac_jax.cache import stac as stac_mod  # noqa: E402
from stac_jax.cache.stac import StacPolicy  # noqa: E402
from stac_jax.config import CameraCacheMode, ModelConfig, ScoreDecay, StacOptions  # noqa: E402
from stac_jax.step import StreamShape  # noqa: E402

ROOM_HALF = 1.5  # the room is [-1.5, 1.5]^3


class SynthOut(NamedTuple):
    """The ModelOut fields `StacPolicy.update` reads."""

    agg_k: jax.Array  # [L, B, N, H, D]
    agg_v: jax.Array
    agg_colsum: jax.Array  # [L, B, H, C + N]
    world_points: jax.Array  # [B, T, H, W, 3]
    world_points_conf: jax.Array  # [B, T, H, W]
    cam_k: jax.Array  # [It, Lc, B, T, Hc, Dc]
    cam_v: jax.Array


def room_points(frame: int, height: int, width: int, lap: int) -> np.ndarray:
    """[H, W, 3] world points of a camera orbiting the room's centre, looking outward."""
    yaw = 2 * np.pi * frame / lap
    cam = np.array([0.5 * np.cos(yaw), 0.0, 0.5 * np.sin(yaw)])
    f = 0.5 * width / np.tan(np.radians(30.0))
    u, v = np.meshgrid(np.arange(width) + 0.5 - width / 2, np.arange(height) + 0.5 - height / 2)
    d = np.stack([u / f, v / f, np.ones_like(u)], axis=-1)  # camera frame, z forward
    fwd = np.array([np.cos(yaw), 0.0, np.sin(yaw)])
    right = np.array([-np.sin(yaw), 0.0, np.cos(yaw)])
    d = d[..., 0:1] * right + d[..., 1:2] * np.array([0.0, 1.0, 0.0]) + d[..., 2:3] * fwd
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (ROOM_HALF - cam) / d, np.where(d < 0, (-ROOM_HALF - cam) / d, np.inf))
    return (cam + t.min(axis=-1, keepdims=True) * d).astype(np.float32)


def scene_points(scene: str, frame: int, height: int, width: int, lap: int, voxel: float, n_spread: int):
    if scene == "room":
        return room_points(frame, height, width, lap)
    if scene == "collapse":
        return np.broadcast_to(np.float32([0.01, 0.02, 0.03]), (height, width, 3)).copy()
    # spread: patch i of frame f -> grid voxel (f * patches + i) mod n_spread, the same for every pixel of the patch
    ph, pw = height // 14, width // 14
    idx = ((frame * ph * pw + np.arange(ph * pw)) % n_spread).reshape(ph, pw)
    grid = np.stack([idx % 64, (idx // 64) % 64, idx // 4096], axis=-1) * voxel + voxel / 2
    pts = np.repeat(np.repeat(grid, 14, axis=0), 14, axis=1)
    out = np.zeros((height, width, 3), np.float32)
    out[: ph * 14, : pw * 14] = pts
    return out


def synth_out(cfg: ModelConfig, cache, frame0, t, height, width, scene, lap, voxel, n_spread, dtype, key,
              scores: str = "uniform"):
    L, H, D = cfg.depth, cfg.num_heads, cfg.head_dim
    n = t * cfg.tokens_per_frame(height, width)
    c = cache.agg.k.shape[2]
    kk, kv = jax.random.split(key)
    k = jax.random.normal(kk, (L, 1, n, H, D), dtype)
    v = jax.random.normal(kv, (L, 1, n, H, D), dtype)
    if scores == "random":  # every key a different attention mass, as a real model's (mean 1/64)
        colsum = jax.random.uniform(jax.random.fold_in(key, 7), (L, 1, H, c + n), jnp.float32, 0.0, 2.0 / 64)
    else:  # uniform attention mass: every score ties (the anchor selection's easiest case)
        colsum = jnp.full((L, 1, H, c + n), 1.0 / 64, jnp.float32)
    pts = np.stack([scene_points(scene, frame0 + i, height, width, lap, voxel, n_spread) for i in range(t)])[None]
    conf = jnp.full((1, t, height, width), 5.0, jnp.float32)
    hc, dc = cfg.cam_heads, 2 * cfg.embed_dim // cfg.cam_heads
    cam = jnp.zeros((cfg.cam_iterations, cfg.cam_trunk_depth, 1, t, hc, dc), dtype)
    return SynthOut(k, v, colsum, jnp.asarray(pts), conf, cam, cam)


BASELINE: dict = {}


def load_baseline(checkout: str):
    """Loads another checkout's `stac_jax/cache` (e.g. `git archive <commit> stac_jax | tar -x -C DIR`) as the
    package `stac_base_cache`, beside this one, so that old and new `StacPolicy.update` run interleaved in ONE
    process. Config, step and model come from this checkout; the option enums are this checkout's (patched into
    the old modules, so `StacOptions` fields compare equal)."""
    import types

    from stac_jax.cache import temporal as this_temporal
    from stac_jax.cache import voxel as this_voxel

    pkg = types.ModuleType("stac_base_cache")
    pkg.__path__ = []
    sys.modules["stac_base_cache"] = pkg
    for name in ("frames", "temporal", "voxel", "retrieval", "stac"):
        path = os.path.join(checkout, "stac_jax", "cache", name + ".py")
        src = open(path).read().replace("from stac_jax.cache import", "from stac_base_cache import")
        src = src.replace("stac_jax.cache.", "stac_base_cache.")
        mod = types.ModuleType(f"stac_base_cache.{name}")
        mod.__file__ = path
        sys.modules[mod.__name__] = mod
        setattr(pkg, name, mod)
        exec(compile(src, path, "exec"), mod.__dict__)
        if name == "temporal":
            mod.SelectionMode = this_temporal.SelectionMode
        if name == "voxel":
            mod.MergeWeighting, mod.FullPolicy = this_voxel.MergeWeighting, this_voxel.FullPolicy
    BASELINE["StacPolicy"] = sys.modules["stac_base_cache.stac"].StacPolicy
    BASELINE["checkout"] = os.path.abspath(checkout)


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def rss_now_gb() -> float:
    """Resident memory now (Linux /proc; the peak above includes the compile's)."""
    try:
        with open("/proc/self/status") as f:
            kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
        return kb / 2**20
    except (OSError, StopIteration):
        return float("nan")


def scene_steps(cfg, args, scene: str, budget_bytes: int, impl: str = "this"):
    """Generator: yields after each timed update step of `scene`; its last value is the scene's result dict.
    impl "this": this checkout's StacPolicy; "base": the one `--baseline` loaded."""
    dtype = jnp.dtype(args.dtype)
    opts = stac_jax.CacheConfig.stac(store_budget_bytes=int(budget_bytes), max_voxels=args.max_voxels or 1 << 20,
                                     score_decay=args.score_decay)
    policy_cls = StacPolicy if impl == "this" else BASELINE["StacPolicy"]
    policy = policy_cls(cfg, opts, CameraCacheMode.PER_ITERATION, dtype)
    shape = StreamShape(1, args.chunk, args.height, args.width)
    cache = jax.jit(lambda: policy.init(shape))()  # distinct buffers (donatable) without a second copy
    V = policy.voxel_slots()
    n_spread = min(V, 4 * args.chunk * (cfg.tokens_per_frame(args.height, args.width) - cfg.patch_start_idx))

    def update(c, o, fi):
        return policy.update(c, o, fi, jnp.ones(fi.shape, bool), shape)

    step = jax.jit(update, donate_argnums=(0,))
    key = jax.random.PRNGKey(0)
    rows = []
    compile_s = None
    for i in range(args.steps):
        frame0 = i * args.chunk
        key, sub = jax.random.split(key)
        out = synth_out(cfg, cache, frame0, args.chunk, args.height, args.width, scene, args.lap,
                        opts.stac_options.voxel_size, n_spread, dtype, sub, args.scores)
        jax.block_until_ready(out)
        fi = jnp.arange(frame0, frame0 + args.chunk, dtype=jnp.int32)[None]
        if i == 0:
            t0 = time.perf_counter()
            step = step.lower(cache, out, fi).compile()
            compile_s = time.perf_counter() - t0
        t0, c0 = time.perf_counter(), time.process_time()
        cache, stats = step(cache, out, fi)
        stats = jax.tree.map(lambda x: int(np.asarray(x)[0]), stats)
        del out  # the next chunk's synthetic outputs are made after this one's are freed (one chunk held at a time)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        mem = policy.memory_stats(cache, stats)
        rows.append(dict(step=i, frames=[frame0, frame0 + args.chunk - 1], update_s=dt, update_cpu_s=cpu, **stats,
                         kv_bytes_total=int(np.asarray(mem["kv_bytes_total"])), rss_gb=peak_rss_gb(),
                         rss_now_gb=rss_now_gb()))
        print(f"  {scene:8s} {impl:4s} step {i:3d} update {dt:8.3f} s (cpu {cpu:7.2f} s)  voxels {stats['active_voxels']:6d}  evicted "
              f"{stats['evicted_voxels']:7d}  dropped {stats['dropped_tokens']:7d}  rss {peak_rss_gb():5.2f} GB "
              f"(now {rss_now_gb():5.2f})",
              flush=True)
        if i < args.steps - 1:
            yield None
    timed = rows[2:] or rows
    res = dict(scene=scene, impl=impl, budget_bytes=int(budget_bytes), voxel_slots=V, compile_s=compile_s,
               median_update_s=float(np.median([r["update_s"] for r in timed])),
               median_update_cpu_s=float(np.median([r["update_cpu_s"] for r in timed])), steps=rows, device_bytes=stac_mod.cache_device_bytes(cache),
               store_bytes=int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(cache.extra.store))))
    del cache
    yield res


def run_scenes(cfg, args, jobs: list[tuple]) -> list[dict]:
    """Runs (scene, budget, impl) jobs one after the other, or, with --interleave, step i of every job before
    step i+1 (every scene's cache held at once; a shared machine's load then hits all scenes alike)."""
    if not args.interleave:
        return [list(scene_steps(cfg, args, *job))[-1] for job in jobs]
    gens = [scene_steps(cfg, args, *job) for job in jobs]
    last = [None] * len(gens)
    for _ in range(args.steps):
        for j, g in enumerate(gens):
            last[j] = next(g)
    return last


def time_forward(cfg: ModelConfig, args) -> dict:
    """One forward pass of a chunk of a random released-size model against a STAC cache of the same size."""
    from stac_jax.model.aggregator import GlobalContext
    from stac_jax.model.camera_head import CameraContext
    from stac_jax.model.vggt import CausalVGGT

    dtype = jnp.dtype(args.dtype)
    policy = StacPolicy(cfg, stac_jax.CacheConfig.stac(store_budget_bytes=1), CameraCacheMode.PER_ITERATION,
                        dtype)
    cache = policy.init(StreamShape(1, args.chunk, args.height, args.width))
    model = CausalVGGT(cfg, dtype)
    images = jnp.zeros((1, args.chunk, args.height, args.width, 3), jnp.float32)
    is_first = jnp.zeros((1, args.chunk), bool)
    agg = GlobalContext(cache.agg.k, cache.agg.v, jnp.zeros_like(cache.agg.bias))  # a full cache
    cam = CameraContext(cache.cam.k, cache.cam.v, cache.cam.bias)
    shapes = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), images, is_first, agg, cam, need_colsum=True))
    leaves, tree = jax.tree.flatten(shapes)
    params = jax.tree.unflatten(tree, [0.02 * jax.random.normal(jax.random.PRNGKey(i), x.shape, x.dtype)
                                       for i, x in enumerate(leaves)])
    fwd = jax.jit(lambda p, im: model.apply(p, im, is_first, agg, cam, need_colsum=True))
    t0 = time.perf_counter()
    fwd = fwd.lower(params, images).compile()
    compile_s = time.perf_counter() - t0
    walls, cpus = [], []
    for i in range(args.forward_reps):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fwd(params, images))
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        print(f"  forward {i}: {walls[-1]:.2f} s (cpu {cpus[-1]:.2f} s)", flush=True)
    n_params = int(sum(x.size for x in jax.tree.leaves(params)))
    return dict(forward_s=float(np.median(walls)), forward_cpu_s=float(np.median(cpus)), forward_runs_s=walls,
                forward_runs_cpu_s=cpus, forward_compile_s=compile_s, params=n_params, rss_gb=peak_rss_gb())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--chunk", type=int, default=4)
    ap.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    ap.add_argument("--budget-gb", type=float, default=0.5, help="voxel store budget (StacOptions.store_budget_bytes)")
    ap.add_argument("--scene", choices=["room", "collapse", "spread"], default="room")
    ap.add_argument("--collapse", action="store_true", help="run room, collapse and spread side by side")
    ap.add_argument("--interleave", action="store_true", help="run step i of every scene before step i+1 "
                    "(all caches held at once: for ratios on a shared machine at small sizes)")
    ap.add_argument("--scenes", default="", help="with --collapse: the scenes to run, comma-separated "
                    "(default room,collapse,spread; collapse and spread are needed for the ratio)")
    ap.add_argument("--capacity-x", type=float, default=0.0, help="also run the room with this many times the budget")
    ap.add_argument("--forward", action="store_true", help="also time the forward pass of a chunk of a random model "
                    "of the same size (after the updates; median of --forward-reps runs, compile excluded)")
    ap.add_argument("--forward-reps", type=int, default=3)
    ap.add_argument("--baseline", default="", help="another checkout (a directory holding stac_jax/cache): run its "
                    "StacPolicy.update beside this one's, interleaved step by step in this process")
    ap.add_argument("--layers", type=int, default=24, help="aggregator depth L (released: 24)")
    ap.add_argument("--max-voxels", type=int, default=0, help="cap V (0: the budget decides)")
    ap.add_argument("--heads", type=int, default=16, help="heads H (released: 16; head dim stays 64)")
    ap.add_argument("--size", default="392x518", help="frame HxW (released: 392x518)")
    ap.add_argument("--score-decay", choices=[d.value for d in ScoreDecay], default=StacOptions().score_decay.value,
                    help="StacOptions.score_decay (default: the library's)")
    ap.add_argument("--lap", type=int, default=300, help="frames per orbit of the room")
    ap.add_argument("--scores", choices=["uniform", "random"], default="uniform",
                    help="column sums of the synthetic attention: uniform (every score ties) or random per key")
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "out", "stac_update.json"))
    args = ap.parse_args()
    args.height, args.width = (int(x) for x in args.size.split("x"))
    cfg = dataclasses.replace(ModelConfig.released(), depth=args.layers, num_heads=args.heads,
                              embed_dim=64 * args.heads, enc_heads=args.heads, cam_heads=args.heads,
                              dpt_layers=tuple(min(i, args.layers - 1) for i in ModelConfig.released().dpt_layers))
    print(f"L={cfg.depth} H={cfg.num_heads} D={cfg.head_dim} {args.height}x{args.width} "
          f"P={cfg.tokens_per_frame(args.height, args.width)} chunk {args.chunk} {args.dtype}, "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__}")
    budget = args.budget_gb * 1e9
    scenes = (args.scenes.split(",") if args.scenes else ["room", "collapse", "spread"]) if args.collapse \
        else [args.scene]
    if args.collapse and not {"collapse", "spread"} <= set(scenes):
        ap.error("--scenes must include collapse and spread")
    if args.capacity_x and "room" not in scenes:
        scenes.append("room")  # the 1x budget baseline of the capacity ratio
    jobs = [(scene, budget) for scene in scenes] + ([("room", budget * args.capacity_x)] if args.capacity_x else [])
    if args.baseline:
        load_baseline(args.baseline)
        args.interleave = True
        jobs = [j + (impl,) for j in jobs for impl in ("base", "this")]
    else:
        jobs = [j + ("this",) for j in jobs]
    runs = run_scenes(cfg, args, jobs)
    result = dict(config=dict(L=cfg.depth, H=cfg.num_heads, D=cfg.head_dim, height=args.height, width=args.width,
                              chunk=args.chunk, dtype=args.dtype, steps=args.steps, scores=args.scores),
                  runs=runs, machine=dict(cpus=os.cpu_count(), platform=platform.platform(), jax=jax.__version__,
                                          shared=True))
    if args.forward:
        result["forward"] = time_forward(cfg, args)
    print("\nscene     impl budget GB  V      compile s  median update s (steps 2+)  cpu s  store GB  peak RSS GB")
    for r in runs:
        print(f"{r['scene']:9s} {r['impl']:4s} {r['budget_bytes'] / 1e9:8.2f} {r['voxel_slots']:6d} "
              f"{r['compile_s']:9.1f} {r['median_update_s']:14.3f} {r['median_update_cpu_s']:18.2f} "
              f"{r['store_bytes'] / 1e9:8.2f} {r['steps'][-1]['rss_gb']:9.2f}")
    by = {(r["scene"], r["budget_bytes"], r["impl"]): r["median_update_s"] for r in runs}
    by_cpu = {(r["scene"], r["budget_bytes"], r["impl"]): r["median_update_cpu_s"] for r in runs}

    def ratio(name, num, den, impl="this"):
        result[name] = by[num + (impl,)] / by[den + (impl,)]
        result[name + "_cpu"] = by_cpu[num + (impl,)] / by_cpu[den + (impl,)]
        print(f"{name} ({impl}) = {result[name]:.3f} wall, {result[name + '_cpu']:.3f} cpu")

    if args.collapse:
        ratio("collapse_over_spread", ("collapse", budget), ("spread", budget))
        if ("room", budget, "this") in by:
            ratio("collapse_over_room", ("collapse", budget), ("room", budget))
    if args.capacity_x:
        ratio("capacity_ratio", ("room", budget * args.capacity_x), ("room", budget))
        print(f"  ({args.capacity_x:g}x budget / 1x budget median update)")
    if args.baseline:
        result["baseline"] = BASELINE["checkout"]
        for job in {j[:2] for j in jobs}:
            num, den = job + ("this",), job + ("base",)
            key = f"this_over_base_{job[0]}_{job[1] / 1e9:g}GB"
            result[key] = by[num] / by[den]
            result[key + "_cpu"] = by_cpu[num] / by_cpu[den]
            print(f"{key} = {result[key]:.3f} wall, {result[key + '_cpu']:.3f} cpu (interleaved in this process)")
    if args.forward:
        f = result["forward"]
        first = (scenes[0], budget, "this")
        result["update_over_forward"] = by[first] / f["forward_s"]
        result["update_over_forward_cpu"] = by_cpu[first] / f["forward_cpu_s"]
        print(f"forward of one chunk {f['forward_s']:.2f} s (cpu {f['forward_cpu_s']:.2f} s, compile "
              f"{f['forward_compile_s']:.1f} s, {f['params'] / 1e6:.0f} M params); update / forward = "
              f"{result['update_over_forward']:.3f} wall, {result['update_over_forward_cpu']:.3f} cpu")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    tmp = args.out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(result, fh, indent=1)
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
