"""STAC memory and step time against frame index, side by side with full, window(8) and an equal-memory window.

    python bench/stac_memory.py [--frames 200] [--chunk 4] [--checkpoint DIR] [--size 56x70] [--max-voxels 2048]

Runs on the CPU with the bundled tiny model by default (56×70 frames, P = 25 tokens per frame). Prints a table,
writes bench/out/stac_memory.json and bench/out/stac_memory.png. The full-cache run uses a capacity equal to the
number of frames. Memory is the analytic K+V bytes of the aggregator cache (see docs/ARCHITECTURE.md):
`kv_bytes_runtime` = bytes of the arrays attended each step, `kv_bytes_total` = runtime + occupied voxel entries.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import jax  # noqa: E402

import stac_jax  # noqa: E402
from stac_jax.cli import TINY_CHECKPOINT, TINY_FRAMES  # noqa: E402
from stac_jax.io import list_images, read_rgb  # noqa: E402


def frames_for(n, size):
    """n frames cycling through the bundled sample frames with a drift (a camera that revisits places)."""
    base = [read_rgb(p).astype(np.float32) / 255.0 for p in list_images(TINY_FRAMES)]
    h, w = size
    out = []
    for i in range(n):
        f = base[i % len(base)]
        if f.shape[:2] != (h, w):
            ys = np.linspace(0, f.shape[0] - 1, h).astype(int)
            xs = np.linspace(0, f.shape[1] - 1, w).astype(int)
            f = f[ys][:, xs]
        lap = i // len(base)
        out.append(np.clip(np.roll(f, (lap % 5) - 2, axis=1) * (1 - 0.002 * lap), 0, 1).astype(np.float32))
    return out


def run(model, frames, cache, chunk):
    session = stac_jax.Session(model, cache=cache, chunk_size=chunk)
    rows = []
    for f in frames:
        for r in session.push(f):
            rows.append(r.stats | {"index": r.index})
    for r in session.flush():
        rows.append(r.stats | {"index": r.index})
    series = {
        "index": [r["index"] for r in rows],
        "step_ms_per_frame": [r["step_ms"] / r["frames_in_step"] for r in rows],
        "kv_bytes_runtime": [r.get("kv_bytes_runtime", r["kv_bytes"]) for r in rows],
        "kv_bytes_total": [r.get("kv_bytes_total", r["kv_bytes"]) for r in rows],
        "active_voxels": [r.get("active_voxels", 0) for r in rows],
    }
    series["compile_steps"] = session.traces
    return series


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=4)
    ap.add_argument("--checkpoint", default=TINY_CHECKPOINT)
    ap.add_argument("--size", default="56x70", help="HxW, multiples of 14")
    ap.add_argument("--max-voxels", type=int, default=2048)
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "out"))
    args = ap.parse_args(argv)
    h, w = (int(x) for x in args.size.split("x"))
    model = stac_jax.load(args.checkpoint)
    frames = frames_for(args.frames, (h, w))
    results = {}
    t0 = time.time()
    results["stac"] = run(model, frames, stac_jax.CacheConfig.stac(max_voxels=args.max_voxels), args.chunk)
    results["full"] = run(model, frames, stac_jax.CacheConfig.full(args.frames), args.chunk)
    results["window8"] = run(model, frames, stac_jax.CacheConfig.window(8), min(args.chunk, 8))
    per_frame = results["full"]["kv_bytes_total"][0] / (results["full"]["index"][0] + 1)
    eq = max(1, int(results["stac"]["kv_bytes_total"][-1] // per_frame) - 1)
    results[f"window{eq}_equal_memory"] = run(model, frames, stac_jax.CacheConfig.window(eq), min(args.chunk, eq))
    elapsed = time.time() - t0

    last = {k: {m: v[m][-1] for m in ("kv_bytes_runtime", "kv_bytes_total", "active_voxels")} for k, v in results.items()}
    ratio_total = last["stac"]["kv_bytes_total"] / last["full"]["kv_bytes_total"]
    ratio_runtime = last["stac"]["kv_bytes_runtime"] / last["full"]["kv_bytes_runtime"]
    warm = lambda s: float(np.median(s["step_ms_per_frame"][max(1, args.chunk):]))  # noqa: E731
    print(f"{args.frames} frames of {h}x{w}, chunk {args.chunk}, checkpoint {args.checkpoint}, device {jax.devices()[0]}")
    print(f"{'policy':28s} {'runtime MB':>11s} {'total MB':>9s} {'voxels':>7s} {'ms/frame':>9s} {'compiles':>8s}")
    for k, v in results.items():
        print(f"{k:28s} {v['kv_bytes_runtime'][-1] / 2**20:11.3f} {v['kv_bytes_total'][-1] / 2**20:9.3f} "
              f"{v['active_voxels'][-1]:7d} {warm(v):9.2f} {v['compile_steps']:8d}")
    print(f"STAC / full at the last frame: total {ratio_total:.3f}, runtime {ratio_runtime:.3f}")

    os.makedirs(args.out, exist_ok=True)
    meta = {"frames": args.frames, "size": [h, w], "chunk": args.chunk, "checkpoint": args.checkpoint,
            "device": str(jax.devices()[0]), "platform": platform.platform(), "jax": jax.__version__,
            "full_capacity_frames": args.frames, "equal_memory_window": eq, "seconds": elapsed,
            "ratio_stac_over_full_total": ratio_total, "ratio_stac_over_full_runtime": ratio_runtime,
            "median_ms_per_frame_after_compile": {k: warm(v) for k, v in results.items()}}
    with open(os.path.join(args.out, "stac_memory.json"), "w") as f:
        json.dump({"meta": meta, "series": results}, f)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot")
        return 0
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    for k, v in results.items():
        ax[0].plot(v["index"], np.asarray(v["kv_bytes_total"]) / 2**20, label=f"{k} total")
        if k == "stac":
            ax[0].plot(v["index"], np.asarray(v["kv_bytes_runtime"]) / 2**20, "--", label="stac runtime")
        ax[2].plot(v["index"][args.chunk:], v["step_ms_per_frame"][args.chunk:], label=k)
    ax[1].plot(results["stac"]["index"], results["stac"]["active_voxels"])
    ax[0].set(xlabel="frame", ylabel="KV MB", title="aggregator KV memory")
    ax[1].set(xlabel="frame", ylabel="voxels", title="STAC active voxels")
    ax[2].set(xlabel="frame", ylabel="ms / frame", title="step time (after compile)")
    ax[0].legend(fontsize=7)
    ax[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "stac_memory.png"), dpi=100)
    print(f"wrote {args.out}/stac_memory.json and stac_memory.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
