"""`stac-jax eval`: stream a dataset through the model under one cache policy and score it.

For each sequence: read and preprocess its frames (eval-protocol §1.2 for recon, §2.1 for pose and
video depth), stream them through `stac_jax.stream`, and compute the task's metrics (§1.4–1.7,
§2.2–2.3, §3.2). Writes `<out>/metrics.json` (config, per-sequence and dataset values, memory and
FPS) and `<out>/table.md` (the paper's table layout, plus a per-sequence table).

Timing: frames are read from disk and resized before the clock starts; FPS counts the streaming
loop from the model-input arrays to the outputs on the host (end to end), leaving out the first
`warmup` frames (rounded up to whole chunks), whose step includes the jit compilation — the
warm-up of eval-protocol §6, done with wall time. `fps_with_compile` counts every frame.
Memory: the KV cache's bytes as `stac_jax` reports them per frame (`kv_bytes`, and for STAC
`kv_bytes_runtime` / `kv_bytes_total`), peak over frames, then mean over sequences.

Shape letters: `S` frames, `H`, `W` rows/cols.
"""
from __future__ import annotations

import argparse
import dataclasses
import enum
import json
import re
import time
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from stac_jax.config import StacOptions
from stac_jax.eval import datasets as ds
from stac_jax.eval.datasets.base import DatasetName, Sequence, Task
from stac_jax.eval.datasets.preprocess import (crop_resize_recon, recon_resolution,
                                               resize_for_eval, to_model_input)
from stac_jax.eval.depth_metrics import (BONN, KITTI, SINTEL, DepthMetrics, aggregate_depth,
                                         depth_metrics)
from stac_jax.eval.geometry import as_homogeneous, unproject_depth
from stac_jax.eval.pose_metrics import PoseBackend, pose_metrics
from stac_jax.eval.recon_metrics import (ReconEvalConfig, ReconMetrics, aggregate_recon,
                                         recon_metrics)
from stac_jax.eval.resize import resize_cubic
from stac_jax.eval.table import RunSummary, markdown_table, per_sequence_table

RUN_KEYS = ("sequence", "frames", "fps", "fps_with_compile", "seconds", "step_ms",
            "kv_bytes_total", "kv_bytes_runtime")  # per-sequence entries that are not metrics
DEPTH_CONFIGS = {DatasetName.SINTEL: SINTEL, DatasetName.BONN: BONN, DatasetName.KITTI: KITTI}


class CacheKind(enum.Enum):
    FULL = "full"
    WINDOW = "window"
    STAC = "stac"


class PointSource(enum.Enum):
    """Which predicted points the recon metrics use (eval-protocol §1.3)."""

    DEPTH = "depth"  # unproject predicted depth with the predicted camera (STream3R, STAC)
    HEAD = "head"  # the point head's world points (StreamVGGT's default)


