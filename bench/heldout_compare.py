"""Paired comparison of two checkpoints scored side by side by `bench/heldout_quality.py` (the same sequences).

    PYTHONPATH=bench:. python bench/heldout_compare.py HELDOUT.json [--baseline CKPT] [--candidate CKPT] \
        [--max-abs-rel-ratio 1.05] [--max-ate-points 0.5] [--out bench/out/heldout_compare.json]

The candidate against the baseline (default: the file's first and second checkpoints): mean depth AbsRel as a ratio
of means, mean ATE (% of the path) and RPE rotation as differences of means, each with a 90% paired
sequence-bootstrap interval and the number of sequences on which the candidate is better; δ<1.25 and point-head
Acc the same way. The registered held-out rule of docs/TRAINING.md (sessions 19-31) is checked: AbsRel ratio at
most --max-abs-rel-ratio and ATE difference at most --max-ate-points. Refused: a checkpoint the file lacks, and two
checkpoints scored on different sequences.
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np

from quality_vs_memory import bootstrap_ratio_interval, save_json

LOWER_IS_BETTER = {"abs_rel": True, "ate_percent": True, "rpe_rot_deg": True, "delta_125": False, "acc_m": True}
RATIO_METRICS = ("abs_rel", "acc_m")  # compared as a ratio of means; the rest as a difference of means


def bootstrap_difference_interval(candidate, baseline, level: float = 0.90, draws: int = 10000,
                                  seed: int = 0) -> tuple[float, float]:
    """Percentile interval of mean(candidate) − mean(baseline) with the sequences resampled, paired."""
    diff = np.asarray(candidate, np.float64) - np.asarray(baseline, np.float64)
    if diff.ndim != 1 or diff.size == 0:
        raise ValueError(f"paired per-sequence values needed, got shape {diff.shape}")
    pick = np.random.default_rng(seed).integers(0, diff.size, size=(draws, diff.size))
    stat = diff[pick].mean(axis=1)
    tail = (1 - level) / 2
    return float(np.quantile(stat, tail)), float(np.quantile(stat, 1 - tail))


def _rows(data: dict, checkpoint: str) -> list[dict]:
    """The checkpoint's per-sequence rows, each with a finite value of every compared metric (else ValueError)."""
    if checkpoint not in data["results"]:
        raise ValueError(f"checkpoint {checkpoint!r} is not in the file (it has {sorted(data['results'])})")
    rows = data["results"][checkpoint]["sequences"]
    for row in rows:
        for key in LOWER_IS_BETTER:
            value = row.get(key)
            if not isinstance(value, (int, float)) or not np.isfinite(value):
                raise ValueError(f"checkpoint {checkpoint!r}, sequence {row.get('seed')}: {key} is {value!r}, "
                                 f"not a finite number")
    return rows


def compare(data: dict, baseline: str, candidate: str) -> dict:
    """Every metric of `candidate` against `baseline` over the sequences both were scored on."""
    base, cand = _rows(data, baseline), _rows(data, candidate)
    if [r["seed"] for r in base] != [r["seed"] for r in cand]:
        raise ValueError("the two checkpoints were scored on different sequences: no paired comparison")
    out = dict(baseline=baseline, candidate=candidate, sequences=len(base))
    for key, lower in LOWER_IS_BETTER.items():
        b = np.array([r[key] for r in base], np.float64)
        c = np.array([r[key] for r in cand], np.float64)
        better = int(np.sum(c < b) if lower else np.sum(c > b))
        entry = dict(baseline=float(b.mean()), candidate=float(c.mean()), better=better)
        if key in RATIO_METRICS:
            entry.update(ratio=float(c.mean() / b.mean()), ratio_90pct=bootstrap_ratio_interval(c, b))
        else:
            entry.update(difference=float(c.mean() - b.mean()), difference_90pct=bootstrap_difference_interval(c, b))
        out[key] = entry
    return out


def rule(result: dict, max_abs_rel_ratio: float, max_ate_points: float) -> dict:
    """The held-out part of a candidate's registered rule."""
    abs_rel_ok = result["abs_rel"]["ratio"] <= max_abs_rel_ratio
    ate_ok = result["ate_percent"]["difference"] <= max_ate_points
    return dict(max_abs_rel_ratio=max_abs_rel_ratio, max_ate_points=max_ate_points, abs_rel_met=bool(abs_rel_ok),
                ate_met=bool(ate_ok), met=bool(abs_rel_ok and ate_ok))


def lines(result: dict) -> list[str]:
    text = []
    for key in LOWER_IS_BETTER:
        e = result[key]
        if "ratio" in e:
            lo, hi = e["ratio_90pct"]
            change = f"{e['ratio']:.3f}x ({lo:.3f}-{hi:.3f})"
        else:
            lo, hi = e["difference_90pct"]
            change = f"{e['difference']:+.2f} ({lo:+.2f} to {hi:+.2f})"
        text.append(f"{key}: {e['baseline']:.3f} -> {e['candidate']:.3f}, {change}, better on "
                    f"{e['better']} of {result['sequences']}")
    return text


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("heldout", help="a bench/heldout_quality.py result file with both checkpoints")
    ap.add_argument("--baseline", default=None, help="default: the file's first checkpoint")
    ap.add_argument("--candidate", default=None, help="default: the file's second checkpoint")
    ap.add_argument("--max-abs-rel-ratio", type=float, default=1.05)
    ap.add_argument("--max-ate-points", type=float, default=0.5)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "heldout_compare.json"))
    args = ap.parse_args(argv)
    try:
        with open(args.heldout) as f:
            data = json.load(f)
        names = list(data["results"])
    except (OSError, ValueError, KeyError) as err:
        ap.error(f"cannot read {args.heldout} as a heldout_quality result: {err}")
    if args.candidate is None and len(names) < 2:
        ap.error(f"{args.heldout} holds one checkpoint; name --candidate")
    try:
        result = compare(data, args.baseline or names[0], args.candidate or names[1])
    except ValueError as err:
        ap.error(str(err))
    result["rule"] = rule(result, args.max_abs_rel_ratio, args.max_ate_points)
    print("\n".join(lines(result)))
    print(f"held-out rule (AbsRel <= {args.max_abs_rel_ratio}x, ATE <= +{args.max_ate_points} points): "
          f"{'met' if result['rule']['met'] else 'NOT met'}")
    save_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
