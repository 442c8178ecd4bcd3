"""stac-jax against upstream STream3R on the same random model and the same frames (issue 13's comparison).

    python bench/vs_upstream.py --upstream /path/to/STream3R             # 300 frames, 168x224, float32, CPU
    python bench/vs_upstream.py --upstream PATH --frames 120 --modes jax_full,upstream_full

PATH is a checkout of NIRVANALAN/STream3R; its torch code is imported from there (nothing of it is copied into
this project; it needs `torch` and `huggingface_hub` importable). The script

  1. builds one random STream3R model in upstream's torch code: C=256, an 8-layer aggregator with H=4 heads, a
     4-layer DINOv2 encoder (4 heads), the camera head's defaults (4 trunk blocks, 16 heads), DPT heads with
     128 features, channels (64, 128, 256, 256), tapping aggregator layers (1, 3, 5, 7);
  2. saves its state dict and converts it with the project's converter (`convert.convert_file`);
  3. streams the same frames (the bundled sample frames, cycled, resized to --height x --width; 168x224 gives
     P = 197 tokens per frame), one per step, through upstream `StreamSession(mode="causal")` (full) and
     `StreamSession(mode="window")` (frame 0 + the last 5 frames), and through `stac_jax.Session` with
     `CacheConfig.full(max_frames=N)` and `CacheConfig.window(size=5)`, chunk 1, float32;
  4. feeds the frames to all modes in turn (frame i to every mode, then frame i + 1), so a noisy shared machine
     loads them alike, and times each frame's call (upstream: `forward_stream` under `torch.no_grad`; stac-jax: `push`, which returns
     host numpy results), and prints the median ms per frame over frames f-2..f+2 around f = 5/50/100/200/290 (steps
     that compiled are left out of the medians and counted), the aggregator KV held at the end, the compilations,
     and the largest difference of the first frames' world points between the two implementations.

Writes bench/out/vs_upstream-<frames>.json and .png (ms per frame against the frame index).
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import statistics
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

OUT = ROOT / "bench" / "out"
MODES = ("upstream_full", "jax_full", "upstream_window", "jax_window")
POINTS = (5, 50, 100, 200, 290)
WINDOW = 5  # upstream StreamSession's window (hard-coded there)
CHECK_FRAMES = 3  # frames whose world points are compared between the implementations
CONFIG = dict(embed_dim=256, depth=8, num_heads=4, enc_depth=4, enc_heads=4, num_register_tokens=4,
              dpt_features=128, dpt_out_channels=[64, 128, 256, 256], dpt_layers=[1, 3, 5, 7], cam_trunk_depth=4,
              cam_heads=16, img_size=518, patch_size=14)


def import_upstream(path: str):
    """Upstream's torch classes, imported from a STream3R checkout (clear error when it is not one)."""
    root = pathlib.Path(path).resolve()
    if not (root / "stream3r" / "stream_session.py").is_file():
        raise SystemExit(f"--upstream {path}: no stream3r/stream_session.py there (expected a STream3R checkout)")
    sys.path.insert(0, str(root))
    try:
        from stream3r.models.components.aggregator.streamaggregator import STreamAggregator
        from stream3r.models.components.heads.camera_head import CameraHead
        from stream3r.models.components.heads.dpt_head import DPTHead
        from stream3r.models.components.layers.vision_transformer import Block, DinoVisionTransformer, MemEffAttention
        from stream3r.models.stream3r import STream3R
        from stream3r.stream_session import StreamSession
    except ImportError as e:
        raise SystemExit(f"cannot import upstream STream3R from {root}: {e} (it needs torch and huggingface_hub)")
    return dict(STreamAggregator=STreamAggregator, CameraHead=CameraHead, DPTHead=DPTHead, Block=Block,
                DinoVisionTransformer=DinoVisionTransformer, MemEffAttention=MemEffAttention, STream3R=STream3R,
                StreamSession=StreamSession)


