"""Per-frame step latency and KV-cache size while streaming, for the full cache and a sliding window.

    python bench/stream_latency.py                      # 48 frames, tiny bundled model, 56x70, chunk 1
    python bench/stream_latency.py --frames 96 --window 8 --height 112 --width 140
    python bench/stream_latency.py --checkpoint CKPT_DIR --height 392 --width 518   # a converted real model

Streams N frames through `stac_jax.Session` twice: with `CacheConfig.full(max_frames=N)` and with
`CacheConfig.window(size=W)`. For every frame it records the `step_ms` of the step that produced it (a chunk of
`--chunk-size` frames runs as one step) and the aggregator cache size `kv_bytes` after that step. Steps that
traced (= compiled) a new step function are kept in the JSON with `"compile": true` and left out of the
summary. Frames are the bundled sample frames, cycled and resized (bicubic) when another size is asked for.

Prints a table and writes JSON and a PNG (step ms and KV MB against the frame index) to bench/out/.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import statistics
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

import stac_jax  # noqa: E402
from stac_jax.cli import TINY_CHECKPOINT, TINY_FRAMES  # noqa: E402
from stac_jax.io import list_images, read_rgb  # noqa: E402

OUT = ROOT / "bench" / "out"


def make_frames(n: int, height: int, width: int) -> list[np.ndarray]:
    """n uint8 [H, W, 3] frames: the bundled sample frames, cycled, resized when the size differs."""
    from PIL import Image

    if height % 14 or width % 14:
        raise ValueError(f"--height and --width must be multiples of 14, got {height}x{width}")
    base = []
    for path in list_images(TINY_FRAMES):
        img = read_rgb(path)
        if img.shape[:2] != (height, width):
            img = np.asarray(Image.fromarray(img).resize((width, height), Image.Resampling.BICUBIC))
        base.append(img)
    return [base[i % len(base)] for i in range(n)]


def run_policy(model, cache, frames, chunk: int, dtype: str) -> list[dict]:
    """Stream `frames` through a fresh Session; one record per frame."""
    session = stac_jax.Session(model, cache, chunk_size=chunk, dtype=dtype)
    records = []

    def take(results, traced_before):
        compiled = session.traces > traced_before
        for r in results:
            records.append({"frame": r.index, "step_ms": r.stats["step_ms"],
                            "ms_per_frame": r.stats["step_ms"] / r.stats["frames_in_step"],
                            "frames_in_step": r.stats["frames_in_step"], "kv_bytes": r.stats["kv_bytes"],
                            "kv_bytes_allocated": r.stats["kv_bytes_allocated"], "compile": compiled})

    for f in frames:
        before = session.traces
        take(session.push(f), before)
    before = session.traces
    take(session.flush(), before)
    return records


def summarise(records: list[dict]) -> dict:
    steady = [r for r in records if not r["compile"]]
    if not steady:
        raise ValueError("every step compiled: stream more frames than one chunk")
    per_frame = [r["ms_per_frame"] for r in steady]
    steps = [r["step_ms"] for r in steady]
    return {
        "frames_timed": len(steady),
        "compile_step_ms": [r["step_ms"] for r in records if r["compile"]],
        "step_ms_mean": statistics.fmean(steps), "step_ms_median": statistics.median(steps),
        "step_ms_p90": float(np.percentile(steps, 90)), "step_ms_min": min(steps), "step_ms_max": max(steps),
        "ms_per_frame_median": statistics.median(per_frame), "fps": 1000.0 / statistics.fmean(per_frame),
        "step_ms_first_timed": steps[0], "step_ms_last_timed": steps[-1],
        "kv_bytes_final": records[-1]["kv_bytes"], "kv_bytes_max": max(r["kv_bytes"] for r in records),
        "kv_bytes_allocated": records[-1]["kv_bytes_allocated"],
    }


def device_info() -> dict:
    d = jax.devices()[0]
    return {"backend": jax.default_backend(), "device_kind": d.device_kind, "device_count": jax.device_count(),
            "jax": jax.__version__, "python": platform.python_version(), "machine": platform.machine(),
            "cpu_count": os.cpu_count(), "xla_flags": os.environ.get("XLA_FLAGS", "")}


def plot(results: dict, path: pathlib.Path, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(11, 4))
    for name, res in results.items():
        recs = res["records"]
        steady = [r for r in recs if not r["compile"]]
        ax_t.plot([r["frame"] for r in steady], [r["step_ms"] for r in steady], ".-", ms=3, label=name)
        ax_m.plot([r["frame"] for r in recs], [r["kv_bytes"] / 2**20 for r in recs], ".-", ms=3, label=name)
    ax_t.set(xlabel="frame index", ylabel="step ms (compile steps left out)", title="step latency")
    ax_m.set(xlabel="frame index", ylabel="aggregator KV cache (MiB)", title="cache size")
    for ax in (ax_t, ax_m):
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=48, help="frames to stream (default 48)")
    ap.add_argument("--window", type=int, default=8, help="window cache size (frames besides frame 0)")
    ap.add_argument("--height", type=int, default=56)
    ap.add_argument("--width", type=int, default=70)
    ap.add_argument("--chunk-size", type=int, default=1)
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--checkpoint", default=TINY_CHECKPOINT, help="converted checkpoint (default: bundled tiny)")
    ap.add_argument("--out", default=str(OUT), help="output folder (default bench/out)")
    args = ap.parse_args(argv)
    if args.frames < 2 * args.chunk_size:
        ap.error("--frames must cover at least two chunks (the first one compiles)")

    model = stac_jax.load(args.checkpoint)
    frames = make_frames(args.frames, args.height, args.width)
    policies = {"full": stac_jax.CacheConfig.full(max_frames=args.frames),
                f"window:{args.window}": stac_jax.CacheConfig.window(size=args.window)}
    results = {}
    for name, cache in policies.items():
        start = time.perf_counter()
        records = run_policy(model, cache, frames, args.chunk_size, args.dtype)
        results[name] = {"summary": summarise(records), "wall_s": time.perf_counter() - start, "records": records}

    info = device_info()
    report = {
        "benchmark": "stream_latency",
        "checkpoint": os.path.relpath(args.checkpoint, ROOT) if args.checkpoint.startswith(str(ROOT)) else
        args.checkpoint,
        "model_kind": model.kind.value, "model_config": model.config.to_dict(),
        "frames": args.frames, "height": args.height, "width": args.width, "chunk_size": args.chunk_size,
        "dtype": args.dtype, "tokens_per_frame": model.config.tokens_per_frame(args.height, args.width),
        "frame_source": "bundled sample frames, cycled" + ("" if (args.height, args.width) == (56, 70) else ", resized"),
        "device": info,
        "timing": "step_ms = wall time of Session's jitted step incl. device->host copy of the outputs; steps "
                  "marked compile traced a new step function and are excluded from the summary",
        "policies": results,
    }
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"stream_latency-{info['backend']}-{args.height}x{args.width}-n{args.frames}-c{args.chunk_size}"
    (out / f"{stem}.json").write_text(json.dumps(report, indent=1))
    title = (f"{report['checkpoint']} ({model.kind.value}, embed {model.config.embed_dim}, depth "
             f"{model.config.depth}) {args.height}x{args.width}, chunk {args.chunk_size}, {args.dtype}, "
             f"{info['backend']} {info['device_kind']}")
    plot(results, out / f"{stem}.png", title)

    print(title)
    head = f"{'policy':<10} {'timed':>5} {'compile ms':>10} {'median ms':>9} {'mean ms':>8} {'p90 ms':>7} " \
           f"{'first ms':>8} {'last ms':>8} {'fps':>7} {'KV MiB end':>10} {'KV MiB alloc':>12}"
    print(head)
    print("-" * len(head))
    for name, res in results.items():
        s = res["summary"]
        compile_ms = s["compile_step_ms"][0] if s["compile_step_ms"] else float("nan")
        print(f"{name:<10} {s['frames_timed']:>5} {compile_ms:>10.0f} {s['step_ms_median']:>9.2f} "
              f"{s['step_ms_mean']:>8.2f} {s['step_ms_p90']:>7.2f} {s['step_ms_first_timed']:>8.2f} "
              f"{s['step_ms_last_timed']:>8.2f} {s['fps']:>7.1f} {s['kv_bytes_final'] / 2**20:>10.3f} "
              f"{s['kv_bytes_allocated'] / 2**20:>12.3f}")
    print(f"wrote {out / stem}.json and .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
