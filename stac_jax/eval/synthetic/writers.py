"""Write synthetic sequences in the on-disk layouts the dataset readers expect (eval-protocol §4).

Each writer ray-casts `Scene` along given c2w poses and stores the files with the dataset's
names, dtypes, depth scale, pose convention and intrinsics: 7-Scenes (c2w text, mm, f 525),
NRGBD (OpenGL c2w, mm, f 554.256), TUM (`ts tx ty tz qx qy qz qw`), ScanNet (16-float c2w rows,
JPEG), Sintel (binary w2c `.cam`, `.dpt`), Bonn (/5000 PNG + TUM rows), KITTI (sparse /256 PNG).
Frames are rendered and written one at a time, so long sequences need little memory.

Shape letters: `S` frames, `H`, `W` rows/cols.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from stac_jax.eval.datasets import bonn as bonn_reader
from stac_jax.eval.datasets import kitti as kitti_reader
from stac_jax.eval.datasets import nrgbd as nrgbd_reader
from stac_jax.eval.datasets import seven_scenes as seven_reader
from stac_jax.eval.datasets import formats
from stac_jax.eval.datasets.base import DatasetName
from stac_jax.eval.geometry import GL_TO_CV, c2w_to_tum, invert_se3
from stac_jax.eval.synthetic.paths import loop_path
from stac_jax.eval.synthetic.scene import Scene, SceneConfig

# Intrinsics of datasets that do not store them (used only to render; readers don't read them).
TUM_FR3 = (535.4, 539.2, 320.1, 247.6)  # eval-protocol §4 "TUM-dynamics"
BONN = (542.822841, 542.576870, 315.593520, 237.756098)
KITTI = (721.5377, 721.5377, 609.5593, 172.854)
SCANNET_COLOR = (1169.6, 1167.1, 646.3, 489.9)  # at 1296×968
SINTEL_FOCAL = 688.0

DEFAULT_SIZE = {  # (W, H) of the real data
    DatasetName.SEVEN_SCENES: (640, 480), DatasetName.NRGBD: (640, 480),
    DatasetName.TUM: (640, 480), DatasetName.BONN: (640, 480),
    DatasetName.SCANNET: (1296, 968), DatasetName.SINTEL: (1024, 436),
    DatasetName.KITTI: (1242, 375),
}
FIXED_SIZE = (DatasetName.SEVEN_SCENES, DatasetName.NRGBD)  # their readers hard-code K at 640×480


@dataclasses.dataclass(frozen=True)
class WrittenSequence:
    """What a writer stored: the sequence name as the reader reports it and its ground truth."""

    dataset: DatasetName
    name: str
    c2w: np.ndarray  # [S, 4, 4] OpenCV c2w
    intrinsic: np.ndarray  # [3, 3] at `size`
    size: tuple[int, int]  # (W, H)


def _k(fx, fy, cx, cy, scale_x=1.0, scale_y=1.0) -> np.ndarray:
    return np.array([[fx * scale_x, 0.0, cx * scale_x], [0.0, fy * scale_y, cy * scale_y],
                     [0.0, 0.0, 1.0]])


def default_intrinsic(dataset: DatasetName, size: tuple[int, int]) -> np.ndarray:
    """The dataset's (hard-coded or typical) K, scaled to `size` = (W, H) where allowed."""
    w, h = size
    w0, h0 = DEFAULT_SIZE[dataset]
    if dataset is DatasetName.SEVEN_SCENES:
        return seven_reader.INTRINSIC.copy()
    if dataset is DatasetName.NRGBD:
        return nrgbd_reader.INTRINSIC.copy()
    if dataset is DatasetName.SINTEL:
        return _k(SINTEL_FOCAL * w / w0, SINTEL_FOCAL * w / w0, (w - 1) / 2, (h - 1) / 2)
    table = {DatasetName.TUM: TUM_FR3, DatasetName.BONN: BONN, DatasetName.KITTI: KITTI,
             DatasetName.SCANNET: SCANNET_COLOR}[dataset]
    return _k(*table, scale_x=w / w0, scale_y=h / h0)


def _write_rgb(path, image):
    formats.write_rgb(path, image, compress_level=1)  # fast: synthetic data is regenerated anyway


def _write_png16(path, depth):
    formats.write_png16(path, depth, compress_level=1)