def build_upstream_model(up: dict, cfg: dict, seed: int):
    """A random STream3R of the given size, assembled from upstream's own modules (eval mode, float32)."""
    import functools

    import torch

    torch.manual_seed(seed)
    model = up["STream3R"].__new__(up["STream3R"])  # its __init__ hard-codes the 1B sizes: assemble the parts
    torch.nn.Module.__init__(model)
    c, dim2 = cfg["embed_dim"], 2 * cfg["embed_dim"]
    agg = up["STreamAggregator"](img_size=cfg["img_size"], patch_size=cfg["patch_size"], embed_dim=c,
                                 depth=cfg["depth"], num_heads=cfg["num_heads"],
                                 num_register_tokens=cfg["num_register_tokens"], patch_embed="conv")
    agg.patch_embed = up["DinoVisionTransformer"](
        img_size=cfg["img_size"], patch_size=cfg["patch_size"], embed_dim=c, depth=cfg["enc_depth"],
        num_heads=cfg["enc_heads"], mlp_ratio=4, block_fn=functools.partial(up["Block"], attn_class=up["MemEffAttention"]),
        num_register_tokens=cfg["num_register_tokens"], interpolate_antialias=True, interpolate_offset=0.0,
        block_chunks=0, init_values=1.0)
    model.aggregator = agg
    model.camera_head = up["CameraHead"](dim_in=dim2, trunk_depth=cfg["cam_trunk_depth"], num_heads=cfg["cam_heads"])
    dpt = dict(dim_in=dim2, patch_size=cfg["patch_size"], features=cfg["dpt_features"],
               out_channels=list(cfg["dpt_out_channels"]), intermediate_layer_idx=list(cfg["dpt_layers"]))
    model.point_head = up["DPTHead"](output_dim=4, activation="inv_log", conf_activation="expp1", **dpt)
    model.depth_head = up["DPTHead"](output_dim=2, activation="exp", conf_activation="expp1", **dpt)
    with torch.no_grad():  # re-randomise the special tokens (upstream inits them ~1e-6) so their slots matter
        for name, p in model.named_parameters():
            if name.endswith(("camera_token", "register_token")):
                p.normal_(0.0, 1.0)
    return model.eval()


def convert_model(model, cfg: dict, workdir: str):
    """Save the torch state dict, convert it with the project's converter, load it as a stac_jax.Model."""
    from safetensors.torch import save_file

    import stac_jax
    from convert.__main__ import convert_file

    src = os.path.join(workdir, "model.safetensors")
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, src)
    meta = os.path.join(workdir, "meta.json")
    with open(meta, "w") as f:
        json.dump({"config": cfg}, f)
    out = os.path.join(workdir, "converted")
    convert_file(src, out, "stream3r", meta, log=lambda *_: None)
    return stac_jax.load(out)


class UpstreamRunner:
    """upstream StreamSession, one frame per call (forward_stream under torch.no_grad)."""

    def __init__(self, up: dict, model, mode: str):
        self.session = up["StreamSession"](model, mode=mode)
        self.r = {"ms": [], "compile": [], "kv_bytes": 0, "compilations": 0, "points": []}

    def step(self, i: int, frame) -> None:
        import torch

        img = torch.from_numpy(frame.astype(np.float32) / 255.0).permute(2, 0, 1)[None, None]  # [1, 1, 3, H, W]
        with torch.no_grad():
            start = time.perf_counter()
            pred = self.session.forward_stream(img)
            self.r["ms"].append((time.perf_counter() - start) * 1000.0)
        self.r["compile"].append(False)
        if i < CHECK_FRAMES:
            self.r["points"].append(pred["world_points"][0, -1].numpy())

    def result(self) -> dict:
        self.r["kv_bytes"] = int(sum(t.numel() * t.element_size()
                                     for pair in self.session.aggregator_kv_cache_list for t in pair))
        return self.r


class JaxRunner:
    """stac_jax.Session, chunk 1: `push` returns the frame's host (numpy) results."""

    def __init__(self, model, cache):
        import stac_jax

        self.session = stac_jax.Session(model, cache, chunk_size=1, dtype="float32")
        self.r = {"ms": [], "compile": [], "kv_bytes": 0, "compilations": 0, "points": []}

    def step(self, i: int, frame) -> None:
        before = self.session.traces
        start = time.perf_counter()
        (res,) = self.session.push(frame)
        self.r["ms"].append((time.perf_counter() - start) * 1000.0)
        self.r["compile"].append(self.session.traces > before)
        self.r["kv_bytes"] = int(res.stats["kv_bytes"])
        self.r["kv_bytes_allocated"] = int(res.stats["kv_bytes_allocated"])
        if i < CHECK_FRAMES:
            self.r["points"].append(res.world_points)

    def result(self) -> dict:
        self.r["compilations"] = self.session.traces
        return self.r


