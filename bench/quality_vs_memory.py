"""Quality under compression (issue 8): long looping held-out synthetic streams, one model, every cache policy.

    PYTHONPATH=. python bench/quality_vs_memory.py --checkpoint runs/small/final            # all policies
    PYTHONPATH=. python bench/quality_vs_memory.py --checkpoint CKPT --frames 40 --scenes 1 --policies stac,full
    PYTHONPATH=. python bench/quality_vs_memory.py --checkpoint CKPT --resume --write-results   # finish a run
    PYTHONPATH=. python bench/quality_vs_memory.py --checkpoint CKPT --stac-option conf_threshold=1.5 \
        --out /tmp/q.json --png /tmp/q.png                   # a diagnostic: every STAC policy with one option changed
    PYTHONPATH=. python bench/quality_vs_memory.py --checkpoint CKPT --scenes 12 --scene-seed 1003000 \
        --policies stac,full,window8,window_eq --out /tmp/q12.json --png /tmp/q12.png   # how issue 8 is judged

Issue 8's long-loop targets are judged on 12 scenes (seeds 1003000-1003011, fixed before the shipped model was
scored on them; bench/RESULTS.md "Pre-registered confirmation"): on 2 scenes the per-scene ratios swing by +-0.15.
Each Acc ratio is printed with its per-scene values and a 90% paired scene-bootstrap interval.

Streams. `--scenes` held-out scenes of the training generator (`stac_jax.eval.synthetic.training`, seeds from
`--scene-seed`, default the first held-out seed 10**6): its room, boxes, texture, field of view and photometric
jitter, and a camera on its ellipse (`random_loop`'s radii, height, bob and pan) with the angular step fixed to
`--loops` x 360° / `--frames` (default 3 loops of 300 frames: 3.6° per frame, inside the 3–60° the model was
trained on), so every region is seen `--loops` times, the last two after more than 30 frames. Rendered at
`--height` x `--width` (default 112 x 112, the training size) with exact ground truth.

Policies (`--policies`, comma-separated, default all), run in this order:
  stac              STAC defaults (chunk 4): frame 0 + 4-frame window + 2 frames of anchors + 2 frames retrieved
  full              the whole stream in the cache (chunk 1)
  window8           frame 0 + 8 frames (chunk 1): STAC's runtime budget (9 frames of tokens)
  window_eq         frame 0 + N frames with N + 1 = STAC's TOTAL KV (runtime + voxel store at the last frame, mean
                    over the scenes) / one frame's KV, so the same total memory as STAC (needs a stac run, or
                    --window-eq N)
  stac_no_anchors   use_anchors=False (AC)      stac_no_spatial  use_spatial=False (SC)
  stac_no_count_bias  count_bias=False (CB)     stac_chunk1      chunk_size=1 (CO)
  stac_gate_off     conf_threshold=1.0 (every token gets a voxel; a diagnostic of the confidence gate, not a
                    tuned setting: the trained model's confidences may never reach the authors' 2.0)

Metrics (the project's eval code, stac_jax/eval): Acc / Comp / NC (`recon_metrics`: median shift + scale, ICP,
on every `--recon-frame-stride`-th frame and every `--recon-pixel-stride`-th pixel, the same for every policy, to
keep ICP and the normals affordable), ATE / RPE (`pose_metrics`, Sim(3)), depth AbsRel and δ<1.25
(`depth_metrics`, one L1 scale per sequence), end-to-end FPS after the first chunk (`stream_sequence`),
wall time, KV bytes (peak and last frame; STAC: runtime and total = runtime + voxel entries) and for STAC the
retrieved tokens whose voxel was first observed more than 30 frames before the chunk (`revisit_tokens`, per
layer and head, summed over the steps). Per frame: depth AbsRel (with the sequence's scale) and camera position
error (after the sequence's Sim(3)), plotted against the frame index.

Writes bench/results/quality_vs_memory.json after every (policy, scene) run, so a killed run keeps what
finished (`--resume` skips them), bench/results/quality_vs_memory.png, prints the Table-1 layout and the issue's
ratios; `--write-results` puts the table into bench/RESULTS.md under "Quality under compression (issue 8)" (it
replaces that section's lead text, up to its first ### subsection, and keeps the subsections).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
if "XLA_FLAGS" not in os.environ:  # the classic CPU runtime compiles this model ~4x faster (JAX 0.10)
    os.environ["XLA_FLAGS"] = "--xla_cpu_use_thunk_runtime=false"

import jax  # noqa: E402

import stac_jax  # noqa: E402
from stac_jax.eval.depth_metrics import DepthAlign, DepthEvalConfig, depth_metrics  # noqa: E402
from stac_jax.eval.geometry import as_homogeneous, look_at  # noqa: E402
from stac_jax.eval.harness import PointSource, predicted_points, stream_sequence  # noqa: E402
from stac_jax.eval.pose_metrics import apply_sim3, pose_metrics, umeyama  # noqa: E402
from stac_jax.eval.recon_metrics import ReconEvalConfig, recon_metrics  # noqa: E402
from stac_jax.eval.synthetic import training as synth  # noqa: E402
from stac_jax.eval.synthetic.scene import Scene, TexturePattern  # noqa: E402
from stac_jax.sample import SAMPLE_PATTERN  # noqa: E402
from stac_jax.cache.stac import patch_points  # noqa: E402
from stac_jax.config import StacOptions, parse_stac_option as parse_stac_option_value  # noqa: E402
from stac_jax.step import DTYPES  # noqa: E402

RESULTS = os.path.join(ROOT, "bench", "results")
DEFAULT_JSON = os.path.join(RESULTS, "quality_vs_memory.json")
DEFAULT_PNG = os.path.join(RESULTS, "quality_vs_memory.png")
RESULTS_MD = os.path.join(ROOT, "bench", "RESULTS.md")
SECTION = "## Quality under compression (issue 8)"
DEPTH_CONFIG = DepthEvalConfig(max_depth=70.0, post_clip_max=None, align=DepthAlign.SCALE)
FULL_NAME = "full"


# ------------------------------------------------------------------------------------------- policies

@dataclasses.dataclass(frozen=True)
class Policy:
    name: str
    label: str  # the table's row name
    kind: str  # "full" | "window" | "window_eq" | "stac"
    window: int = 0
    stac: tuple = ()  # StacOptions overrides

    def cache_config(self, frames: int, window_eq: int | None = None, revisit_frames: int = 30,
                     stac_options: dict | None = None):
        if self.kind == "full":
            return stac_jax.CacheConfig.full(max_frames=frames)
        if self.kind == "window":
            return stac_jax.CacheConfig.window(self.window)
        if self.kind == "window_eq":
            if window_eq is None:
                raise ValueError("window_eq needs STAC's total memory: run the stac policy first or give --window-eq")
            return stac_jax.CacheConfig.window(window_eq)
        return stac_jax.CacheConfig.stac(**{**(stac_options or {}), **dict(self.stac)}, revisit_frames=revisit_frames)


POLICIES = (
    Policy("stac", "STAC", "stac"),
    Policy(FULL_NAME, "full", "full"),
    Policy("window8", "W8", "window", window=8),
    Policy("window_eq", "W (eq. total)", "window_eq"),
    Policy("stac_no_anchors", "STAC w/o AC", "stac", stac=(("use_anchors", False),)),
    Policy("stac_no_spatial", "STAC w/o SC", "stac", stac=(("use_spatial", False),)),
    Policy("stac_no_count_bias", "STAC w/o CB", "stac", stac=(("count_bias", False),)),
    Policy("stac_chunk1", "STAC w/o CO (chunk 1)", "stac", stac=(("chunk_size", 1),)),
    # diagnostic, not a tuned default: confidences are >= 1 (1 + exp), so 1.0 lets every token into the voxels
    Policy("stac_gate_off", "STAC, conf gate off (diagnostic)", "stac", stac=(("conf_threshold", 1.0),)),
    # diagnostics: how far back the full cache's gain reaches (not in the default "all" table)
    Policy("window16", "W16 (diagnostic)", "window", window=16),
    Policy("window32", "W32 (diagnostic)", "window", window=32),
    Policy("window64", "W64 (diagnostic)", "window", window=64),
)
DIAGNOSTIC_WINDOWS = ("window16", "window32", "window64")
BY_NAME = {p.name: p for p in POLICIES}


def parse_stac_option(text: str) -> tuple[str, object]:
    """`name=value` for a StacOptions field (`stac_jax.config.parse_stac_option`); not `revisit_frames`, which
    this script sets with its own flag."""
    try:
        name, value = parse_stac_option_value(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    if name == "revisit_frames":
        raise argparse.ArgumentTypeError("set revisit_frames with --revisit-frames, not --stac-option")
    return name, value


def parse_policies(text: str) -> list[Policy]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in BY_NAME]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown policies {unknown}; choose from {list(BY_NAME)} or 'all'")
    return [p for p in POLICIES if p.name in names]  # the fixed order: stac first (window_eq needs it)


# ------------------------------------------------------------------------------------------- streams

@dataclasses.dataclass(frozen=True)
class LongStream:
    seed: int
    frames: np.ndarray  # [S, H, W, 3] uint8 model inputs
    depth: np.ndarray  # [S, H, W]
    points: np.ndarray  # [S, H, W, 3] world
    valid: np.ndarray  # [S, H, W]
    c2w: np.ndarray  # [S, 4, 4]
    intrinsic: np.ndarray  # [3, 3]
    step_deg: float


def long_loop(rng: np.random.Generator, config, num_frames: int, loops: float) -> tuple[np.ndarray, float]:
    """`training.random_loop` with the angular step fixed to loops x 360° / num_frames ([S, 4, 4] c2w, step in
    degrees). The same draws in the same order (the step's magnitude is drawn and replaced), the same formulas."""
    lx, ly = config.room_half
    a, b = rng.uniform(0.45, 0.7) * lx, rng.uniform(0.45, 0.7) * ly
    height = rng.uniform(1.0, min(1.8, config.room_height - 0.5))
    rng.uniform(np.log(3.0), np.log(60.0))  # random_loop's step magnitude: replaced below
    step = 2 * np.pi * loops / num_frames * rng.choice([-1.0, 1.0])
    phase = rng.uniform(0, 2 * np.pi)
    bob, pan, look_z = rng.uniform(0.0, 0.25), rng.uniform(0.0, 0.7), rng.uniform(0.3, 1.2)
    out = np.empty((num_frames, 4, 4))
    for i, th in enumerate(phase + step * np.arange(num_frames)):
        eye = np.array([a * np.cos(th), b * np.sin(th), height + bob * np.sin(3 * th)])
        p = pan * np.sin(2 * th)
        target = np.array([-0.8 * lx * np.cos(th + p), -0.8 * ly * np.sin(th + p), look_z + 0.2 * np.cos(2 * th)])
        out[i] = look_at(eye, target)
    return out, float(np.rad2deg(abs(step)))


def make_long_stream(seed: int, frames: int, height: int, width: int, loops: float,
                     pattern: TexturePattern = SAMPLE_PATTERN) -> LongStream:
    """A held-out scene of the training generator with a `loops`-times orbit (deterministic in its arguments;
    `pattern`: the surfaces' texture, the room and path being the same for either)."""
    if synth.split_of(seed) is not synth.Split.HELD_OUT:
        raise ValueError(f"scene seed {seed} is in the training split; held-out seeds start at {synth.HELD_OUT_START}")
    rng = np.random.default_rng([seed, 0x5EC, 0x100])
    config = synth.random_scene_config(rng, seed, pattern)
    scene = Scene(config)
    for _ in range(32):
        c2w, step_deg = long_loop(rng, config, frames, loops)
        if scene.inside(c2w[:, :3, 3]).all():
            break
    else:
        raise RuntimeError(f"seed {seed}: no camera path in free space")
    k = synth.centred_intrinsic(rng, height, width)
    views = [scene.render(c, k, height, width) for c in c2w]
    images = synth.photometric_jitter(rng, np.stack([v.image for v in views]).astype(np.float32) / 255.0)
    depth = np.stack([v.depth for v in views]).astype(np.float32)
    points = np.stack([v.points for v in views]).astype(np.float32)
    valid = np.isfinite(depth) & (depth > 0) & np.isfinite(points).all(axis=-1)
    u8 = np.clip(np.round(images * 255.0), 0, 255).astype(np.uint8)  # 8-bit frames, as a camera gives
    return LongStream(seed, u8, depth, points, valid, c2w, k, step_deg)


# ------------------------------------------------------------------------------------------- one run

def recording_stream(log: list, confs: list):
    """`stac_jax.stream` that also appends every frame's stats to `log` and its point confidences to `confs`
    (the harness's `stream_fn`)."""
    def fn(frames, model, **kw):
        for r in stac_jax.stream(frames, model, **kw):
            log.append(dict(r.stats, index=r.index))
            confs.append(r.world_points_conf)
            yield r
    return fn


def per_frame_errors(stream: LongStream, out, depth_scale: float) -> dict:
    """Depth AbsRel of each frame with the sequence's scale; camera position error after the sequence's Sim(3)."""
    absrel = [depth_metrics(depth_scale * d, g, dataclasses.replace(DEPTH_CONFIG, align=DepthAlign.METRIC)).abs_rel
              for d, g in zip(out.depth, stream.depth)]
    pred_c2w = np.linalg.inv(as_homogeneous(out.extrinsic))
    sim3 = umeyama(pred_c2w[:, :3, 3], stream.c2w[:, :3, 3], with_scale=True)
    pos_err = np.linalg.norm(apply_sim3(sim3, pred_c2w)[:, :3, 3] - stream.c2w[:, :3, 3], axis=1)
    return dict(depth_abs_rel=[float(x) for x in absrel], position_error=[float(x) for x in pos_err])


def loop_split(per_frame: dict, loops: float) -> dict:
    """Mean per-frame errors over the first loop (places seen for the first time) and the later loops (revisits)."""
    n = len(per_frame["depth_abs_rel"])
    first = max(1, min(n, int(math.ceil(n / loops))))
    out = {}
    for key in ("depth_abs_rel", "position_error"):
        y = np.asarray(per_frame[key])
        out[f"{key}_first_loop"] = float(np.mean(y[:first]))
        out[f"{key}_later_loops"] = float(np.mean(y[first:])) if first < n else float("nan")
    return out


def score(stream: LongStream, out, recon_frame_stride: int, recon_pixel_stride: int, loops: float = 1.0) -> dict:
    """Every metric of one streamed sequence (the project's eval functions)."""
    f, p = recon_frame_stride, recon_pixel_stride
    pred_pts = predicted_points(out, PointSource.DEPTH)[::f, ::p, ::p]
    gt_pts, gt_valid = stream.points[::f, ::p, ::p], stream.valid[::f, ::p, ::p]
    window = min(224, gt_pts.shape[1], gt_pts.shape[2])
    recon = recon_metrics(gt_pts, gt_valid, stream.c2w[0], pred_pts, ReconEvalConfig(window=window)).as_dict()
    pred_c2w = np.linalg.inv(as_homogeneous(out.extrinsic))
    pose = pose_metrics(stream.c2w, pred_c2w).as_dict()
    depth = depth_metrics(out.depth, stream.depth, DEPTH_CONFIG).as_dict()
    length = float(np.sum(np.linalg.norm(np.diff(stream.c2w[:, :3, 3], axis=0), axis=1)))
    per_frame = per_frame_errors(stream, out, depth["scale"])
    return dict(recon, **pose, abs_rel=depth["abs_rel"], delta_125=depth["delta_125"], depth_scale=depth["scale"],
                trajectory_length=length, ate_fraction=pose["ate"] / length if length > 0 else float("nan"),
                **loop_split(per_frame, loops), per_frame=per_frame)


def memory_and_revisits(log: list[dict], chunk: int) -> dict:
    total = [float(s.get("kv_bytes_total", s["kv_bytes"])) for s in log]
    runtime = [float(s.get("kv_bytes_runtime", s["kv_bytes"])) for s in log]
    res = dict(kv_bytes_total_peak=max(total), kv_bytes_total_last=total[-1], kv_bytes_runtime_peak=max(runtime),
               kv_bytes_runtime_last=runtime[-1], voxel_bytes_last=float(log[-1].get("voxel_bytes", 0)),
               kv_bytes_total_per_frame=total)
    steps = log[chunk - 1::chunk] if len(log) % chunk == 0 else log[chunk - 1::chunk] + [log[-1]]
    if "revisit_tokens" in log[-1]:
        revisit = [int(s["revisit_tokens"]) for s in steps]
        retrieved = [int(s["retrieved_tokens"]) for s in steps]
        res.update(revisit_tokens=int(sum(revisit)), retrieved_tokens=int(sum(retrieved)),
                   revisit_fraction=sum(revisit) / sum(retrieved) if sum(retrieved) else 0.0,
                   steps_with_revisits=int(sum(r > 0 for r in revisit)), revisit_per_step=revisit,
                   retrieved_per_step=retrieved, active_voxels_last=int(log[-1]["active_voxels"]),
                   evicted_voxels_last=int(log[-1]["evicted_voxels"]),
                   dropped_tokens_last=int(log[-1]["dropped_tokens"]))
    return res


def run_one(model, stream: LongStream, policy: Policy, window_eq: int | None, args) -> dict:
    cache = policy.cache_config(len(stream.frames), window_eq, args.revisit_frames, args.stac_option)
    chunk = cache.default_chunk_size()
    log: list[dict] = []
    confs: list[np.ndarray] = []
    opts = cache.stac_options or StacOptions()
    t0, c0 = time.perf_counter(), time.process_time()
    out = stream_sequence(stream.frames, model, cache, recording_stream(log, confs), chunk_size=chunk,
                          dtype=args.dtype, warmup=chunk)
    stream_s, stream_cpu = time.perf_counter() - t0, time.process_time() - c0
    t1, c1 = time.perf_counter(), time.process_time()
    metrics = score(stream, out, args.recon_frame_stride, args.recon_pixel_stride, args.loops)
    res = dict(policy=policy.name, label=policy.label, scene_seed=stream.seed, frames=len(stream.frames), chunk=chunk,
               window=(policy.window if policy.kind == "window" else window_eq if policy.kind == "window_eq" else None),
               runtime_s=out.seconds, fps=out.fps, fps_with_compile=out.fps_with_compile, step_ms=out.step_ms,
               score_s=time.perf_counter() - t1, wall_s=stream_s + time.perf_counter() - t1,
               stream_cpu_s=stream_cpu, score_cpu_s=time.process_time() - c1, **metrics,
               **memory_and_revisits(log, chunk),
               diagnostics=diagnostics(log, np.stack(confs), out.depth, opts, model.config.patch_size))
    return res


def diagnostics(log: list[dict], conf: np.ndarray, depth: np.ndarray, opts, patch: int) -> dict:
    """What decides whether STAC's spatial cache can work with this model (issue 8, item 4): how many tokens pass
    the confidence gate (patch-centre confidences, as the step samples them; conf [S, H, W]), how large the scene
    is in voxels of the model's units (median predicted depth [S, H, W] / voxel size), how full the store gets."""
    _, centre_conf = patch_points(np.zeros(conf.shape + (3,), np.float32), conf, patch)
    depth = float(np.median(depth))
    out = dict(conf_threshold=opts.conf_threshold,
               conf_pass_fraction=float(np.mean(np.asarray(centre_conf) > opts.conf_threshold)),
               conf_quantiles={f"p{q}": float(np.quantile(np.asarray(centre_conf), q / 100)) for q in (10, 50, 90, 99)},
               median_depth_model_units=depth, voxel_size=opts.voxel_size,
               median_depth_in_voxels=depth / opts.voxel_size,
               retrieval_radius_model_units=opts.retrieval_radius * opts.voxel_size)
    if "retrieval_overflow" in log[-1]:
        out.update(retrieval_overflow_max=int(max(s["retrieval_overflow"] for s in log)),
                   active_voxels_max=int(max(s["active_voxels"] for s in log)))
    return out


# ------------------------------------------------------------------------------------------- summary

MEAN_KEYS = ("acc", "acc_med", "comp", "comp_med", "nc", "nc_med", "ate", "rpe_trans", "rpe_rot", "ate_fraction",
             "abs_rel", "delta_125", "runtime_s", "fps", "kv_bytes_total_peak", "kv_bytes_total_last",
             "kv_bytes_runtime_peak", "kv_bytes_runtime_last", "voxel_bytes_last", "depth_abs_rel_first_loop",
             "depth_abs_rel_later_loops", "position_error_first_loop", "position_error_later_loops")


def summarise(runs: dict) -> dict:
    """Mean over scenes per policy (revisit counts summed)."""
    out = {}
    for name, by_scene in runs.items():
        rs = list(by_scene.values())
        if not rs:
            continue
        s = {k: float(np.mean([r[k] for r in rs])) for k in MEAN_KEYS}
        s.update(label=rs[0]["label"], scenes=len(rs), chunk=rs[0]["chunk"], window=rs[0]["window"])
        if "revisit_tokens" in rs[0]:
            s["revisit_tokens"] = int(sum(r["revisit_tokens"] for r in rs))
            s["retrieved_tokens"] = int(sum(r["retrieved_tokens"] for r in rs))
            s["revisit_fraction"] = s["revisit_tokens"] / s["retrieved_tokens"] if s["retrieved_tokens"] else 0.0
        out[name] = s
    return out


def bootstrap_ratio_interval(numer: list[float], denom: list[float], level: float = 0.90, draws: int = 10000,
                             seed: int = 0) -> tuple[float, float]:
    """Percentile interval of mean(numer) / mean(denom) when the scenes are resampled with replacement, paired
    (scene k's two values stay together): how far the ratio of means could move with another draw of scenes."""
    numer, denom = np.asarray(numer, np.float64), np.asarray(denom, np.float64)
    if numer.shape != denom.shape or numer.ndim != 1 or numer.size == 0:
        raise ValueError(f"paired per-scene values needed, got shapes {numer.shape} and {denom.shape}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if draws < 1:
        raise ValueError(f"draws must be >= 1, got {draws}")
    pick = np.random.default_rng(seed).integers(0, numer.size, size=(draws, numer.size))
    stat = numer[pick].mean(axis=1) / denom[pick].mean(axis=1)
    tail = (1 - level) / 2
    return float(np.quantile(stat, tail)), float(np.quantile(stat, 1 - tail))


def ratios(summary: dict, runs: dict | None = None) -> dict:
    """The issue's targets as numbers: STAC Acc vs full (within 15%?), vs window8; STAC total KV / full KV; the Acc
    ratios also per scene (how consistent a small difference is)."""
    st, full, w8, weq = (summary.get(n) for n in ("stac", FULL_NAME, "window8", "window_eq"))
    out = {}
    runs = runs or {}
    for other in (FULL_NAME, "window8", "window_eq"):
        both = sorted(set(runs.get("stac", {})) & set(runs.get(other, {})))
        if both:
            stac_acc = [runs["stac"][k]["acc"] for k in both]
            other_acc = [runs[other][k]["acc"] for k in both]
            out[f"stac_acc_over_{other}_per_scene"] = [a / b for a, b in zip(stac_acc, other_acc)]
            if len(both) > 1:
                out[f"stac_acc_over_{other}_90pct"] = list(bootstrap_ratio_interval(stac_acc, other_acc))
    if st:
        out["stac_voxel_store_empty"] = bool(st["voxel_bytes_last"] == 0)
    if st and full:
        out["stac_acc_over_full"] = st["acc"] / full["acc"]
        out["stac_acc_within_15pct_of_full"] = bool(st["acc"] <= 1.15 * full["acc"])
        out["stac_total_kv_over_full_last"] = st["kv_bytes_total_last"] / full["kv_bytes_total_last"]
        out["stac_total_kv_le_15pct_of_full"] = bool(out["stac_total_kv_over_full_last"] <= 0.15)
    if st and w8:
        out["stac_acc_over_window8"] = st["acc"] / w8["acc"]
        out["stac_better_than_window8"] = bool(st["acc"] < w8["acc"])
    if st and weq:
        out["stac_acc_over_window_eq"] = st["acc"] / weq["acc"]
        out["stac_better_than_window_eq"] = bool(st["acc"] < weq["acc"])
    return out


def row_label(policy: Policy, label: str, window) -> str:
    return f"W{window} (eq. total)" if policy.kind == "window_eq" else label


def markdown(summary: dict, meta: dict) -> str:
    """The paper's Table 1 layout (Acc / Comp / NC mean and median, Mem, FPS) plus pose, depth and revisits."""
    head = ["Method", "chunk", "Acc↓ mean", "Acc↓ med", "Comp↓ mean", "Comp↓ med", "NC↑ mean", "NC↑ med",
            "ATE↓", "RPE trans↓", "RPE rot↓", "AbsRel↓", "δ<1.25↑ (%)", "revisit tok.",
            "Mem last (MB) total (runtime)", "Mem peak (MB)", "runtime (s)", "FPS↑"]
    mb = float(1 << 20)
    lines = [f"**Quality under compression: {meta['scenes']} held-out scene(s), {meta['frames']} frames, "
             f"{meta['loops']} loops ({meta['step_deg']:.1f}°/frame), {meta['height']}x{meta['width']}, "
             f"checkpoint `{meta['checkpoint']}`"
             + (f", STAC options {meta['stac_options']}" if meta.get("stac_options") else "") + "**", "",
             "| " + " | ".join(head) + " |", "|" + "|".join(["---"] + [":---:"] * (len(head) - 1)) + "|"]
    for p in POLICIES:
        s = summary.get(p.name)
        if s is None:
            continue
        label = row_label(p, s["label"], s["window"])
        mem_last = f"{s['kv_bytes_total_last'] / mb:.2f}"
        if s["kv_bytes_total_last"] != s["kv_bytes_runtime_last"]:
            mem_last += f" ({s['kv_bytes_runtime_last'] / mb:.2f})"
        rev = (f"{s['revisit_tokens']} / {s['retrieved_tokens']}" if "revisit_tokens" in s else "–")
        row = [label, str(s["chunk"])] + [f"{s[k]:.3f}" for k in ("acc", "acc_med", "comp", "comp_med", "nc", "nc_med",
                                                                   "ate", "rpe_trans", "rpe_rot", "abs_rel")]
        row += [f"{100 * s['delta_125']:.1f}", rev, mem_last, f"{s['kv_bytes_total_peak'] / mb:.2f}",
                f"{s['runtime_s']:.1f}", f"{s['fps']:.2f}"]
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    lines.append("Acc/Comp in GT metres after the median scale + ICP alignment of the recon protocol (frame stride "
                 f"{meta['recon_frame_stride']}, pixel stride {meta['recon_pixel_stride']}); ATE/RPE trans in "
                 "metres after Sim(3); AbsRel/δ with one scale per sequence; revisit tok. = retrieved tokens (per "
                 f"layer and head, summed over steps and scenes) from voxels first seen > {meta['revisit_frames']} "
                 "frames before the chunk "
                 "/ all retrieved; Mem = KV bytes (STAC: total = runtime + voxel entries; MB = 2^20 bytes).")
    return "\n".join(lines) + "\n"


def revisit_table(summary: dict, runs: dict) -> str:
    """Per policy: per-frame errors on the first loop vs the later loops (the revisits), and STAC's diagnostics."""
    head = ["Method", "AbsRel 1st loop", "AbsRel later loops", "pos. err 1st loop (m)", "pos. err later (m)",
            "revisit / retrieved tok.", "conf-gate pass", "median depth (voxels)", "max voxels", "overflow"]
    lines = ["**Revisits: per-frame errors on the first loop vs the later loops**", "",
             "| " + " | ".join(head) + " |", "|" + "|".join(["---"] + [":---:"] * (len(head) - 1)) + "|"]
    for p in POLICIES:
        s = summary.get(p.name)
        if s is None:
            continue
        rs = list(runs[p.name].values())
        diag = lambda k: float(np.mean([r["diagnostics"][k] for r in rs]))  # noqa: E731
        row = [row_label(p, s["label"], s["window"])] + [
            f"{s[k]:.3f}" for k in ("depth_abs_rel_first_loop", "depth_abs_rel_later_loops",
                                    "position_error_first_loop", "position_error_later_loops")]
        row.append(f"{s['revisit_tokens']} / {s['retrieved_tokens']}" if "revisit_tokens" in s else "–")
        gate = f"{100 * diag('conf_pass_fraction'):.0f}%"
        if all("conf_quantiles" in r["diagnostics"] for r in rs):
            q = lambda k: float(np.mean([r["diagnostics"]["conf_quantiles"][k] for r in rs]))  # noqa: E731
            gate += f" (conf p50 {q('p50'):.2f}, p99 {q('p99'):.2f})"
        row += [gate, f"{diag('median_depth_in_voxels'):.0f}"]
        if "active_voxels_max" in rs[0]["diagnostics"]:
            row += [f"{diag('active_voxels_max'):.0f}", f"{diag('retrieval_overflow_max'):.0f}"]
        else:
            row += ["–", "–"]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "conf-gate pass: patch-centre point confidences above STAC's `conf_threshold` (only those tokens get "
              "a voxel); median depth in voxels: the model's median predicted depth / `voxel_size` (retrieval reaches "
              "`retrieval_radius` voxels); max voxels: most voxels in the store; overflow: most neighbour voxels left "
              "out of one retrieval."]
    return "\n".join(lines) + "\n"


def ratio_lines(r: dict, meta: dict) -> str:
    out = []
    def per(key: str) -> str:
        if key not in r:
            return ""
        text = " (per scene: " + ", ".join(f"{x:.3f}" for x in r[key])
        interval = key.replace("_per_scene", "_90pct")
        if interval in r:
            text += f"; 90% scene-bootstrap interval {r[interval][0]:.3f}–{r[interval][1]:.3f}"
        return text + ")"

    if "stac_acc_over_full" in r:
        out.append(f"- STAC Acc / full Acc = {r['stac_acc_over_full']:.3f}{per('stac_acc_over_full_per_scene')} "
                   f"(target ≤ 1.15: {'met' if r['stac_acc_within_15pct_of_full'] else 'NOT met'})")
        out.append(f"- STAC total KV / full KV at frame {meta['frames']} = {r['stac_total_kv_over_full_last']:.3f} "
                   f"(target ≤ 0.15: {'met' if r['stac_total_kv_le_15pct_of_full'] else 'NOT met'})")
    if "stac_acc_over_window8" in r:
        out.append(f"- STAC Acc / W8 Acc = {r['stac_acc_over_window8']:.3f}{per('stac_acc_over_window8_per_scene')} "
                   f"(target < 1: {'met' if r['stac_better_than_window8'] else 'NOT met'})")
    if "stac_acc_over_window_eq" in r:
        out.append(f"- STAC Acc / W(eq. total, W{meta.get('window_eq')}) Acc = {r['stac_acc_over_window_eq']:.3f}"
                   f"{per('stac_acc_over_window_eq_per_scene')}")
    if r.get("stac_voxel_store_empty"):
        out.append("- STAC's voxel store stayed EMPTY (no token passed the confidence gate, see the Revisits table): "
                   "STAC ran as frame 0 + window + anchors, and its spatial cache was not tested")
    return "\n".join(out) + ("\n" if out else "")


def write_results_md(text: str, path: str = RESULTS_MD) -> None:
    """Replace (or append) the lead text of the section "Quality under compression (issue 8)" of bench/RESULTS.md
    with `text`: everything up to the section's first ### subsection or the next ## section, whichever comes first
    (the subsections, earlier runs written by hand, are kept)."""
    old = open(path).read() if os.path.exists(path) else "# Benchmark results\n"
    start = old.find(SECTION)
    body = f"{SECTION}\n\n{text.rstrip()}\n"
    if start < 0:
        new = old.rstrip() + "\n\n" + body
    else:
        ends = [i for i in (old.find("\n## ", start + len(SECTION)), old.find("\n### ", start + len(SECTION)))
                if i >= 0]
        nxt = min(ends) if ends else -1
        new = old[:start] + body + ("" if nxt < 0 else "\n" + old[nxt + 1:])
    with open(path + ".tmp", "w") as f:
        f.write(new)
    os.replace(path + ".tmp", path)


def plot(runs: dict, path: str, smooth: int = 9) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 10), sharex=True)
    for p in POLICIES:
        by_scene = runs.get(p.name)
        if not by_scene:
            continue
        rs = list(by_scene.values())
        label = row_label(p, rs[0]["label"], rs[0]["window"])
        colour = plt.get_cmap("tab10")(POLICIES.index(p) % 10)
        for ax, key in zip(axes[:2], ("depth_abs_rel", "position_error")):
            y = np.mean([r["per_frame"][key] for r in rs], axis=0)
            k = min(smooth, len(y))
            ys = np.convolve(y, np.ones(k) / k, mode="valid")
            ax.plot(np.arange(len(ys)) + k // 2, ys, label=label, lw=1.2, color=colour)
        if "revisit_per_step" in rs[0]:
            chunk = rs[0]["chunk"]
            rev = np.mean([r["revisit_per_step"] for r in rs], axis=0)
            axes[2].plot(np.arange(len(rev)) * chunk + chunk - 1, rev / chunk, label=label, lw=1.0, color=colour)
    axes[0].set_ylabel(f"depth AbsRel per frame\n(moving mean of {smooth})")
    axes[1].set_ylabel("camera position error (m)\nafter Sim(3)")
    axes[2].set_ylabel("revisit tokens retrieved\nper frame (per layer, head)")
    axes[2].set_xlabel("frame index")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------- the run

def save_json(path: str, obj) -> None:
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(obj, f, indent=1, default=float)
    os.replace(path + ".tmp", path)


def frame_kv_bytes(model, height: int, width: int, dtype: str) -> int:
    """K + V bytes of one frame's tokens in every layer and head (what a frame policy caches per frame)."""
    m = model.config
    item = np.dtype(DTYPES[dtype]).itemsize
    return m.depth * m.num_heads * m.head_dim * 2 * item * m.tokens_per_frame(height, width)


def equal_total_window(runs: dict, frame_bytes: int) -> int | None:
    """Window size N whose cache (frame 0 + N frames) holds STAC's mean total KV bytes at the last frame."""
    st = list(runs.get("stac", {}).values())
    if not st:
        return None
    total = float(np.mean([r["kv_bytes_total_last"] for r in st]))
    return max(1, int(round(total / frame_bytes)) - 1)


def run_config(args) -> dict:
    return dict(checkpoint=os.path.abspath(args.checkpoint), frames=args.frames, loops=args.loops,
                height=args.height, width=args.width, texture=args.texture, scene_seed=args.scene_seed,
                dtype=args.dtype,
                recon_frame_stride=args.recon_frame_stride, recon_pixel_stride=args.recon_pixel_stride,
                revisit_frames=args.revisit_frames, **({"stac_options": args.stac_option} if args.stac_option else {}))


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.jit_cache:
        jax.config.update("jax_compilation_cache_dir", args.jit_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    model = stac_jax.load(args.checkpoint)
    cfg = run_config(args)
    results = {"config": cfg, "runs": {}}
    if args.resume and os.path.exists(args.out):
        old = json.load(open(args.out))
        if old.get("config") == cfg:
            results = old
            print(f"resuming: {sum(len(v) for v in old['runs'].values())} finished run(s) in {args.out}")
        else:
            print(f"not resuming: {args.out} was made with another configuration")
    runs = results["runs"]
    seeds = [args.scene_seed + i for i in range(args.scenes)]
    t0 = time.perf_counter()
    streams = {s: make_long_stream(s, args.frames, args.height, args.width, args.loops, TexturePattern(args.texture))
               for s in seeds}
    step_deg = next(iter(streams.values())).step_deg
    print(f"rendered {len(seeds)} scene(s) x {args.frames} frames at {args.height}x{args.width} in "
          f"{time.perf_counter() - t0:.1f} s; {args.loops} loops, {step_deg:.2f}°/frame (training: 3–60°)")
    if not 3.0 <= step_deg <= 60.0:
        print(f"WARNING: {step_deg:.2f}°/frame is outside the training range 3–60°")
    frame_bytes = frame_kv_bytes(model, args.height, args.width, args.dtype)
    results.update(frame_kv_bytes=frame_bytes, step_deg=step_deg,
                   tokens_per_frame=model.config.tokens_per_frame(args.height, args.width),
                   model_config=model.config.to_dict(), machine=args.machine)
    todo = [(p, s) for p in args.policies for s in seeds if str(s) not in runs.get(p.name, {})]
    per_frame_cost: list[float] = []  # wall seconds per frame of finished runs (stream + scoring)
    for i, (policy, seed) in enumerate(todo):
        window_eq = args.window_eq or equal_total_window(runs, frame_bytes)
        if policy.kind == "window_eq":
            results["window_eq"] = dict(size=window_eq, frame_kv_bytes=frame_bytes, source=(
                "--window-eq" if args.window_eq else "STAC total KV at the last frame (mean over scenes) / one "
                "frame's KV bytes, minus frame 0 (kept besides the window)"))
            print(f"window_eq: W{window_eq} ({results['window_eq']['source']})")
        res = run_one(model, streams[seed], policy, window_eq, args)
        runs.setdefault(policy.name, {})[str(seed)] = res
        per_frame_cost.append(res["wall_s"] / res["frames"])
        results["summary"] = summarise(runs)
        results["ratios"] = ratios(results["summary"], runs)
        results["window_eq_size"] = equal_total_window(runs, frame_bytes)
        save_json(args.out, results)
        left = len(todo) - i - 1
        eta = left * args.frames * float(np.mean(per_frame_cost))
        rev = (f"  revisit {res['revisit_tokens']}/{res['retrieved_tokens']}, conf-gate pass "
               f"{100 * res['diagnostics']['conf_pass_fraction']:.0f}%" if "revisit_tokens" in res else "")
        print(f"[{i + 1}/{len(todo)}] {policy.name:18s} scene {seed}: stream {res['runtime_s']:6.1f} s "
              f"({res['fps']:.2f} fps), scoring {res['score_s']:5.1f} s, Acc {res['acc']:.4f} AbsRel "
              f"{res['abs_rel']:.3f} ATE {res['ate']:.3f}, KV last {res['kv_bytes_total_last'] / 2**20:.2f} MB{rev}; "
              f"predicted time left {eta / 60:.1f} min", flush=True)
    summary = results.get("summary") or summarise(runs)
    results["window_eq_size"] = equal_total_window(runs, frame_bytes)
    meta = dict(cfg, scenes=len(seeds), step_deg=step_deg,
                window_eq=results.get("window_eq", {}).get("size", results["window_eq_size"]))
    table = markdown(summary, meta)
    rl = ratio_lines(ratios(summary, runs), meta)
    table += "\n" + revisit_table(summary, runs)
    print()
    print(table)
    print(rl)
    if runs:
        plot(runs, args.png)
        print(f"wrote {args.out} and {args.png}")
    if args.write_results:
        cmd = " ".join(["python bench/quality_vs_memory.py"] + list(argv if argv is not None else sys.argv[1:]))
        note = (f"`{cmd}`"
                f" — {args.machine}. JSON: bench/results/{os.path.basename(args.out)}, plot: "
                f"bench/results/{os.path.basename(args.png)}.\n\n")
        write_results_md(note + table + "\n" + rl)
        print(f"wrote the section '{SECTION[3:]}' of {RESULTS_MD}")
    return results


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=None, help="stac_jax checkpoint (default: the shipped demo model)")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--loops", type=float, default=3.0, help="orbits of the room over the stream")
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--scene-seed", type=int, default=synth.HELD_OUT_START,
                    help="first scene seed (held out: >= 10**6)")
    ap.add_argument("--height", type=int, default=112)
    ap.add_argument("--width", type=int, default=112)
    ap.add_argument("--texture", choices=[p.value for p in TexturePattern], default=SAMPLE_PATTERN.value,
                    help="the rooms' surface texture (default: the sample's, stac_jax.sample.SAMPLE_PATTERN)")
    ap.add_argument("--policies", type=lambda s: ([p for p in POLICIES if p.name not in DIAGNOSTIC_WINDOWS]
                                                  if s == "all" else parse_policies(s)),
                    default=[p for p in POLICIES if p.name not in DIAGNOSTIC_WINDOWS],
                    help="comma-separated: " + ", ".join(BY_NAME) + " ('all', the default: every one but the "
                         "diagnostic windows " + ", ".join(DIAGNOSTIC_WINDOWS) + ")")
    ap.add_argument("--window-eq", type=int, default=None, help="window_eq size (default: from the stac runs)")
    ap.add_argument("--recon-frame-stride", type=int, default=2, help="recon metrics on every n-th frame")
    ap.add_argument("--recon-pixel-stride", type=int, default=4, help="recon metrics on every n-th pixel row/col")
    ap.add_argument("--revisit-frames", type=int, default=30,
                    help="STAC's revisit stat counts voxels first seen more than this many frames before the chunk")
    ap.add_argument("--stac-option", type=parse_stac_option, action="append", default=[], metavar="NAME=VALUE",
                    help="override a StacOptions field in every STAC policy (repeatable; diagnostics, e.g. "
                         "conf_threshold=1.5); the default is the paper's settings")
    ap.add_argument("--dtype", default="float32", choices=sorted(DTYPES))
    ap.add_argument("--out", default=DEFAULT_JSON)
    ap.add_argument("--png", default=DEFAULT_PNG)
    ap.add_argument("--resume", action="store_true", help="keep the finished runs of --out (same configuration)")
    ap.add_argument("--write-results", action="store_true", help="write the table into bench/RESULTS.md")
    ap.add_argument("--machine", default="CPU", help="how the machine was (written with the results)")
    ap.add_argument("--jit-cache", default="/tmp/stac_jax_jit_cache", help="persistent compilation cache ('' off)")
    args = ap.parse_args(argv)
    args.stac_option = dict(args.stac_option)
    if args.checkpoint is None:
        from stac_jax.cli import DEMO_CHECKPOINT

        args.checkpoint = DEMO_CHECKPOINT
    if args.revisit_frames < 0:
        raise SystemExit("--revisit-frames must be >= 0")
    for name in ("frames", "scenes", "height", "width", "recon_frame_stride", "recon_pixel_stride"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} must be >= 1")
    if args.height % 14 or args.width % 14:
        raise SystemExit("--height and --width must be multiples of 14 (the patch size)")
    if args.frames < 3:
        raise SystemExit("--frames must be >= 3 (the pose metrics need 3 poses)")
    if args.loops <= 0:
        raise SystemExit("--loops must be > 0")
    return args


if __name__ == "__main__":
    main()
