"""Training runs side by side from their logs (issue 8: which model size learns best in the budget).

    PYTHONPATH=. python bench/train_log_summary.py small=runs/pilots/small-112 tiny=runs/pilots/tiny-112 \
        [--last 100] [--out bench/results/train_size_pilots.json]

For each run (`LABEL=RUN_DIR`, a `stac_jax.train` directory with its `log.json`): the steps done, the seconds of
steps (the first step, which includes the compile, apart), the median step time, and the medians of the loss
terms over the last `--last` steps. Every step of a run draws new sequences, so a step's loss, taken before its
update, is an error on unseen data. Runs stopped at the same `--time-limit` compare at equal wall time.
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np

TERMS = ("objective", "depth_reg", "point_reg", "camera_T", "camera_R", "camera_FL")


def summarise_log(entries: list[dict], last: int) -> dict:
    """Steps, step time and the last `last` steps' median loss terms of one run's log entries."""
    if not entries:
        raise ValueError("the log has no steps")
    if last < 1:
        raise ValueError(f"--last must be >= 1, got {last}")
    times = np.array([e["time_s"] for e in entries])
    tail = entries[-last:]
    return dict(steps=int(entries[-1]["step"]), first_step_s=float(times[0]), step_seconds=float(times[1:].sum()),
                median_step_s=float(np.median(times[1:])) if len(times) > 1 else float("nan"),
                last_steps=len(tail), skipped=int(sum(e.get("skipped", 0.0) for e in entries)),
                **{term: float(np.median([e[term] for e in tail])) for term in TERMS if term in tail[0]})


def read_run(path: str) -> dict:
    log_path = os.path.join(path, "log.json")
    if not os.path.isfile(log_path):
        raise FileNotFoundError(f"{path}: no log.json (not a stac_jax.train run directory)")
    with open(log_path) as f:
        log = json.load(f)
    return log


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", metavar="LABEL=RUN_DIR")
    ap.add_argument("--last", type=int, default=100)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "train_log_summary.json"))
    args = ap.parse_args(argv)
    out = {}
    for spec in args.runs:
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            ap.error(f"expected LABEL=RUN_DIR, got {spec!r}")
        log = read_run(path)
        cfg = log["config"]
        out[label] = dict(run=path, size=cfg["size"], config=cfg,
                          **summarise_log(log["entries"], args.last))
    cols = ("steps", "median_step_s", "step_seconds") + TERMS
    print("| run | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for label, row in out.items():
        print(f"| {label} | " + " | ".join(f"{row[c]:.3f}" if isinstance(row.get(c), float) else str(row.get(c, "–"))
                                          for c in cols) + " |")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out + ".tmp", "w") as f:
        json.dump(out, f, indent=1)
    os.replace(args.out + ".tmp", args.out)
    print(f"wrote {args.out}")
    return out


if __name__ == "__main__":
    main()
