"""Run several cache policies on the same data and print one side-by-side table (paper Tables 1–3).

    python bench/paper_table.py --checkpoint CK --data 7scenes=data/7scenes --data nrgbd=data/neural_rgbd \\
        --caches full window:8 window:22 stac [--stride 5] [--out bench/out/paper_table]
    python bench/paper_table.py --checkpoint CK --data sintel:depth=data/sintel --data bonn=data/bonn ...
    python bench/paper_table.py --checkpoint CK --synthetic 300 --caches full window:8 stac

`--data NAME[:TASK]=DIR` may repeat; `--synthetic N` writes an N-frame looping 7-Scenes-layout
sequence under the output folder instead (no real data needed). The model is loaded once; each
(dataset, policy) run writes `<out>/<dataset>[_<task>]/<policy>/{metrics.json,table.md}` and
`<out>/paper_table.{json,md}` collects the summaries.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stac_jax.eval.datasets import DatasetName, Task  # noqa: E402
from stac_jax.eval.harness import CacheSpec, EvalConfig, run_eval  # noqa: E402
from stac_jax.eval.table import markdown_tables  # noqa: E402


def parse_data(text: str) -> tuple[DatasetName, Task | None, Path]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--data wants NAME[:TASK]=DIR, got {text!r}")
    name, root = text.split("=", 1)
    task = None
    if ":" in name:
        name, task_name = name.split(":", 1)
        task = Task(task_name)
    try:
        return DatasetName(name), task, Path(root)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--data", action="append", type=parse_data, default=[])
    ap.add_argument("--synthetic", type=int, default=None, metavar="N",
                    help="evaluate on an N-frame synthetic 7-Scenes-layout sequence")
    ap.add_argument("--caches", nargs="+", type=CacheSpec.parse,
                    default=[CacheSpec.parse(c) for c in ("full", "window:8", "stac")])
    ap.add_argument("--stride", type=int, default=None)
    ap.add_argument("--size", type=int, default=518)
    ap.add_argument("--window", type=int, default=224)
    ap.add_argument("--chunk-size", type=int, default=None, help="frames per step (default: 4 for stac, else 1)")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--sequences", nargs="+", default=None)
    ap.add_argument("--out", type=Path, default=Path("bench/out/paper_table"))
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)

    data = list(args.data)
    if args.synthetic is not None:
        from stac_jax.eval.synthetic import write_dataset

        root = args.out / "synthetic_7scenes"
        if not root.exists():
            write_dataset(DatasetName.SEVEN_SCENES, root, num_frames=args.synthetic,
                          names=("chess/seq-01",), loops=max(1.0, args.synthetic / 150))
        data.append((DatasetName.SEVEN_SCENES, None, root))
    if not data:
        ap.error("give at least one --data NAME=DIR or --synthetic N")

    import stac_jax

    model = stac_jax.load(args.checkpoint)
    summaries = []
    for dataset, task, root in data:
        for cache in args.caches:
            config = EvalConfig(
                dataset=dataset, root=root, cache=cache, task=task, stride=args.stride,
                size=args.size, window=args.window, chunk_size=args.chunk_size, dtype=args.dtype,
                sequences=None if args.sequences is None else tuple(args.sequences),
                max_frames=args.max_frames, progress=not args.no_progress)
            tag = dataset.value if task is None else f"{dataset.value}_{task.value}"
            out = args.out / tag / str(cache).replace(":", "_")
            report = run_eval(config, model, out)
            summaries.append(report.summary)
            print(f"{tag} {cache}: {report.summary.metrics} -> {out}", file=sys.stderr)
    text = markdown_tables(summaries)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "paper_table.md").write_text(text)
    (args.out / "paper_table.json").write_text(json.dumps([s.to_json() for s in summaries], indent=2))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
