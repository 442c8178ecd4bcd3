"""Markdown tables in the layout of the paper's Tables 1–3 (STAC.tex `tab:3drecon`, `tab:cam`,
`tab:video-depth`): one row per method (cache policy), one column group per dataset.

- Table 1 (recon): Acc / Comp / NC, each mean and median (metres), per dataset.
- Table 2 (pose): ATE / RPE trans / RPE rot per dataset.
- Table 3 (video depth): Abs Rel and δ<1.25 (in %, as the paper prints it) per dataset.
Every table ends with `Mem (GB)` — the KV cache's peak total bytes, with the runtime part in
parentheses when it differs (STAC), GB = 2^30 bytes (values under 5 MiB print in MB) — and
end-to-end `FPS`; when a row spans several datasets these are the mean over its datasets.
"""
from __future__ import annotations

import dataclasses

from stac_jax.eval.datasets.base import DatasetName, Task

GB = float(1 << 30)

DATASET_LABEL = {
    DatasetName.SEVEN_SCENES: "7-Scenes", DatasetName.NRGBD: "NRGBD", DatasetName.TUM: "TUM",
    DatasetName.SCANNET: "ScanNet", DatasetName.SINTEL: "Sintel", DatasetName.BONN: "Bonn",
    DatasetName.KITTI: "KITTI",
}
# Paper column order of the dataset groups.
DATASET_ORDER = {
    Task.RECON: (DatasetName.NRGBD, DatasetName.SEVEN_SCENES),
    Task.POSE: (DatasetName.SINTEL, DatasetName.TUM, DatasetName.SCANNET),
    Task.DEPTH: (DatasetName.SINTEL, DatasetName.BONN, DatasetName.KITTI),
}
# (metric key, header, scale for printing, decimals)
COLUMNS = {
    Task.RECON: (("acc", "Acc↓ mean", 1, 3), ("acc_med", "Acc↓ med", 1, 3),
                 ("comp", "Comp↓ mean", 1, 3), ("comp_med", "Comp↓ med", 1, 3),
                 ("nc", "NC↑ mean", 1, 3), ("nc_med", "NC↑ med", 1, 3)),
    Task.POSE: (("ate", "ATE↓", 1, 3), ("rpe_trans", "RPE trans↓", 1, 3),
                ("rpe_rot", "RPE rot↓", 1, 3)),
    Task.DEPTH: (("abs_rel", "Abs Rel↓", 1, 3), ("delta_125", "δ<1.25↑", 100, 1)),
}
TITLES = {
    Task.RECON: "Table 1: point-cloud reconstruction",
    Task.POSE: "Table 2: camera pose",
    Task.DEPTH: "Table 3: video depth (per-sequence scale)",
}


@dataclasses.dataclass(frozen=True)
class RunSummary:
    """One (method, dataset) run: mean metrics plus memory and speed."""

    label: str
    dataset: DatasetName
    task: Task
    metrics: dict[str, float]
    kv_bytes_total: float
    kv_bytes_runtime: float
    fps: float
    num_sequences: int
    stride: int | None = None

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        out["dataset"], out["task"] = self.dataset.value, self.task.value
        return out

    @classmethod
    def from_json(cls, data: dict) -> "RunSummary":
        data = dict(data)
        data["dataset"], data["task"] = DatasetName(data["dataset"]), Task(data["task"])
        return cls(**data)


def _gb(value: float) -> str:
    if value >= 0.005 * GB or value == 0:
        return f"{value / GB:.2f}"
    return f"{value / (1 << 20):.2f} MB"  # tiny models: GB would print 0.00


def format_memory(total_bytes: float, runtime_bytes: float) -> str:
    """`total (runtime)` in GB, or just `total` when the two agree to the printed precision."""
    total, runtime = _gb(total_bytes), _gb(runtime_bytes)
    return total if total == runtime else f"{total} ({runtime})"


def _group_header(dataset: DatasetName, stride: int | None, task: Task) -> str:
    label = DATASET_LABEL[dataset]
    if task is Task.RECON and stride is not None:
        label += f" (stride {stride})"
    return label


def markdown_table(runs: list[RunSummary], task: Task | None = None) -> str:
    """A Markdown table of `runs` (all of one task) in the paper's layout."""
    if not runs:
        raise ValueError("markdown_table needs at least one run")
    task = runs[0].task if task is None else task
    if any(r.task is not task for r in runs):
        raise ValueError("all runs of one table must share a task")
    present = {r.dataset for r in runs}
    datasets = [d for d in DATASET_ORDER[task] if d in present]
    datasets += sorted(present - set(datasets), key=lambda d: d.value)
    labels = list(dict.fromkeys(r.label for r in runs))
    by_key = {}
    for r in runs:
        if (r.label, r.dataset) in by_key:
            raise ValueError(f"two runs for method {r.label!r} on {r.dataset.value}")
        by_key[(r.label, r.dataset)] = r
    header = ["Method"]
    for d in datasets:
        stride = next((r.stride for r in runs if r.dataset is d), None)
        group = _group_header(d, stride, task)
        header += [f"{group} {title}" for _, title, _, _ in COLUMNS[task]]
    header += ["Mem (GB)↓", "FPS↑"]
    lines = [f"**{TITLES[task]}**", "", "| " + " | ".join(header) + " |",
             "|" + "|".join(["---"] + [":---:"] * (len(header) - 1)) + "|"]
    for label in labels:
        row = [label]
        mem_t, mem_r, fps = [], [], []
        for d in datasets:
            run = by_key.get((label, d))
            for key, _, scale, decimals in COLUMNS[task]:
                if run is None or key not in run.metrics:
                    row.append("–")
                else:
                    row.append(f"{run.metrics[key] * scale:.{decimals}f}")
            if run is not None:
                mem_t.append(run.kv_bytes_total)
                mem_r.append(run.kv_bytes_runtime)
                fps.append(run.fps)
        row.append(format_memory(sum(mem_t) / len(mem_t), sum(mem_r) / len(mem_r)))
        row.append(f"{sum(fps) / len(fps):.2f}")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def markdown_tables(runs: list[RunSummary]) -> str:
    """One table per task present in `runs`, in paper order (recon, pose, depth)."""
    parts = []
    for task in (Task.RECON, Task.POSE, Task.DEPTH):
        mine = [r for r in runs if r.task is task]
        if mine:
            parts.append(markdown_table(mine, task))
    return "\n".join(parts)


def per_sequence_table(task: Task, rows: list[tuple[str, dict[str, float]]]) -> str:
    """A Markdown table of per-sequence metrics (the upstream per-sequence log, as a table)."""
    cols = COLUMNS[task]
    lines = ["| Sequence | " + " | ".join(t for _, t, _, _ in cols) + " |",
             "|---|" + "|".join([":---:"] * len(cols)) + "|"]
    for name, metrics in rows:
        vals = [f"{metrics[k] * s:.{d}f}" for k, _, s, d in cols]
        lines.append(f"| {name} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"
