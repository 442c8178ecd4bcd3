"""Helpers shared by the dataset readers."""
from __future__ import annotations

from pathlib import Path

from stac_jax.eval.datasets.formats import DatasetFormatError, require_dir


def check_stride(stride: int) -> int:
    if not isinstance(stride, int) or isinstance(stride, bool) or stride < 1:
        raise ValueError(f"stride must be a positive int, got {stride!r}")
    return stride


def require_files(paths) -> tuple[Path, ...]:
    """All `paths` as a tuple, raising FileNotFoundError on the first missing one."""
    out = tuple(Path(p) for p in paths)
    for p in out:
        if not p.is_file():
            raise FileNotFoundError(f"missing dataset file: {p}")
    return out


def subdirs(root: Path) -> list[Path]:
    """Sorted sub-directories of `root` (hidden ones skipped)."""
    root = require_dir(root)
    return sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))


def select(available: dict[str, object], names, default_names=None, where: Path | None = None):
    """Pick sequences by name: `names` (explicit), else `default_names`, else all, in that order.

    An explicitly or by-default requested name that is not on disk is an error naming it.
    """
    wanted = names if names is not None else default_names
    if wanted is None:
        if not available:
            raise FileNotFoundError(f"no sequences found under {where}")
        return [available[k] for k in sorted(available)]
    missing = [n for n in wanted if n not in available]
    if missing:
        raise FileNotFoundError(f"sequences {missing} not found under {where} "
                                f"(found: {sorted(available)})")
    return [available[n] for n in wanted]


def same_count(a, b, what_a: Path, what_b: Path) -> None:
    if len(a) != len(b):
        raise DatasetFormatError(f"{what_a} has {len(a)} entries but {what_b} has {len(b)}")