def _dropout(depth: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    if fraction <= 0:
        return depth
    out = depth.copy()
    out[rng.random(depth.shape) < fraction] = 0.0
    return out


def write_sequence(dataset: DatasetName, root: Path, name: str, c2w: np.ndarray, *,
                   scene: Scene | None = None, size: tuple[int, int] | None = None,
                   depth_dropout: float | None = None, seed: int = 0) -> WrittenSequence:
    """Render the poses `c2w` [S, 4, 4] and write them as sequence `name` of `dataset` under `root`.

    `name` is the reader's sequence name: `<scene>/seq-XX` for 7-Scenes, the directory otherwise
    (for Bonn without the `rgbd_bonn_` prefix; for KITTI the full `<drive>_02`).
    """
    if not isinstance(dataset, DatasetName):
        raise TypeError(f"dataset must be a DatasetName, got {dataset!r}")
    scene = Scene() if scene is None else scene
    size = DEFAULT_SIZE[dataset] if size is None else tuple(int(v) for v in size)
    if dataset in FIXED_SIZE and size != DEFAULT_SIZE[dataset]:
        raise ValueError(f"{dataset.value} frames must be 640x480 (its reader hard-codes K)")
    if depth_dropout is None:
        depth_dropout = 0.85 if dataset is DatasetName.KITTI else 0.0
    c2w = np.asarray(c2w, dtype=np.float64)
    k = default_intrinsic(dataset, size)
    rng = np.random.default_rng(seed)
    root = Path(root)
    width, height = size
    num = c2w.shape[0]
    stamps = 1.3e9 + np.arange(num) / 10.0  # TUM-like timestamps
    frames = (scene.render(c2w[i], k, height, width) for i in range(num))

    if dataset is DatasetName.SEVEN_SCENES:
        scene_name, seq = name.split("/")
        seq_dir = root / scene_name / seq
        split = root / scene_name / "TestSplit.txt"
        split.parent.mkdir(parents=True, exist_ok=True)
        lines = split.read_text().split() if split.is_file() else []
        entry = f"sequence{int(seq.split('-')[1])}"
        if entry not in lines:
            split.write_text("\n".join(lines + [entry]) + "\n")
        for i, fr in enumerate(frames):
            stem = seq_dir / f"frame-{i:06d}"
            _write_rgb(f"{stem}.color.png", fr.image)
            depth = _dropout(fr.depth, depth_dropout, rng)
            _write_png16(f"{stem}.depth.proj.png", formats.metres_to_uint16(depth, 1000.0))
            formats.write_matrix_txt(f"{stem}.pose.txt", c2w[i])
    elif dataset is DatasetName.NRGBD:
        base = root / name
        for i, fr in enumerate(frames):
            _write_rgb(base / "images" / f"img{i}.png", fr.image)
            depth = _dropout(fr.depth, depth_dropout, rng)
            _write_png16(base / "depth" / f"depth{i}.png",
                                formats.metres_to_uint16(depth, 1000.0))
        formats.write_nrgbd_poses(base / "poses.txt", c2w @ GL_TO_CV)  # OpenCV → OpenGL
    elif dataset is DatasetName.TUM:
        base = root / name
        for i, fr in enumerate(frames):
            _write_rgb(base / "rgb_90" / f"{stamps[i]:.6f}.png", fr.image)
        formats.write_tum_trajectory(base / "groundtruth_90.txt", stamps, c2w_to_tum(c2w))
    elif dataset is DatasetName.SCANNET:
        base = root / name
        for i, fr in enumerate(frames):
            _write_rgb(base / "color_90" / f"frame_{i:04d}.jpg", fr.image)
        formats.write_replica_poses(base / "pose_90.txt", c2w)
    elif dataset is DatasetName.SINTEL:
        train = root / "training"
        w2c = invert_se3(c2w)
        for i, fr in enumerate(frames):
            stem = f"frame_{i + 1:04d}"
            _write_rgb(train / "final" / name / f"{stem}.png", fr.image)
            formats.write_sintel_cam(train / "camdata_left" / name / f"{stem}.cam", k, w2c[i])
            formats.write_sintel_dpt(train / "depth" / name / f"{stem}.dpt",
                                     _dropout(fr.depth, depth_dropout, rng))
    elif dataset is DatasetName.BONN:
        base = root / "rgbd_bonn_dataset" / f"{bonn_reader.PREFIX}{name}"
        for i, fr in enumerate(frames):
            _write_rgb(base / "rgb_110" / f"{stamps[i]:.6f}.png", fr.image)
            depth = _dropout(fr.depth, depth_dropout, rng)
            _write_png16(base / "depth_110" / f"{stamps[i]:.6f}.png",
                                formats.metres_to_uint16(depth, 5000.0))
        formats.write_tum_trajectory(base / "groundtruth_110.txt", stamps, c2w_to_tum(c2w))
    elif dataset is DatasetName.KITTI:
        base = root / kitti_reader.SUBDIR
        for i, fr in enumerate(frames):
            file = f"{i + 5:010d}.png"  # annotated frames usually start at 0000000005
            _write_rgb(base / "image_gathered" / name / file, fr.image)
            depth = _dropout(fr.depth, depth_dropout, rng)
            _write_png16(base / "groundtruth_depth_gathered" / name / file,
                                formats.metres_to_uint16(depth, 256.0))
    return WrittenSequence(dataset=dataset, name=name, c2w=c2w, intrinsic=k, size=size)


DEFAULT_NAMES = {
    DatasetName.SEVEN_SCENES: ("chess/seq-03",), DatasetName.NRGBD: ("whiteroom",),
    DatasetName.TUM: ("rgbd_dataset_freiburg3_sitting_static",),
    DatasetName.SCANNET: ("scene0707_00",), DatasetName.SINTEL: ("alley_2",),
    DatasetName.BONN: ("balloon2",), DatasetName.KITTI: ("2011_09_26_drive_0002_sync_02",),
}


def write_dataset(dataset: DatasetName, root: Path, *, num_frames: int, names=None,
                  loops: float = 1.0, size: tuple[int, int] | None = None,
                  scene_config: SceneConfig = SceneConfig(), depth_dropout: float | None = None
                  ) -> list[WrittenSequence]:
    """Write one looping sequence per name (each with its own scene seed and path phase)."""
    names = DEFAULT_NAMES[dataset] if names is None else tuple(names)
    out = []
    for j, name in enumerate(names):
        config = dataclasses.replace(scene_config, seed=scene_config.seed + j)
        c2w = loop_path(num_frames, loops, config)
        out.append(write_sequence(dataset, root, name, c2w, scene=Scene(config), size=size,
                                  depth_dropout=depth_dropout, seed=j))
    return out
