"""The 'before' column of bench/RESULTS.md's STAC-at-scale section: the same synthetic room workload as
bench/stac_update.py, run against ANOTHER checkout of stac-jax whose `StacPolicy.update(cache, out, frame_idx [T],
shape)` has the old signature (e.g. the commit before the pooled store), with a fixed `max_voxels`.

    python bench/stac_update_before.py /path/to/old/checkout --layers 2 --steps 4 --max-voxels 2500
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("checkout")
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--max-voxels", type=int, default=2048)
    ap.add_argument("--scene", default="room")
    ap.add_argument("--heads", type=int, default=16)
    ap.add_argument("--size", default="392x518")
    args = ap.parse_args()
    sys.path.insert(0, os.path.abspath(args.checkout))
    sys.path.insert(1, os.path.join(ROOT, "bench"))
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_thunk_runtime=false")
    import jax
    import jax.numpy as jnp
    import numpy as np

    import stac_jax
    from stac_jax.cache.stac import StacPolicy
    from stac_jax.config import CameraCacheMode, ModelConfig
    from stac_jax.step import StreamShape
    from stac_update import synth_out  # the workload (this checkout's bench)

    assert os.path.abspath(stac_jax.__file__).startswith(os.path.abspath(args.checkout)), stac_jax.__file__
    hh, ww = (int(x) for x in args.size.split("x"))
    cfg = dataclasses.replace(ModelConfig.released(), depth=args.layers, num_heads=args.heads,
                              embed_dim=64 * args.heads, enc_heads=args.heads, cam_heads=args.heads,
                              dpt_layers=tuple(min(i, args.layers - 1) for i in ModelConfig.released().dpt_layers))
    policy = StacPolicy(cfg, stac_jax.CacheConfig.stac(max_voxels=args.max_voxels), CameraCacheMode.PER_ITERATION,
                        jnp.float32)
    shape = StreamShape(1, 4, hh, ww)
    cache = jax.tree.map(lambda x: jnp.array(x, copy=True), policy.init(shape))
    step = jax.jit(lambda c, o, fi: policy.update(c, o, fi, shape), donate_argnums=(0,))
    key = jax.random.PRNGKey(0)
    for i in range(args.steps):
        key, sub = jax.random.split(key)
        patches = (hh // 14) * (ww // 14)
        out = synth_out(cfg, cache, 4 * i, 4, hh, ww, args.scene, 300, 0.05, min(args.max_voxels, 16 * patches),
                        jnp.float32, sub)
        fi = jnp.arange(4 * i, 4 * i + 4, dtype=jnp.int32)
        t0 = time.perf_counter()
        cache, stats = step(cache, out, fi)
        jax.block_until_ready(cache)
        print(f"before {args.scene} L={args.layers} H={args.heads} {args.size} step {i} "
              f"update {time.perf_counter() - t0:8.3f} s "
              f"voxels {int(stats['active_voxels'])} dropped {int(stats['dropped_tokens'])}", flush=True)


if __name__ == "__main__":
    main()