def prefill_upstream(runner: UpstreamRunner, f: int, p: int, height: int, width: int, seed: int) -> None:
    """Make upstream's session look as if it had streamed f frames: random aggregator / camera K, V of f frames
    ([B, H, N, D] as its attention caches them) and f frames of (zero) predictions, which it re-concatenates."""
    import torch

    g = torch.Generator().manual_seed(seed)
    s = runner.session
    for pair in s.aggregator_kv_cache_list:
        b, h, _, d = pair[0].shape
        pair[0], pair[1] = (torch.randn(b, h, f * p, d, generator=g) for _ in range(2))
    for it in s.camera_head_kv_cache_list:
        for pair in it:
            b, h, _, d = pair[0].shape
            pair[0], pair[1] = (torch.randn(b, h, f, d, generator=g) for _ in range(2))
    for key, x in list(s.predictions.items()):
        s.predictions[key] = torch.zeros((x.shape[0], f) + tuple(x.shape[2:]), dtype=x.dtype)


def prefill_jax(runner: JaxRunner, f: int, p: int, seed: int) -> None:
    """Make a stac-jax full-cache session look as if it had streamed f frames (random K, V of f*P slots)."""
    import jax
    import jax.numpy as jnp

    s = runner.session
    cache = s.cache
    agg, cam = cache.agg, cache.cam
    kk, kv = jax.random.split(jax.random.PRNGKey(seed))
    filled = jnp.arange(agg.bias.shape[-1]) < f * p  # bias [L, B, H, C] (k, v: head-major [L, B, H, C, D])
    agg = agg._replace(k=jax.random.normal(kk, agg.k.shape, agg.k.dtype), v=jax.random.normal(kv, agg.v.shape, agg.v.dtype),
                       bias=jnp.where(filled, 0.0, -jnp.inf).astype(agg.bias.dtype) + jnp.zeros_like(agg.bias))
    cam = cam._replace(bias=jnp.where(jnp.arange(cam.bias.shape[-1]) < f, 0.0, -jnp.inf).astype(cam.bias.dtype)
                       + jnp.zeros_like(cam.bias))
    s._cache = cache._replace(agg=agg, cam=cam, frames_seen=jnp.full_like(cache.frames_seen, f))
    s._next_index = f


def probe(up, torch_model, model, frames, points, p: int, args, steps: int = 5) -> dict:
    """Per-frame time at frame f without streaming f frames: caches pre-filled to f frames, then `steps` frames.

    Only the full caches (the window ones have the same shapes at every frame from 6 on)."""
    import stac_jax

    out = {"upstream_full": {}, "jax_full": {}}
    for f in points:
        runners = {"upstream_full": UpstreamRunner(up, torch_model, "causal"),
                   "jax_full": JaxRunner(model, stac_jax.CacheConfig.full(max_frames=f + steps + 1))}
        for r in runners.values():
            r.step(0, frames[0])  # builds the cache (and compiles the stac-jax step)
        prefill_upstream(runners["upstream_full"], f, p, args.height, args.width, args.seed)
        prefill_jax(runners["jax_full"], f, p, args.seed)
        for i in range(steps):
            for r in runners.values():
                r.step(f + i, frames[(f + i) % len(frames)])
        for mode, r in runners.items():
            res = r.result()
            timed = [m for m, c in zip(res["ms"][1:], res["compile"][1:]) if not c]
            out[mode][str(f)] = statistics.median(timed) if timed else None
            out[mode][f"{f}_compilations"] = res["compilations"]
        print(f"probe frame {f}: " + ", ".join(f"{m} {out[m][str(f)]:.0f} ms" for m in out), flush=True)
    return out


def median_around(ms, compiled, f: int) -> float | None:
    vals = [m for i, (m, c) in enumerate(zip(ms, compiled)) if abs(i - f) <= 2 and not c]
    return statistics.median(vals) if vals else None


def table(results: dict, n: int) -> list[str]:
    points = [p for p in POINTS if p < n]
    head = "| | " + " | ".join(str(p) for p in points) + " | KV at the end | compilations |"
    lines = [head, "|---" * (len(points) + 3) + "|"]
    for mode, r in results.items():
        cells = [median_around(r["ms"], r["compile"], p) for p in points]
        r["medians"] = dict(zip(map(str, points), cells))
        txt = ["—" if c is None else f"{c:.0f}" for c in cells]
        lines.append(f"| {mode} | " + " | ".join(txt) + f" | {r['kv_bytes'] / 1e6:.0f} MB | {r['compilations']} |")
    for a, b in (("jax_full", "upstream_full"), ("jax_window", "upstream_window")):
        if a in results and b in results:
            ratio = [None if x is None or y is None else x / y
                     for x, y in zip(results[a]["medians"].values(), results[b]["medians"].values())]
            lines.append(f"| {a} / {b} | " + " | ".join("—" if x is None else f"{x:.2f}x" for x in ratio) + " | | |")
    return lines


