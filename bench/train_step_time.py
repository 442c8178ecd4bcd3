"""Training step time per model size on this machine (a few steps each, not training to convergence).

    PYTHONPATH=. python bench/train_step_time.py --sizes tiny small base --frames 8 --height 112 --width 112
    PYTHONPATH=. python bench/train_step_time.py --sizes small --compare scan masked --steps 4
    PYTHONPATH=. python bench/train_step_time.py --sizes small --shapes 8:0 16:4 24:6 --steps 5

Prints and saves bench/out/train_step_time.json: per size the parameter count, compile time, the median of
`--steps` timed steps (after one warm-up step), and the synthetic generator's frames/s at the same frame size.

`--compare A B ...` times the training forward's methods (train/forward.py) side by side in this one process:
every variant is compiled first, then step i of every variant runs before step i + 1 of any (interleaved), on
the same batches from the same initial state, so a machine shared with other work distorts them alike. Each
step's wall time and this process's CPU time (all threads, `time.process_time`) are recorded.

`--shapes S:K ...` times sequences of S frames whose depth/point heads are trained on K of them (0: all;
`--head-frames` of the trainer), one shape after another, for the first of `--sizes`.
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
from stac_jax.train.data import Batch, DataConfig, make_batch, to_device
from stac_jax.train.loop import TrainConfig, fresh_state, train_step_for
from stac_jax.train.optim import OptimConfig
from stac_jax.train.sizes import ModelSize


def time_size(size: ModelSize, data: DataConfig, steps: int, chunk: int, remat: bool) -> dict:
    cfg = TrainConfig(size=size, data=data, optim=OptimConfig(warmup_steps=0), steps=1000, chunk=chunk, remat=remat)
    _, step = train_step_for(cfg)
    params, state = fresh_state(cfg)
    batches = [to_device(make_batch(data, i)) for i in range(steps + 1)]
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


def compare(size: ModelSize, data: DataConfig, steps: int, chunk: int, methods: list[str]) -> dict:
    cfgs = {m: TrainConfig(size=size, data=data, optim=OptimConfig(warmup_steps=0), steps=1000, chunk=chunk,
                           forward=m) for m in methods}
    batches = [to_device(make_batch(data, i)) for i in range(steps + 1)]
    state, compiled, rows = {}, {}, {}
    for m, cfg in cfgs.items():
        _, step = train_step_for(cfg)
        state[m] = fresh_state(cfg)
        t0, c0 = time.perf_counter(), time.process_time()
        compiled[m] = step.lower(*state[m], batches[0]).compile()
        rows[m] = {"method": m, "compile_s": time.perf_counter() - t0, "compile_cpu_s": time.process_time() - c0,
                   "step_s": [], "step_cpu_s": [], "losses": []}
    for b in batches:  # interleaved: step i of every method before step i + 1
        for m in methods:
            t, c = time.perf_counter(), time.process_time()
            params, opt, metrics = compiled[m](*state[m], b)
            rows[m]["losses"].append(float(metrics["objective"]))  # blocks until done
            rows[m]["step_s"].append(time.perf_counter() - t)
            rows[m]["step_cpu_s"].append(time.process_time() - c)
            state[m] = (params, opt)
    for r in rows.values():
        r["step_s_median"] = float(np.median(r["step_s"][1:]))
        r["step_cpu_s_median"] = float(np.median(r["step_cpu_s"][1:]))
    return {"size": size.value, "chunk": chunk, "methods": list(rows.values())}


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
    ap.add_argument("--compare", nargs="+", default=None, metavar="METHOD",
                    help="time these forward methods interleaved (e.g. scan masked) instead of the size survey")
    ap.add_argument("--shapes", nargs="+", default=None, metavar="S:K",
                    help="time S-frame sequences with the heads on K frames (0: all), for the first size")
    ap.add_argument("--out", default="bench/out/train_step_time.json")
    args = ap.parse_args()
    if args.shapes:
        rows = []
        for shape in args.shapes:
            frames, heads = (int(x) for x in shape.split(":"))
            data = DataConfig(batch=args.batch, frames=frames, height=args.height, width=args.width,
                              head_frames=heads)
            row = {"frames": frames, "head_frames": heads,
                   **time_size(ModelSize(args.sizes[0]), data, args.steps, args.chunk, args.remat)}
            print(json.dumps({k: v for k, v in row.items() if k not in ("step_s", "losses")}), flush=True)
            rows.append(row)
        result = {"machine": f"{platform.machine()} {os.cpu_count()} cores", "jax": jax.__version__,
                  "shapes": rows}
        os.makedirs(os.path.dirname(args.out), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
        print(f"wrote {args.out}")
        return
    data = DataConfig(batch=args.batch, frames=args.frames, height=args.height, width=args.width)
    t = time.perf_counter()
    n = 4
    for s in range(n):
        make_sequence(s, args.frames, args.height, args.width)
    gen_fps = n * args.frames / (time.perf_counter() - t)
    if args.compare:
        rows = [compare(ModelSize(name), data, args.steps, args.chunk, args.compare) for name in args.sizes]
        for row in rows:
            for r in row["methods"]:
                print(json.dumps({"size": row["size"], **{k: v for k, v in r.items() if k != "losses"}}), flush=True)
        result = {"machine": f"{platform.machine()} {os.cpu_count()} cores (shared with other work)",
                  "jax": jax.__version__, "data": data.__dict__, "compare": rows}
        os.makedirs(os.path.dirname(args.out), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
        print(f"wrote {args.out}")
        return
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