@dataclasses.dataclass(frozen=True)
class CacheSpec:
    """A cache policy as written on the command line: `full`, `window:N`, `stac` or `stac:NAME=VALUE,...` (any
    `StacOptions` fields, checked when parsed)."""

    kind: CacheKind
    window: int | None = None
    stac_options: tuple[tuple[str, object], ...] = ()  # (field, value) pairs, in the order written

    @classmethod
    def parse(cls, text: str) -> "CacheSpec":
        text = text.strip()
        if text.startswith("stac:"):
            from stac_jax.config import CacheConfig, parse_stac_option

            options = tuple(parse_stac_option(item) for item in text[5:].split(",") if item)
            CacheConfig.stac(**dict(options))  # refuses bad values (gamma > 1, an unknown enum, ...) now
            return cls(CacheKind.STAC, stac_options=options)
        m = re.fullmatch(r"(full|stac)|window:(\d+)", text)
        if m is None:
            raise ValueError(f"cache must be full, window:N, stac or stac:NAME=VALUE,..., got {text!r}")
        if m.group(1):
            return cls(CacheKind(m.group(1)))
        size = int(m.group(2))
        if size < 1:
            raise ValueError(f"window size must be >= 1, got {size}")
        return cls(CacheKind.WINDOW, size)

    @property
    def label(self) -> str:
        if self.kind is CacheKind.STAC and self.stac_options:
            return "STAC(" + ",".join(f"{name}={value}" for name, value in self.stac_options) + ")"
        return {CacheKind.FULL: "full", CacheKind.WINDOW: f"W{self.window}",
                CacheKind.STAC: "STAC"}[self.kind]

    def to_cache_config(self, max_frames: int):
        """The `stac_jax.CacheConfig` of this policy (imports the model package lazily)."""
        import stac_jax

        if self.kind is CacheKind.FULL:
            return stac_jax.CacheConfig.full(max_frames=max_frames)
        if self.kind is CacheKind.WINDOW:
            return stac_jax.CacheConfig.window(size=self.window)
        return stac_jax.CacheConfig.stac(**dict(self.stac_options))

    def __str__(self) -> str:
        if self.kind is CacheKind.STAC and self.stac_options:
            return "stac:" + ",".join(f"{name}={value}" for name, value in self.stac_options)
        return f"window:{self.window}" if self.kind is CacheKind.WINDOW else self.kind.value


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    dataset: DatasetName
    root: Path
    cache: CacheSpec
    task: Task | None = None  # None: the dataset's first task
    stride: int | None = None  # None: the dataset default (recon 5, else 1)
    size: int = 518  # recon width (518 → 518×392) / long side for pose and depth (§2.1)
    window: int = 224  # recon central window (§1.5)
    points: PointSource = PointSource.DEPTH
    chunk_size: int | None = None  # None: the cache policy's default (STAC 4, else 1)
    dtype: str = "float32"
    sequences: tuple[str, ...] | None = None
    max_frames: int | None = None  # keep only the first N (key)frames of each sequence
    warmup: int = 1  # leading frames (whole chunks) left out of the FPS clock
    label: str | None = None
    pose_backend: PoseBackend = PoseBackend.NUMPY
    progress: bool = True

    def __post_init__(self):
        if not isinstance(self.dataset, DatasetName):
            raise TypeError(f"dataset must be a DatasetName, got {self.dataset!r}")
        if not isinstance(self.cache, CacheSpec):
            raise TypeError(f"cache must be a CacheSpec, got {self.cache!r}")
        if self.size % 14 or self.size <= 0:
            raise ValueError(f"size must be a positive multiple of 14, got {self.size}")
        if self.chunk_size is not None and self.chunk_size < 1:
            raise ValueError("chunk_size must be >= 1")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError("max_frames must be >= 1")
        if self.warmup < 0:
            raise ValueError("warmup must be >= 0")

    @property
    def resolved_task(self) -> Task:
        return ds.default_task(self.dataset) if self.task is None else self.task

    @property
    def resolved_stride(self) -> int:
        return ds.DEFAULT_STRIDE[self.dataset] if self.stride is None else self.stride


MODEL_LABELS = {"stream3r": "STream3R", "streamvggt": "StreamVGGT"}


def method_label(model, cache: CacheSpec) -> str:
    """The paper's row name: `STream3R`, `STream3R-W8`, `STream3R-STAC` (by the model's kind)."""
    kind = getattr(getattr(model, "kind", None), "value", None)
    prefix = MODEL_LABELS.get(kind)
    if prefix is None:
        return cache.label
    return prefix if cache.kind is CacheKind.FULL else f"{prefix}-{cache.label}"


# ------------------------------------------------------------------------------ preparation

@dataclasses.dataclass(frozen=True)
class ReconGT:
    points: np.ndarray  # [S, H, W, 3] float32 world points (dataset frame) of the preprocessed views
    valid: np.ndarray  # [S, H, W] bool
    c2w: np.ndarray  # [S, 4, 4]
    depth: np.ndarray  # [S, H, W] metres (for the oracle and diagnostics)
    intrinsic: np.ndarray  # [S, 3, 3]


@dataclasses.dataclass(frozen=True)
class PoseGT:
    c2w: np.ndarray  # [S, 4, 4]


@dataclasses.dataclass(frozen=True)
class DepthGT:
    depth: np.ndarray  # [S, H0, W0] metres at the original GT resolution


@dataclasses.dataclass(frozen=True)
class PreparedSequence:
    name: str
    frames: np.ndarray  # [S, h, w, 3] uint8 model inputs
    gt: ReconGT | PoseGT | DepthGT


