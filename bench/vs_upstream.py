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
  4. times each frame's call (upstream: `forward_stream` under `torch.no_grad`; stac-jax: `push`, which returns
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


def run_upstream(up: dict, model, frames, mode: str) -> dict:
    import torch

    session = up["StreamSession"](model, mode=mode)
    ms, points = [], []
    with torch.no_grad():
        for i, f in enumerate(frames):
            img = torch.from_numpy(f.astype(np.float32) / 255.0).permute(2, 0, 1)[None, None]  # [1, 1, 3, H, W]
            start = time.perf_counter()
            pred = session.forward_stream(img)
            ms.append((time.perf_counter() - start) * 1000.0)
            if i < CHECK_FRAMES:
                points.append(pred["world_points"][0, -1].numpy())
    kv = sum(t.numel() * t.element_size() for pair in session.aggregator_kv_cache_list for t in pair)
    return {"ms": ms, "compile": [False] * len(ms), "kv_bytes": int(kv), "compilations": 0, "points": points}


def run_jax(model, frames, cache) -> dict:
    import stac_jax

    session = stac_jax.Session(model, cache, chunk_size=1, dtype="float32")
    ms, compiled, points, kv = [], [], [], 0
    for i, f in enumerate(frames):
        before = session.traces
        start = time.perf_counter()
        (res,) = session.push(f)
        ms.append((time.perf_counter() - start) * 1000.0)
        compiled.append(session.traces > before)
        kv = res.stats["kv_bytes"]
        if i < CHECK_FRAMES:
            points.append(res.world_points)
    return {"ms": ms, "compile": compiled, "kv_bytes": int(kv), "compilations": session.traces,
            "kv_bytes_allocated": int(res.stats["kv_bytes_allocated"]), "points": points}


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
    args = ap.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    bad = sorted(set(modes) - set(MODES))
    if bad:
        ap.error(f"unknown modes {bad}; choose from {MODES}")
    if args.frames < 1:
        ap.error("--frames must be >= 1")

    up = import_upstream(args.upstream)
    import jax
    import torch

    import stac_jax
    from stream_latency import make_frames

    frames = make_frames(args.frames, args.height, args.width)
    torch_model = build_upstream_model(up, CONFIG, args.seed)
    results = {}
    with tempfile.TemporaryDirectory() as work:
        model = convert_model(torch_model, CONFIG, work)
        for mode in modes:
            print(f"streaming {args.frames} frames: {mode}", flush=True)
            if mode == "upstream_full":
                results[mode] = run_upstream(up, torch_model, frames, "causal")
            elif mode == "upstream_window":
                results[mode] = run_upstream(up, torch_model, frames, "window")
            elif mode == "jax_full":
                results[mode] = run_jax(model, frames, stac_jax.CacheConfig.full(max_frames=args.frames))
            else:
                results[mode] = run_jax(model, frames, stac_jax.CacheConfig.window(size=WINDOW))
    diffs = {}
    for a, b in (("jax_full", "upstream_full"), ("jax_window", "upstream_window")):
        if a in results and b in results:
            diffs[a] = float(max(np.abs(x - y).max() for x, y in zip(results[a]["points"], results[b]["points"])))
    lines = table(results, args.frames)
    print(f"\nP = {CONFIG['patch_size'] and stac_jax.ModelConfig.from_dict(CONFIG).tokens_per_frame(args.height, args.width)}"
          f" tokens/frame, {args.frames} frames, median ms per frame around each frame index:")
    print("\n".join(lines))
    for a, d in diffs.items():
        print(f"max |world_points difference| over the first {CHECK_FRAMES} frames, {a} vs upstream: {d:.2e}")
    OUT.mkdir(parents=True, exist_ok=True)
    stem = OUT / f"vs_upstream-{args.frames}"
    for r in results.values():
        r.pop("points")
    meta = {"frames": args.frames, "height": args.height, "width": args.width, "config": CONFIG, "seed": args.seed,
            "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "jax": jax.__version__, "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "world_points_max_diff": diffs, "table": lines}
    with open(f"{stem}.json", "w") as f:
        json.dump({"meta": meta, "results": results}, f, indent=1)
    plot(results, pathlib.Path(f"{stem}.png"))
    print(f"wrote {stem}.json and {stem}.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
