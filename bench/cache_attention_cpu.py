"""One layer's cache attention on the CPU at the issue-13 sizes: stac-jax's layouts and key blocks vs torch SDPA.

    PYTHONPATH=. python bench/cache_attention_cpu.py                    # frames 50,100,200,290, default threads
    PYTHONPATH=. python bench/cache_attention_cpu.py --threads 1 --frames 100,290 --repeats 5

Shapes: B=1, 197 queries (one 168x224 frame), H=4, D=64, float32; a full(300) cache (C = 300 x 197 slots,
L = 2 layer-stacked, layer index 1 read, as in the model's layer scan) whose first f x 197 slots are filled, plus
the chunk's own 197 keys. Rows:
  token_major-<block>   xla_context_attention over a [L, B, C, H, D] cache (the layout before; STAC's today)
  head_major-<block>    the same over a [L, B, H, C, D] cache (the full and window caches' layout)
  torch_sdpa            torch.nn.functional.scaled_dot_product_attention on [B, H, f x 197 + 197, D]
Every row is timed once per round, the rows in turn (a shared machine loads them alike); median wall ms and
median process CPU ms (the work, all threads) per call over the rounds. Prints a table and writes
bench/results/cache_attention_cpu[-t<threads>].json.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "results"
B, T, H, D, P, CAPACITY, L = 1, 197, 4, 64, 197, 300, 2


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", default="50,100,200,290", help="filled frames (comma-separated)")
    ap.add_argument("--blocks", default="auto,1024,2048", help="key blocks ('auto': key_block_size)")
    ap.add_argument("--layouts", default="token_major,head_major")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=0, help="1: XLA and torch single-threaded; 0: defaults")
    args = ap.parse_args(argv)
    if args.threads == 1:  # before jax is imported
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1").strip()
    sys.path.insert(0, str(ROOT))
    import jax
    import jax.numpy as jnp
    import torch

    from stac_jax.context_attention import CacheView, KVLayout, xla_context_attention

    if args.threads:
        torch.set_num_threads(args.threads)
    frames = [int(f) for f in args.frames.split(",")]
    if any(not 0 < f <= CAPACITY for f in frames):
        ap.error(f"--frames must be in 1..{CAPACITY}")
    blocks = [None if b == "auto" else int(b) for b in args.blocks.split(",")]
    layouts = [KVLayout(x) for x in args.layouts.split(",")]
    rng = np.random.default_rng(0)
    c = CAPACITY * P
    q = rng.standard_normal((B, T, H, D)).astype(np.float32)
    own = tuple(rng.standard_normal((B, T, H, D)).astype(np.float32) for _ in range(2))
    kc = rng.standard_normal((L, B, c, H, D)).astype(np.float32)  # token-major
    vc = rng.standard_normal((L, B, c, H, D)).astype(np.float32)
    cache = {KVLayout.TOKEN_MAJOR: (jnp.asarray(kc), jnp.asarray(vc)),
             KVLayout.HEAD_MAJOR: (jnp.asarray(np.ascontiguousarray(np.swapaxes(kc, 2, 3))),
                                   jnp.asarray(np.ascontiguousarray(np.swapaxes(vc, 2, 3))))}
    qj, ownj = jnp.asarray(q), (jnp.asarray(own[0]), jnp.asarray(own[1]), jnp.zeros((B, H, T), jnp.float32))

    def xla_row(layout, block):
        fn = jax.jit(lambda q, k, v, bias: xla_context_attention(
            q, ownj, CacheView(k, v, bias, 1, layout), key_block=block))
        return lambda bias: fn(qj, *cache[layout], bias).block_until_ready()

    rows = {f"{lay.value}-{b or 'auto'}": xla_row(lay, b) for lay in layouts for b in blocks}
    results = {}
    for f in frames:
        s = f * P
        bias = jnp.asarray(np.where(np.arange(c) < s, 0.0, -np.inf).astype(np.float32)[None, None, None]
                           * np.ones((L, B, H, 1), np.float32))
        qt = torch.from_numpy(np.ascontiguousarray(np.swapaxes(q, 1, 2)))
        kt = torch.from_numpy(np.ascontiguousarray(np.concatenate([np.swapaxes(kc[1, :, :s], 1, 2),
                                                                   np.swapaxes(own[0], 1, 2)], 2)))
        vt = torch.from_numpy(np.ascontiguousarray(np.concatenate([np.swapaxes(vc[1, :, :s], 1, 2),
                                                                   np.swapaxes(own[1], 1, 2)], 2)))
        calls = {name: (lambda fn=fn: fn(bias)) for name, fn in rows.items()}
        calls["torch_sdpa"] = lambda: torch.nn.functional.scaled_dot_product_attention(qt, kt, vt)
        ref = calls["torch_sdpa"]().numpy()
        err = {}
        for name, call in calls.items():  # warm-up (compiles) and a check against torch
            got = np.asarray(call())
            if name != "torch_sdpa":
                err[name] = float(np.abs(np.swapaxes(got, 1, 2) - ref).max())
        wall = {n: [] for n in calls}
        cpu = {n: [] for n in calls}
        for _ in range(args.repeats):
            for name, call in calls.items():
                t0, c0 = time.perf_counter(), time.process_time()
                call()
                wall[name].append(1e3 * (time.perf_counter() - t0))
                cpu[name].append(1e3 * (time.process_time() - c0))
        results[f] = {n: {"wall_ms": float(np.median(wall[n])), "cpu_ms": float(np.median(cpu[n])),
                          "wall_all": wall[n], "max_abs_err_vs_torch": err.get(n)} for n in calls}
        line = ", ".join(f"{n} {r['wall_ms']:.1f}/{r['cpu_ms']:.0f}" for n, r in results[f].items())
        print(f"frame {f} ({s} cached keys), wall/cpu ms: {line}", flush=True)
    names = list(results[frames[0]])
    print("\nmedian wall ms (ratio to torch_sdpa):")
    print("| row | " + " | ".join(str(f) for f in frames) + " |")
    print("|---|" + "---|" * len(frames))
    for n in names:
        cells = [f"{results[f][n]['wall_ms']:.1f} ({results[f][n]['wall_ms'] / results[f]['torch_sdpa']['wall_ms']:.2f}x)"
                 for f in frames]
        print(f"| {n} | " + " | ".join(cells) + " |")
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"cache_attention_cpu{'-t%d' % args.threads if args.threads else ''}.json"
    meta = {"B": B, "T": T, "H": H, "D": D, "P": P, "capacity_frames": CAPACITY, "L": L, "threads": args.threads,
            "torch_threads": torch.get_num_threads(), "cpus": os.cpu_count(), "jax": jax.__version__,
            "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
            "load_average": os.getloadavg(), "repeats": args.repeats}
    with open(path, "w") as fh:
        json.dump({"meta": meta, "results": {str(f): r for f, r in results.items()}}, fh, indent=1)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
