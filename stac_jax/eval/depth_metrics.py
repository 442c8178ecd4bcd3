"""Video-depth metrics: Abs Rel, δ<1.25 (and the rest of `depth_evaluation`) — eval-protocol §3.2.

One alignment per sequence: every masked pixel of every frame is stacked and one factor is fitted.
The dataset value is the valid-pixel-weighted mean over sequences (§3.2, `np.average(weights=...)`).

Shape letters: `S` frames, `H`, `W` GT rows/cols.
"""
from __future__ import annotations

import dataclasses
import enum

import numpy as np


class DepthAlign(enum.Enum):
    """How predicted depth is fitted to GT (eval-protocol §3.2)."""

    SCALE = "scale"  # L1 scale by 10 IRLS steps: what every upstream run.sh uses (`--align scale`)
    MEDIAN = "median"  # median(g)/median(p): the default branch (monodepth, per frame)
    METRIC = "metric"  # no alignment


@dataclasses.dataclass(frozen=True)
class DepthEvalConfig:
    """Masks and clips of one dataset (eval-protocol §3.1 table): `0 < gt < max_depth`, then clip."""

    max_depth: float | None = 70.0  # None: mask is gt > 0 only (KITTI)
    post_clip_max: float | None = None  # Sintel: 70
    align: DepthAlign = DepthAlign.SCALE


SINTEL = DepthEvalConfig(max_depth=70.0, post_clip_max=70.0)
BONN = DepthEvalConfig(max_depth=70.0, post_clip_max=None)
KITTI = DepthEvalConfig(max_depth=None, post_clip_max=None)


@dataclasses.dataclass(frozen=True)
class DepthMetrics:
    abs_rel: float
    sq_rel: float
    rmse: float
    log_rmse: float
    delta_1: float  # δ < 1 (always ~0; the upstream code reports it)
    delta_125: float  # δ < 1.25
    delta_125_2: float
    delta_125_3: float
    valid_pixels: int
    scale: float  # the fitted factor (1 for METRIC)

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


def fit_scale_l1(pred: np.ndarray, gt: np.ndarray, iterations: int = 10) -> float:
    """min_s Σ|s·p − g| by IRLS from s = mean(g)/mean(p) (§3.2 `align_with_scale`), clipped ≥ 1e-3."""
    s = np.nanmean(gt) / np.nanmean(pred)
    for _ in range(iterations):
        w = 1.0 / (np.abs(s * pred - gt) + 1e-8)
        s = np.sum(w * pred * gt) / np.sum(w * pred**2)
    return float(max(s, 1e-3))


def _lower_median(x: np.ndarray) -> float:
    k = (x.size - 1) // 2
    return float(np.partition(x, k)[k])  # torch.median: lower middle value


def depth_metrics(pred: np.ndarray, gt: np.ndarray, config: DepthEvalConfig = SINTEL) -> DepthMetrics:
    """Metrics of one sequence; `pred` and `gt` are [S, H, W] (or [H, W]) of the same shape, metres.

    `pred` must already be at GT resolution (the harness resizes with cv2-style INTER_CUBIC, §3.1).
    """
    if not isinstance(config, DepthEvalConfig):
        raise TypeError(f"config must be a DepthEvalConfig, got {type(config).__name__}")
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must have the same shape")
    mask = gt > 0
    if config.max_depth is not None:
        mask &= gt < config.max_depth
    p, g = pred[mask], gt[mask]
    n = int(mask.sum())
    if n == 0:
        return DepthMetrics(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 1.0)
    if config.align is DepthAlign.SCALE:
        s = fit_scale_l1(p, g)
    elif config.align is DepthAlign.MEDIAN:
        s = _lower_median(g) / _lower_median(p)
    else:
        s = 1.0
    p = s * p
    if config.post_clip_max is not None:
        p = np.minimum(p, config.post_clip_max)
    diff = p - g
    abs_rel = float(np.mean(np.abs(diff) / g))
    sq_rel = float(np.mean(diff**2 / g))
    rmse = float(np.sqrt(np.mean(diff**2)))
    p = np.maximum(p, 1e-5)
    log_rmse = float(np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2)))
    ratio = np.maximum(p / g, g / p)
    return DepthMetrics(
        abs_rel=abs_rel, sq_rel=sq_rel, rmse=rmse, log_rmse=log_rmse,
        delta_1=float(np.mean(ratio < 1.0)), delta_125=float(np.mean(ratio < 1.25)),
        delta_125_2=float(np.mean(ratio < 1.25**2)), delta_125_3=float(np.mean(ratio < 1.25**3)),
        valid_pixels=n, scale=float(s))


def aggregate_depth(per_sequence: list[DepthMetrics]) -> dict[str, float]:
    """Dataset value: average over sequences weighted by valid pixels (eval-protocol §3.2)."""
    if not per_sequence:
        raise ValueError("aggregate_depth needs at least one sequence")
    weights = np.array([m.valid_pixels for m in per_sequence], dtype=np.float64)
    if weights.sum() == 0:
        raise ValueError("no sequence has valid GT pixels")
    out = {}
    for field in dataclasses.fields(DepthMetrics):
        if field.name in ("valid_pixels", "scale"):
            continue
        values = np.array([getattr(m, field.name) for m in per_sequence])
        out[field.name] = float(np.average(values, weights=weights))
    out["valid_pixels"] = int(weights.sum())
    return out
