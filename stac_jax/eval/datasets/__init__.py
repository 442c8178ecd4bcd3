"""Readers of the evaluation datasets in their upstream on-disk layouts (eval-protocol §4).

`list_sequences(DatasetName.X, root, task=..., stride=..., names=...)` returns `Sequence`s whose
frames read lazily from disk. `root` is the dataset folder as in the HF evalsets
(`data/7scenes`, `data/neural_rgbd`, `data/tum`, `data/scannetv2`, `data/sintel`, `data/bonn`,
`data/kitti`).
"""
from __future__ import annotations

from pathlib import Path

from stac_jax.eval.datasets import bonn, kitti, nrgbd, scannet, seven_scenes, sintel, tum
from stac_jax.eval.datasets.base import (DatasetName, DepthEncoding, Frame, Sequence, Task,
                                         decode_depth)
from stac_jax.eval.datasets.formats import DatasetFormatError

# Tasks each dataset serves in the paper's tables, the first being the default.
TASKS: dict[DatasetName, tuple[Task, ...]] = {
    DatasetName.SEVEN_SCENES: (Task.RECON,),
    DatasetName.NRGBD: (Task.RECON,),
    DatasetName.TUM: (Task.POSE,),
    DatasetName.SCANNET: (Task.POSE,),
    DatasetName.SINTEL: (Task.POSE, Task.DEPTH),
    DatasetName.BONN: (Task.DEPTH,),
    DatasetName.KITTI: (Task.DEPTH,),
}

DEFAULT_STRIDE: dict[DatasetName, int] = {
    DatasetName.SEVEN_SCENES: seven_scenes.DEFAULT_STRIDE,
    DatasetName.NRGBD: nrgbd.DEFAULT_STRIDE,
    DatasetName.TUM: 1, DatasetName.SCANNET: 1, DatasetName.SINTEL: 1,
    DatasetName.BONN: 1, DatasetName.KITTI: 1,
}


def default_task(dataset: DatasetName) -> Task:
    return TASKS[dataset][0]


def list_sequences(dataset: DatasetName, root: Path, *, task: Task | None = None,
                   stride: int | None = None, names=None) -> list[Sequence]:
    """Sequences of `dataset` under `root` for `task` (default: the dataset's first task)."""
    if not isinstance(dataset, DatasetName):
        raise TypeError(f"dataset must be a DatasetName, got {dataset!r}")
    task = default_task(dataset) if task is None else task
    if task not in TASKS[dataset]:
        raise ValueError(f"{dataset.value} serves {[t.value for t in TASKS[dataset]]}, "
                         f"not {task.value}")
    stride = DEFAULT_STRIDE[dataset] if stride is None else stride
    readers = {
        DatasetName.SEVEN_SCENES: seven_scenes.list_sequences,
        DatasetName.NRGBD: nrgbd.list_sequences,
        DatasetName.TUM: tum.list_sequences,
        DatasetName.SCANNET: scannet.list_sequences,
        DatasetName.BONN: bonn.list_sequences,
        DatasetName.KITTI: kitti.list_sequences,
    }
    if dataset is DatasetName.SINTEL:
        return sintel.list_sequences(root, task=task, stride=stride, names=names)
    return readers[dataset](root, stride=stride, names=names)


__all__ = ["DatasetName", "DepthEncoding", "Frame", "Sequence", "Task", "TASKS", "DEFAULT_STRIDE",
           "DatasetFormatError", "decode_depth", "default_task", "list_sequences"]