def prepare_sequence(seq: Sequence, task: Task, size: int = 518,
                     max_frames: int | None = None) -> PreparedSequence:
    """Read a sequence and build the model inputs and the GT its task needs."""
    count = len(seq) if max_frames is None else min(len(seq), max_frames)
    frames = []
    if task is Task.RECON:
        res = recon_resolution(size)
        pts, valid, depths, ks = [], [], [], []
        for i in range(count):
            fr = seq.frame(i)
            if fr.depth is None or fr.intrinsic is None or fr.c2w is None:
                raise ValueError(f"{seq.name}: recon needs depth, intrinsics and poses")
            image, depth, k = crop_resize_recon(fr.image, fr.depth, fr.intrinsic, res)
            p = unproject_depth(depth, k, fr.c2w)
            frames.append(image)
            pts.append(p.astype(np.float32))
            valid.append((depth > 0) & np.all(np.isfinite(p), axis=-1))
            depths.append(depth)
            ks.append(k)
        gt = ReconGT(np.stack(pts), np.stack(valid), np.asarray(seq.c2w[:count]),
                     np.stack(depths), np.stack(ks))
    elif task is Task.POSE:
        if seq.c2w is None:
            raise ValueError(f"{seq.name}: the pose task needs GT poses")
        frames = [resize_for_eval(seq.frame(i).image, size) for i in range(count)]
        gt = PoseGT(np.asarray(seq.c2w[:count]))
    else:
        gts = []
        for i in range(count):
            fr = seq.frame(i)
            if fr.depth is None:
                raise ValueError(f"{seq.name}: the depth task needs GT depth")
            frames.append(resize_for_eval(fr.image, size))
            gts.append(fr.depth)
        gt = DepthGT(np.stack(gts))
    return PreparedSequence(seq.name, np.stack(frames), gt)


# ------------------------------------------------------------------------------ streaming

@dataclasses.dataclass(frozen=True)
class StreamOutputs:
    """What the metrics need from the per-frame results."""

    depth: np.ndarray  # [S, h, w]
    world_points: np.ndarray | None  # [S, h, w, 3]
    extrinsic: np.ndarray  # [S, 3, 4] w2c
    intrinsic: np.ndarray  # [S, 3, 3]
    kv_bytes_total: float  # peak over frames
    kv_bytes_runtime: float
    seconds: float  # streaming wall time, all frames
    timed_frames: int  # frames after the warm-up
    timed_seconds: float  # wall time of those frames
    step_ms: float  # mean of the per-frame `step_ms` stats (nan if absent)

    @property
    def fps(self) -> float:
        """End-to-end frames per second after the warm-up (all frames if nothing is left)."""
        if self.timed_frames > 0 and self.timed_seconds > 0:
            return self.timed_frames / self.timed_seconds
        return self.fps_with_compile

    @property
    def fps_with_compile(self) -> float:
        return len(self.depth) / self.seconds if self.seconds > 0 else float("inf")


def _frame_stream(frames: np.ndarray) -> Iterable[np.ndarray]:
    for f in frames:
        yield to_model_input(f)


def _kv(stats: dict) -> tuple[float, float]:
    total = stats.get("kv_bytes_total", stats.get("kv_bytes"))
    runtime = stats.get("kv_bytes_runtime", stats.get("kv_bytes"))
    if total is None or runtime is None:
        raise KeyError("frame stats carry no 'kv_bytes' (or 'kv_bytes_total'/'kv_bytes_runtime')")
    return float(total), float(runtime)


