"""Evaluation: the paper's metrics, dataset readers, synthetic scenes and the table harness.

Follows `eval-protocol.md` (the upstream StreamVGGT / STream3R / STAC evaluation code):
- `recon_metrics`  Acc / Comp / NC with the median shift/scale pre-alignment, the central window,
                   point-to-point ICP and PCA normals (§1.4–1.7; `registration` holds ICP/normals)
- `pose_metrics`   ATE / RPE after Sim(3) Umeyama alignment, numpy or evo (§2.2–2.3)
- `depth_metrics`  Abs Rel, δ<1.25, ... with the per-sequence L1 scale fit (§3.2)
- `datasets`       readers of the 7 on-disk layouts, and the model-input preprocessing (§1.2, §2.1, §4)
- `synthetic`      a ray-cast room written in any of those layouts (§4 recipe)
- `harness`        `stac-jax eval` (streams a dataset, writes metrics.json and table.md)
- `table`          Markdown in the layout of the paper's Tables 1–3
Only `harness` imports the model package (lazily).
"""
from stac_jax.eval.datasets import DatasetName, Task, list_sequences
from stac_jax.eval.depth_metrics import DepthAlign, DepthEvalConfig, DepthMetrics, depth_metrics
from stac_jax.eval.pose_metrics import PoseBackend, PoseMetrics, pose_metrics, umeyama
from stac_jax.eval.recon_metrics import ReconEvalConfig, ReconMetrics, recon_metrics

__all__ = ["DatasetName", "DepthAlign", "DepthEvalConfig", "DepthMetrics", "PoseBackend",
           "PoseMetrics", "ReconEvalConfig", "ReconMetrics", "Task", "depth_metrics",
           "list_sequences", "pose_metrics", "recon_metrics", "umeyama"]
