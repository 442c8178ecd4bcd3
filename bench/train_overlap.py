"""Does rendering the next batch while the step computes (train/loop.py) speed training up? Side by side.

    PYTHONPATH=. python bench/train_overlap.py --size tiny --frames 4 --res 112 --texture noise --blocks 4 --steps 10

One compiled train step; blocks of `--steps` steps alternate between the serial loop (render batch i, run step
i, wait) and the overlapped loop of `stac_jax.train.loop.train` (dispatch step i, render batch i + 1, wait), so a
shared machine slows both alike. Prints and saves bench/out/train_overlap.json: seconds per step of each (median
over blocks) and their ratio, and the rendering time per batch alone.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from stac_jax.eval.synthetic.scene import TexturePattern
from stac_jax.train.data import DataConfig, make_batch, to_device
from stac_jax.train.loop import TrainConfig, fresh_state, train_step_for
from stac_jax.train.optim import OptimConfig
from stac_jax.train.sizes import ModelSize


def serial(step_fn, params, opt, data, first: int, steps: int):
    for i in range(first, first + steps):
        params, opt, metrics = step_fn(params, opt, to_device(make_batch(data, i)))
        float(metrics["objective"])
    return params, opt


def overlapped(step_fn, params, opt, data, first: int, steps: int):
    batch = to_device(make_batch(data, first))
    for i in range(first, first + steps):
        params, opt, metrics = step_fn(params, opt, batch)
        batch = to_device(make_batch(data, i + 1))
        float(metrics["objective"])
    return params, opt


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="tiny")
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--res", type=int, default=112)
    ap.add_argument("--texture", default="noise", choices=[t.value for t in TexturePattern])
    ap.add_argument("--blocks", type=int, default=4)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--out", default="bench/out/train_overlap.json")
    args = ap.parse_args()
    data = DataConfig(frames=args.frames, height=args.res, width=args.res, texture=TexturePattern(args.texture))
    cfg = TrainConfig(size=ModelSize(args.size), data=data, optim=OptimConfig(warmup_steps=0), steps=10_000)
    _, step_fn = train_step_for(cfg)
    params, opt = fresh_state(cfg)
    params, opt = serial(step_fn, params, opt, data, 0, 2)  # compile and warm up
    t = time.perf_counter()
    for i in range(args.steps):
        make_batch(data, 100_000 + i)
    render_s = (time.perf_counter() - t) / args.steps
    times = {"serial": [], "overlapped": []}
    first = 2
    for block in range(args.blocks):
        for name, loop in (("serial", serial), ("overlapped", overlapped))[:: 1 if block % 2 == 0 else -1]:
            t = time.perf_counter()
            params, opt = loop(step_fn, params, opt, data, first, args.steps)
            times[name].append((time.perf_counter() - t) / args.steps)
            first += args.steps
    result = {"args": vars(args), "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
              "render_s_per_batch": render_s,
              "step_s_median": {k: float(np.median(v)) for k, v in times.items()}, "step_s_blocks": times}
    result["speedup"] = result["step_s_median"]["serial"] / result["step_s_median"]["overlapped"]
    print(json.dumps(result, indent=1))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