def stream_sequence(frames: np.ndarray, model, cache_config, stream_fn: Callable, *,
                    chunk_size: int = 1, dtype: str = "float32", keep_points: bool = False,
                    warmup: int = 1, progress=None) -> StreamOutputs:
    """Run `stream_fn(frames, model, cache=..., chunk_size=..., dtype=...)` and collect outputs."""
    depth, points, extr, intr = [], [], [], []
    kv_total = kv_runtime = 0.0
    step_ms = []
    skip = -(-warmup // chunk_size) * chunk_size  # whole chunks
    start = time.perf_counter()
    warm_end = start if skip == 0 else None
    for r in stream_fn(_frame_stream(frames), model, cache=cache_config, chunk_size=chunk_size,
                       dtype=dtype):
        depth.append(np.asarray(r.depth, dtype=np.float32).reshape(frames.shape[1:3]))
        if keep_points:
            points.append(np.asarray(r.world_points, dtype=np.float32))
        extr.append(np.asarray(r.extrinsic, dtype=np.float64).reshape(3, 4))
        intr.append(np.asarray(r.intrinsic, dtype=np.float64).reshape(3, 3))
        total, runtime = _kv(r.stats)
        kv_total, kv_runtime = max(kv_total, total), max(kv_runtime, runtime)
        if "step_ms" in r.stats:
            step_ms.append(float(r.stats["step_ms"]))
        if progress is not None:
            progress.update(1)
        if len(depth) == skip:
            warm_end = time.perf_counter()
    end = time.perf_counter()
    seconds = end - start
    timed = len(depth) - skip if warm_end is not None else 0
    if len(depth) != len(frames):
        raise RuntimeError(f"the stream yielded {len(depth)} results for {len(frames)} frames")
    return StreamOutputs(np.stack(depth), np.stack(points) if keep_points else None,
                         np.stack(extr), np.stack(intr), kv_total, kv_runtime, seconds, timed,
                         end - warm_end if warm_end is not None else 0.0,
                         float(np.mean(step_ms)) if step_ms else float("nan"))


# ------------------------------------------------------------------------------ scoring

def predicted_points(out: StreamOutputs, source: PointSource) -> np.ndarray:
    """[S, h, w, 3] predicted points in the first camera's frame (eval-protocol §1.3)."""
    if source is PointSource.HEAD:
        if out.world_points is None:
            raise ValueError("point-head outputs were not kept")
        return out.world_points.astype(np.float32)
    c2w = np.linalg.inv(as_homogeneous(out.extrinsic))  # the upstream `inv` of [w2c; 0 0 0 1]
    return np.stack([unproject_depth(d, k, p).astype(np.float32)
                     for d, k, p in zip(out.depth, out.intrinsic, c2w)])


def score_sequence(task: Task, dataset: DatasetName, gt, out: StreamOutputs,
                   config: EvalConfig) -> dict[str, float]:
    """The task's metrics of one sequence as a flat dict."""
    if task is Task.RECON:
        rc = ReconEvalConfig(window=config.window)
        return recon_metrics(gt.points, gt.valid, gt.c2w[0], predicted_points(out, config.points),
                             rc).as_dict()
    if task is Task.POSE:
        pred_c2w = np.linalg.inv(as_homogeneous(out.extrinsic))  # §2.2 step 2
        return pose_metrics(gt.c2w, pred_c2w, backend=config.pose_backend).as_dict()
    h, w = gt.depth.shape[1:]
    pred = np.stack([resize_cubic(d, (w, h)) for d in out.depth])  # cv2 INTER_CUBIC (§3.1)
    return depth_metrics(pred, gt.depth, DEPTH_CONFIGS[dataset]).as_dict()


def aggregate(task: Task, per_seq: list[dict]) -> dict[str, float]:
    """Dataset values: recon/pose unweighted means (§1.7, §2.3), depth pixel-weighted (§3.2)."""
    if task is Task.DEPTH:
        fields = DepthMetrics.__dataclass_fields__
        return aggregate_depth([DepthMetrics(**{k: m[k] for k in fields}) for m in per_seq])
    if task is Task.RECON:
        fields = ReconMetrics.__dataclass_fields__
        return aggregate_recon([ReconMetrics(**{k: m[k] for k in fields}) for m in per_seq])
    keys = per_seq[0].keys()
    return {k: float(np.mean([m[k] for m in per_seq])) for k in keys}


# ------------------------------------------------------------------------------ the run

@dataclasses.dataclass(frozen=True)
class EvalReport:
    summary: RunSummary
    per_sequence: list[dict]
    config: dict
    peak_device_bytes: int | None


def _device_peak_bytes() -> int | None:
    try:
        import jax

        stats = jax.devices()[0].memory_stats()
    except Exception:  # no jax / no memory stats on this backend (CPU)
        return None
    if not stats:
        return None
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else int(peak)


def _progress(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", leave=False)


def run_eval(config: EvalConfig, model, out_dir: Path | None = None,
             stream_fn: Callable | None = None,
             cache_factory: Callable[[CacheSpec, int], object] | None = None) -> EvalReport:
    """Evaluate `model` on `config.dataset` with `config.cache`; write results under `out_dir`.

    `stream_fn` defaults to `stac_jax.stream` and `cache_factory(spec, max_frames)` to
    `CacheSpec.to_cache_config`; tests swap both for stand-ins.
    """
    if stream_fn is None:
        import stac_jax

        stream_fn = stac_jax.stream
    if cache_factory is None:
        cache_factory = CacheSpec.to_cache_config
    task = config.resolved_task
    seqs = ds.list_sequences(config.dataset, config.root, task=task, stride=config.resolved_stride,
                             names=config.sequences)
    lengths = [len(s) if config.max_frames is None else min(len(s), config.max_frames)
               for s in seqs]
    cache_config = cache_factory(config.cache, max(lengths))
    chunk_size = config.chunk_size
    if chunk_size is None:  # the policy's default: STAC's chunk (4, the paper's), 1 for full and window
        chunk_size = StacOptions().chunk_size if config.cache.kind is CacheKind.STAC else 1
    per_seq, kv_total, kv_runtime, fps = [], [], [], []
    keep_points = task is Task.RECON and config.points is PointSource.HEAD
    for seq in seqs:
        prepared = prepare_sequence(seq, task, config.size, config.max_frames)
        bar = _progress(len(prepared.frames), f"{config.dataset.value}/{seq.name}",
                        config.progress)
        try:
            out = stream_sequence(prepared.frames, model, cache_config, stream_fn,
                                  chunk_size=chunk_size, dtype=config.dtype,
                                  keep_points=keep_points, warmup=config.warmup, progress=bar)
        finally:
            if bar is not None:
                bar.close()
        metrics = score_sequence(task, config.dataset, prepared.gt, out, config)
        seq_fps = out.fps
        metrics.update(sequence=seq.name, frames=len(prepared.frames), fps=seq_fps,
                       fps_with_compile=out.fps_with_compile, seconds=out.seconds,
                       step_ms=out.step_ms, kv_bytes_total=out.kv_bytes_total,
                       kv_bytes_runtime=out.kv_bytes_runtime)
        per_seq.append(metrics)
        kv_total.append(out.kv_bytes_total)
        kv_runtime.append(out.kv_bytes_runtime)
        fps.append(seq_fps)
        if out_dir is not None and task is Task.POSE:
            _write_trajectory(Path(out_dir) / "trajectories" / f"{_safe(seq.name)}.txt",
                              np.linalg.inv(as_homogeneous(out.extrinsic)))
    metric_keys = [k for k in per_seq[0] if k not in RUN_KEYS]
    mean = aggregate(task, [{k: m[k] for k in metric_keys} for m in per_seq])
    summary = RunSummary(
        label=config.label or method_label(model, config.cache), dataset=config.dataset, task=task, metrics=mean,
        kv_bytes_total=float(np.mean(kv_total)), kv_bytes_runtime=float(np.mean(kv_runtime)),
        fps=float(np.mean(fps)), num_sequences=len(per_seq),
        stride=config.resolved_stride if task is Task.RECON else None)
    report = EvalReport(summary, per_seq, _config_json(config), _device_peak_bytes())
    if out_dir is not None:
        write_report(report, Path(out_dir))
    return report


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _write_trajectory(path: Path, c2w: np.ndarray) -> None:
    from stac_jax.eval.datasets.formats import write_tum_trajectory
    from stac_jax.eval.geometry import c2w_to_tum

    write_tum_trajectory(path, np.arange(len(c2w), dtype=np.float64), c2w_to_tum(c2w))


def _config_json(config: EvalConfig) -> dict:
    out = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if isinstance(v, enum.Enum):
            v = v.value
        elif isinstance(v, (Path, CacheSpec)):
            v = str(v)
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    out["task"] = config.resolved_task.value
    out["stride"] = config.resolved_stride
    return out


def write_report(report: EvalReport, out_dir: Path) -> None:
    """`metrics.json` and `table.md` under `out_dir`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    payload = {"config": report.config, "summary": report.summary.to_json(),
               "per_sequence": report.per_sequence,
               "peak_device_bytes": report.peak_device_bytes}
    (out_dir / "metrics.json").write_text(json.dumps(payload, indent=2, default=float))
    task = report.summary.task
    rows = [(m["sequence"], m) for m in report.per_sequence]
    text = markdown_table([report.summary]) + "\n**Per sequence**\n\n" + per_sequence_table(task,
                                                                                            rows)
    (out_dir / "table.md").write_text(text)


# ------------------------------------------------------------------------------ CLI

def add_eval_subparser(subparsers) -> argparse.ArgumentParser:
    """Register `eval` on an argparse subparsers object (for `stac-jax eval ...`)."""
    p = subparsers.add_parser(
        "eval", help="evaluate a checkpoint on a benchmark dataset (paper Tables 1-3)",
        description="Stream a dataset through the model under one cache policy and write "
                    "per-sequence and mean metrics (metrics.json, table.md).")
    add_eval_arguments(p)
    return p


def add_eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True, choices=[d.value for d in DatasetName])
    p.add_argument("--root", required=True, type=Path,
                   help="dataset folder, e.g. data/7scenes (layouts: eval-protocol §4)")
    p.add_argument("--checkpoint", required=True, type=Path, help="orbax dir from `python -m convert`")
    p.add_argument("--cache", required=True, type=CacheSpec.parse,
                   help="full | window:N | stac | stac:NAME=VALUE,... (StacOptions fields)")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--task", choices=[t.value for t in Task], default=None,
                   help="default: recon for 7scenes/nrgbd, pose for tum/scannet/sintel, depth for bonn/kitti")
    p.add_argument("--stride", type=int, default=None,
                   help="keyframe stride (default: 5 for 7scenes/nrgbd as in the paper, else 1)")
    p.add_argument("--size", type=int, default=518,
                   help="recon width (518 → 518x392) / long side for pose and depth (multiple of 14)")
    p.add_argument("--window", type=int, default=224, help="recon central window (224)")
    p.add_argument("--points", choices=[s.value for s in PointSource], default="depth",
                   help="recon points: depth (unprojected, STream3R/STAC) or head (StreamVGGT)")
    p.add_argument("--chunk-size", type=int, default=None, help="frames per step (default: 4 for stac, else 1)")
    p.add_argument("--dtype", default="float32")
    p.add_argument("--sequences", nargs="+", default=None, help="evaluate only these sequences")
    p.add_argument("--max-frames", type=int, default=None, help="first N keyframes per sequence")
    p.add_argument("--warmup", type=int, default=1,
                   help="leading frames (whole chunks) left out of the FPS clock (they compile)")
    p.add_argument("--label", default=None,
                   help="method name in the table (default: e.g. STream3R-W8, from the checkpoint)")
    p.add_argument("--pose-backend", choices=[b.value for b in PoseBackend], default="numpy")
    p.add_argument("--no-progress", action="store_true")


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    return EvalConfig(
        dataset=DatasetName(args.dataset), root=args.root, cache=args.cache,
        task=None if args.task is None else Task(args.task), stride=args.stride, size=args.size,
        window=args.window, points=PointSource(args.points), chunk_size=args.chunk_size,
        dtype=args.dtype, sequences=None if args.sequences is None else tuple(args.sequences),
        max_frames=args.max_frames, warmup=args.warmup, label=args.label,
        pose_backend=PoseBackend(args.pose_backend), progress=not args.no_progress)


def run_eval_cli(args: argparse.Namespace) -> int:
    """Entry point of `stac-jax eval`; prints the table and returns the exit status."""
    import stac_jax

    config = config_from_args(args)
    model = stac_jax.load(args.checkpoint)
    report = run_eval(config, model, args.out)
    print(markdown_table([report.summary]))
    print(f"wrote {args.out / 'metrics.json'} and {args.out / 'table.md'}")
    return 0


def main(argv=None) -> int:
    """`python -m stac_jax.eval.harness ...` (the same arguments as `stac-jax eval`)."""
    parser = argparse.ArgumentParser(prog="stac-jax eval")
    add_eval_arguments(parser)
    return run_eval_cli(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
