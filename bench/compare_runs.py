"""Paired comparison of policies across `bench/quality_vs_memory.py` result files (the same scenes, any runs).

    PYTHONPATH=bench:. python bench/compare_runs.py BASE.json:window8 OTHER.json:stac [MORE.json:stac ...] \
        [--label W8 --label STAC ...] [--out bench/out/compare_runs.json]

Each argument names one policy of one result file (`FILE:POLICY`, the policy's name in the file's `runs`), or of
several files pooled into one set of scenes (`A.json+B.json:POLICY`, when no file has that whole name: their scene
seeds must not overlap and their streams must be the same; so two 12-loop sets judge a model on 24 loops). The
first is the baseline: every other is reported as the ratio of its mean over the baseline's mean for point Acc,
Comp and depth AbsRel, with the per-scene ratios, the scenes on which it is better (lower), and a 90% paired
scene-bootstrap interval for the Acc ratio (`quality_vs_memory.bootstrap_ratio_interval`). Refused: a file
without that policy, and runs whose scene seeds or streams (frames, loops, size, texture, scoring strides) differ
from the baseline's: a paired comparison needs the same streams.
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np

from quality_vs_memory import bootstrap_ratio_interval, save_json

METRICS = ("acc", "comp", "abs_rel")
STREAM_KEYS = ("frames", "loops", "height", "width", "texture", "recon_frame_stride", "recon_pixel_stride")


def parse_spec(text: str) -> tuple[str, str]:
    path, sep, policy = text.rpartition(":")
    if not sep or not path or not policy:
        raise argparse.ArgumentTypeError(f"expected FILE.json:POLICY, got {text!r}")
    return path, policy


def load_run(path: str, policy: str) -> dict:
    """{"config": the file's stream config, "scenes": {seed: result}} of one policy in one result file, or in
    the files of `path` joined by "+" (when no file has that name), pooled (refused: overlapping scene seeds,
    different streams)."""
    if "+" in path and not os.path.exists(path):
        return _pooled([load_run(part, policy) for part in path.split("+")], path)
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not a readable quality_vs_memory result ({err})") from None
    runs = data.get("runs")
    if not isinstance(runs, dict) or policy not in runs or not runs[policy]:
        have = sorted(runs) if isinstance(runs, dict) else []
        raise ValueError(f"{path} has no runs of policy {policy!r} (it has {have})")
    config = data.get("config", {})
    return dict(config={k: config.get(k) for k in STREAM_KEYS}, scenes=runs[policy])


def _pooled(parts: list[dict], path: str) -> dict:
    scenes: dict = {}
    for part in parts:
        if part["config"] != parts[0]["config"]:
            raise ValueError(f"{path}: different streams pooled: {part['config']} against {parts[0]['config']}")
        shared = sorted(set(scenes) & set(part["scenes"]))
        if shared:
            raise ValueError(f"{path}: scene seeds {shared} are in more than one pooled file")
        scenes.update(part["scenes"])
    return dict(config=parts[0]["config"], scenes=scenes)


def _values(scenes: dict, seeds: list, metric: str) -> list[float]:
    """`metric` of each scene in `seeds` order; refused if a scene lacks it or it is not finite."""
    values = []
    for seed in seeds:
        value = scenes[seed].get(metric)
        if value is None or not np.isfinite(float(value)):
            raise ValueError(f"scene {seed} has no finite {metric} (got {value!r})")
        values.append(float(value))
    return values


def compare(base: dict, others: list[dict]) -> list[dict]:
    """Each of `others` against `base` on their shared scenes (which must be all of them)."""
    rows = []
    for other in others:
        if other["config"] != base["config"]:
            raise ValueError(f"different streams: {other['config']} against the baseline's {base['config']}")
        if set(other["scenes"]) != set(base["scenes"]):
            raise ValueError(f"different scenes: {sorted(other['scenes'])} against the baseline's "
                             f"{sorted(base['scenes'])}")
        seeds = sorted(base["scenes"])
        row = dict(scenes=seeds)
        for metric in METRICS:
            numer, denom = _values(other["scenes"], seeds, metric), _values(base["scenes"], seeds, metric)
            if min(denom) <= 0:
                raise ValueError(f"the baseline's {metric} is {min(denom)} on a scene: no ratio to it")
            row[metric] = float(np.mean(numer))
            row[f"{metric}_ratio"] = float(np.mean(numer) / np.mean(denom))
            row[f"{metric}_per_scene_ratio"] = [a / b for a, b in zip(numer, denom)]
            row[f"{metric}_better_scenes"] = int(sum(a < b for a, b in zip(numer, denom)))
        row["acc_ratio_90pct"] = list(bootstrap_ratio_interval(
            _values(other["scenes"], seeds, "acc"), _values(base["scenes"], seeds, "acc")))
        rows.append(row)
    return rows


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=parse_spec, metavar="FILE:POLICY", help="the first is the baseline")
    ap.add_argument("--label", action="append", default=None, help="a name per FILE:POLICY, in order")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "compare_runs.json"))
    args = ap.parse_args(argv)
    if len(args.runs) < 2:
        ap.error("give a baseline and at least one run to compare with it")
    labels = args.label or [f"{os.path.basename(p)}:{pol}" for p, pol in args.runs]
    if len(labels) != len(args.runs):
        ap.error(f"{len(labels)} --label for {len(args.runs)} runs")
    try:
        loaded = [load_run(path, policy) for path, policy in args.runs]
        rows = compare(loaded[0], loaded[1:])
    except ValueError as err:
        ap.error(str(err))
    base_acc = float(np.mean([r["acc"] for r in loaded[0]["scenes"].values()]))
    print(f"baseline {labels[0]}: Acc {base_acc:.3f} m over {len(loaded[0]['scenes'])} scenes")
    for label, row in zip(labels[1:], rows):
        lo, hi = row["acc_ratio_90pct"]
        print(f"{label}: Acc {row['acc']:.3f} m, ratio {row['acc_ratio']:.3f} (90% {lo:.3f}-{hi:.3f}, better on "
              f"{row['acc_better_scenes']} of {len(row['scenes'])}); Comp ratio {row['comp_ratio']:.3f}; "
              f"AbsRel ratio {row['abs_rel_ratio']:.3f}")
    result = dict(baseline=dict(label=labels[0], file=args.runs[0][0], policy=args.runs[0][1], acc=base_acc),
                  compared=[dict(label=lab, file=path, policy=pol, **row)
                            for lab, (path, pol), row in zip(labels[1:], args.runs[1:], rows)])
    save_json(args.out, result)
    print(f"wrote {args.out}")
    return result["compared"]


if __name__ == "__main__":
    main()