def plot(results: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for mode, r in results.items():
        idx = [i for i, c in enumerate(r["compile"]) if not c]
        ax.plot(idx, [r["ms"][i] for i in idx], label=mode, lw=1)
    ax.set_xlabel("frame")
    ax.set_ylabel("ms per frame")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title("same random STream3R model, same frames, CPU float32")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--upstream", required=True, help="path of a NIRVANALAN/STream3R checkout")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--height", type=int, default=168)
    ap.add_argument("--width", type=int, default=224)
    ap.add_argument("--modes", default=",".join(MODES), help=f"comma-separated subset of {','.join(MODES)}")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--probe", default="",
                    help="comma-separated frame indices (e.g. 200,290) at which to also time the full caches with "
                         "caches pre-filled to that many frames (random K, V), for when streaming that far is too slow")
    ap.add_argument("--threads", type=int, default=0,
                    help="CPU threads for both (torch.set_num_threads; XLA's Eigen pool); 0 = each one's default. "
                         "1 is far less sensitive to a loaded machine (torch's OpenMP pool suffers most)")
    args = ap.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    bad = sorted(set(modes) - set(MODES))
    if bad:
        ap.error(f"unknown modes {bad}; choose from {MODES}")
    if args.frames < 1:
        ap.error("--frames must be >= 1")

    if args.threads < 0:
        ap.error("--threads must be >= 0")
    if args.threads == 1:  # before jax is imported: XLA reads its flags once
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1").strip()
    up = import_upstream(args.upstream)
    import jax
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)

    import stac_jax
    from stream_latency import make_frames

    frames = make_frames(args.frames, args.height, args.width)
    torch_model = build_upstream_model(up, CONFIG, args.seed)
    with tempfile.TemporaryDirectory() as work:
        model = convert_model(torch_model, CONFIG, work)
        runners = {}
        for mode in modes:
            if mode.startswith("upstream"):
                runners[mode] = UpstreamRunner(up, torch_model, "causal" if mode == "upstream_full" else "window")
            else:
                cache = (stac_jax.CacheConfig.full(max_frames=args.frames) if mode == "jax_full"
                         else stac_jax.CacheConfig.window(size=WINDOW))
                runners[mode] = JaxRunner(model, cache)
        # frame by frame, the modes in turn: on a shared, noisy machine every mode sees the same load
        for i, frame in enumerate(frames):
            for runner in runners.values():
                runner.step(i, frame)
            if i % 25 == 0 or i == len(frames) - 1:
                print(f"frame {i}: " + ", ".join(f"{m} {r.r['ms'][-1]:.0f} ms" for m, r in runners.items()),
                      flush=True)
        results = {m: r.result() for m, r in runners.items()}
        p = stac_jax.ModelConfig.from_dict(CONFIG).tokens_per_frame(args.height, args.width)
        probes = probe(up, torch_model, model, frames, [int(x) for x in args.probe.split(",") if x], p, args) \
            if args.probe else {}
    diffs = {}
    for a, b in (("jax_full", "upstream_full"), ("jax_window", "upstream_window")):
        if a in results and b in results:
            diffs[a] = float(max(np.abs(x - y).max() for x, y in zip(results[a]["points"], results[b]["points"])))
    lines = table(results, args.frames)
    print(f"\nP = {p} tokens/frame, {args.frames} frames, median ms per frame around each frame index:")
    print("\n".join(lines))
    if probes:
        print("probes (caches pre-filled to frame f, median of 5 frames after it), ms per frame:")
        for f in args.probe.split(","):
            u, j = probes["upstream_full"][f], probes["jax_full"][f]
            print(f"  frame {f}: upstream_full {u:.0f}, jax_full {j:.0f}, ratio {j / u:.2f}x")
    for a, d in diffs.items():
        print(f"max |world_points difference| over the first {CHECK_FRAMES} frames, {a} vs upstream: {d:.2e}")
    OUT.mkdir(parents=True, exist_ok=True)
    stem = OUT / f"vs_upstream-{args.frames}"
    for r in results.values():
        r.pop("points")
    meta = {"frames": args.frames, "height": args.height, "width": args.width, "config": CONFIG, "seed": args.seed,
            "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "jax": jax.__version__, "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "threads_arg": args.threads, "load_average": os.getloadavg(),
            "world_points_max_diff": diffs, "table": lines, "probes": probes}
    with open(f"{stem}.json", "w") as f:
        json.dump({"meta": meta, "results": results}, f, indent=1)
    plot(results, pathlib.Path(f"{stem}.png"))
    print(f"wrote {stem}.json and {stem}.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
