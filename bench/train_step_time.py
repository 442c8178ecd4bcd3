"""Training step time per model size on this machine (a few steps each, not training to convergence).

    PYTHONPATH=. python bench/train_step_time.py --sizes tiny small base --frames 8 --height 112 --width 112

Prints and saves bench/out/train_step_time.json: per size the parameter count, compile time, the median of
`--steps` timed steps (after one warm-up step), and the synthetic generator's frames/s at the same frame size.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from stac_jax.eval.synthetic.training import make_sequence
from stac_jax.train.data import Batch, DataConfig, make_batch
from stac_jax.train.loop import TrainConfig, fresh_state, train_step_for
from stac_jax.train.optim import OptimConfig
from stac_jax.train.sizes import ModelSize


def time_size(size: ModelSize, data: DataConfig, steps: int, chunk: int, remat: bool) -> dict:
    cfg = TrainConfig(size=size, data=data, optim=OptimConfig(warmup_steps=0), steps=1000, chunk=chunk, remat=remat)
    _, step = train_step_for(cfg)
    params, state = fresh_state(cfg)
    batches = [Batch(*(jnp.asarray(x) for x in make_batch(data, i))) for i in range(steps + 1)]
    t0 = time.perf_counter()
    compiled = step.lower(params, state, batches[0]).compile()
    compile_s = time.perf_counter() - t0
    times, losses = [], []
    for b in batches:
        t = time.perf_counter()
        params, state, m = compiled(params, state, b)
        losses.append(float(m["objective"]))
        times.append(time.perf_counter() - t)
    return {"size": size.value, "params": int(sum(x.size for x in jax.tree.leaves(params))),
            "compile_s": compile_s, "step_s_median": float(np.median(times[1:])), "step_s": times,
            "losses": losses, "chunk": chunk, "remat": remat}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", nargs="+", default=["tiny", "small", "base"])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--height", type=int, default=112)
    ap.add_argument("--width", type=int, default=112)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=1)
    ap.add_argument("--remat", action="store_true")
    ap.add_argument("--out", default="bench/out/train_step_time.json")
    args = ap.parse_args()
    data = DataConfig(batch=args.batch, frames=args.frames, height=args.height, width=args.width)
    t = time.perf_counter()
    n = 4
    for s in range(n):
        make_sequence(s, args.frames, args.height, args.width)
    gen_fps = n * args.frames / (time.perf_counter() - t)
    rows = []
    for name in args.sizes:
        row = time_size(ModelSize(name), data, args.steps, args.chunk, args.remat)
        print(json.dumps({k: v for k, v in row.items() if k not in ("step_s", "losses")}), flush=True)
        rows.append(row)
    result = {"machine": f"{platform.machine()} {os.cpu_count()} cores (shared with other work)",
              "jax": jax.__version__, "data": data.__dict__, "generator_frames_per_s": gen_fps, "sizes": rows}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"generator: {gen_fps:.1f} frames/s at {args.height}x{args.width}; wrote {args.out}")


if __name__ == "__main__":
    main()
