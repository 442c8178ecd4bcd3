"""Stream frames through a randomly initialised model (no checkpoint): step time per frame and device memory.

    python bench/random_stream.py                               # released size, 518x392, STAC, chunk 4, bf16, 40 frames
    python bench/random_stream.py --tiny --frames 8 --height 56 --width 70 --dtype float32   # CPU smoke

The model is `CausalVGGT(ModelConfig.released())` with Flax's random init (weights in float32, computation in
--dtype), so predictions are meaningless but every shape and every cost is the released one. The frames are the
bundled sample frames, cycled and resized. Per step: wall time of `Session.push` of the chunk's last frame
(includes the host copy of the results), whether it compiled, and the cache stats; at the end the device's
`memory_stats()` (peak and in-use bytes; None on a CPU). Writes JSON to --out (default bench/out/).
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def random_model(cfg, seed: int):
    """A stac_jax.Model with Flax's random init, in the model's (layer-stacked) layout, on the default device."""
    import jax
    import jax.numpy as jnp

    from stac_jax.cache.frames import init_camera_slots, init_kv_slots
    from stac_jax.checkpoint import Model
    from stac_jax.model.aggregator import GlobalContext
    from stac_jax.model.camera_head import CameraContext
    from stac_jax.model.vggt import CausalVGGT

    hh = ww = 2 * cfg.patch_size
    p = cfg.tokens_per_frame(hh, ww)
    agg = init_kv_slots(cfg.depth, 1, 1, p, cfg.num_heads, cfg.head_dim, jnp.float32)
    cam = init_camera_slots(cfg.cam_iterations, cfg.cam_trunk_depth, 1, 1, cfg.cam_heads,
                            2 * cfg.embed_dim // cfg.cam_heads)
    init = jax.jit(lambda key: CausalVGGT(cfg).init(key, jnp.zeros((1, 1, hh, ww, 3)), jnp.ones((1, 1), bool),
                                                    GlobalContext(*agg), CameraContext(*cam))["params"])
    return Model(init(jax.random.PRNGKey(seed)), cfg, source="random init")


def memory_stats() -> dict | None:
    import jax

    stats = jax.devices()[0].memory_stats()
    if not stats:
        return None
    keep = ("bytes_in_use", "peak_bytes_in_use", "bytes_limit", "largest_alloc_size")
    return {k: int(stats[k]) for k in keep if k in stats}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--height", type=int, default=392)
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--chunk", type=int, default=4)
    ap.add_argument("--cache", default="stac", help="stac, full or window:N")
    ap.add_argument("--dtype", default="bfloat16", choices=["float32", "bfloat16"])
    ap.add_argument("--tiny", action="store_true", help="the tiny fixture config (CPU smoke runs)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=pathlib.Path, default=None)
    args = ap.parse_args(argv)
    if args.frames < 1 or args.chunk < 1:
        ap.error("--frames and --chunk must be >= 1")

    import jax

    import stac_jax
    from stac_jax.config import ModelConfig
    from stream_latency import make_frames

    cfg = ModelConfig.tiny() if args.tiny else ModelConfig.released()
    start = time.perf_counter()
    model = random_model(cfg, args.seed)
    jax.block_until_ready(model.params)
    init_s = time.perf_counter() - start
    cache = stac_jax.CacheConfig.parse(args.cache, max_frames=args.frames)
    session = stac_jax.Session(model, cache, chunk_size=args.chunk, dtype=args.dtype)
    steps = []
    for i, frame in enumerate(make_frames(args.frames, args.height, args.width)):
        before = session.traces
        t0 = time.perf_counter()
        results = session.push(frame)
        if i == args.frames - 1:
            results += session.flush()
        if results:
            ms = (time.perf_counter() - t0) * 1000.0
            stats = {k: v for k, v in results[-1].stats.items() if isinstance(v, (int, float))}
            steps.append({"first_frame": results[0].index, "frames": len(results), "ms": ms,
                          "ms_per_frame": ms / len(results), "compiled": session.traces > before, "stats": stats})
    timed = [s["ms_per_frame"] for s in steps if not s["compiled"]]
    out = {"config": "tiny" if args.tiny else "released", "frames": args.frames, "height": args.height,
           "width": args.width, "chunk": args.chunk, "cache": args.cache, "dtype": args.dtype,
           "device": str(jax.devices()[0]), "device_kind": jax.devices()[0].device_kind, "init_s": init_s,
           "compilations": session.traces, "median_ms_per_frame": statistics.median(timed) if timed else None,
           "compile_step_ms": [s["ms"] for s in steps if s["compiled"]], "steps": steps,
           "memory_stats": memory_stats()}
    path = args.out or ROOT / "bench" / "out" / f"random_stream-{out['config']}-{args.dtype}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
    print(f"{out['device_kind']}: {args.frames} frames, median {out['median_ms_per_frame']} ms/frame, "
          f"{session.traces} compilation(s), memory {out['memory_stats']}; wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
