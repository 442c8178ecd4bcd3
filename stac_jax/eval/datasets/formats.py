"""Readers and writers of the on-disk file formats of the evaluation datasets (eval-protocol §4).

Every reader raises `FileNotFoundError` naming a missing file and `DatasetFormatError` (a
`ValueError`) naming a malformed one. The writers exist for the synthetic scenes and the tests.

Shape letters: `S` frames, `H`, `W` rows/cols.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image

SINTEL_TAG = 202021.25  # float32 tag of Sintel .dpt and .cam files


class DatasetFormatError(ValueError):
    """A dataset file exists but does not hold what its format promises."""


def require_file(path: Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing dataset file: {path}")
    return path


def require_dir(path: Path) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"missing dataset directory: {path}")
    return path


# ---------------------------------------------------------------------------- images

def read_rgb(path: Path) -> np.ndarray:
    """8-bit RGB image [H, W, 3] uint8 (grey or RGBA are converted, as cv2 IMREAD_COLOR would)."""
    path = require_file(path)
    try:
        with Image.open(path) as img:
            return np.asarray(img.convert("RGB"), dtype=np.uint8).copy()
    except OSError as exc:
        raise DatasetFormatError(f"cannot decode image {path}: {exc}") from exc


def write_rgb(path: Path, image: np.ndarray, quality: int = 95, compress_level: int = 6) -> None:
    """Write [H, W, 3] uint8 as PNG, or JPEG when the suffix is .jpg/.jpeg."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"write_rgb expects [H, W, 3] uint8, got {image.shape} {image.dtype}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    jpeg = path.suffix.lower() in (".jpg", ".jpeg")
    kwargs = {"quality": quality} if jpeg else {"compress_level": compress_level}
    Image.fromarray(image).save(path, **kwargs)


def read_png16(path: Path) -> np.ndarray:
    """Single-channel 16-bit PNG → [H, W] uint16 (what cv2.IMREAD_UNCHANGED returns)."""
    path = require_file(path)
    try:
        with Image.open(path) as img:
            if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
                raise DatasetFormatError(
                    f"{path} is not a single-channel 16-bit PNG (PIL mode {img.mode})")
            arr = np.asarray(img)
    except OSError as exc:
        raise DatasetFormatError(f"cannot decode depth PNG {path}: {exc}") from exc
    if arr.dtype != np.uint16:
        if arr.min() < 0 or arr.max() > 65535:
            raise DatasetFormatError(f"{path}: values outside the uint16 range")
        arr = arr.astype(np.uint16)
    return arr.copy()


def write_png16(path: Path, depth: np.ndarray, compress_level: int = 6) -> None:
    """Write [H, W] uint16 as a single-channel 16-bit PNG."""
    depth = np.asarray(depth)
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise ValueError(f"write_png16 expects [H, W] uint16, got {depth.shape} {depth.dtype}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(depth).save(path, compress_level=compress_level)


def metres_to_uint16(depth: np.ndarray, units_per_metre: float) -> np.ndarray:
    """Quantise metres to a uint16 depth PNG payload (0 = invalid, values over 65535 → 0)."""
    depth = np.asarray(depth, dtype=np.float64)
    raw = np.round(np.where(np.isfinite(depth) & (depth > 0), depth, 0.0) * units_per_metre)
    raw[raw > 65535] = 0
    return raw.astype(np.uint16)


# ---------------------------------------------------------------------------- Sintel binaries

def read_sintel_dpt(path: Path) -> np.ndarray:
    """Sintel .dpt: float32 tag, int32 width, int32 height, float32 H×W depth → [H, W] float32."""
    path = require_file(path)
    raw = path.read_bytes()
    if len(raw) < 12:
        raise DatasetFormatError(f"{path}: truncated .dpt header")
    tag = np.frombuffer(raw, dtype="<f4", count=1)[0]
    if tag != np.float32(SINTEL_TAG):
        raise DatasetFormatError(f"{path}: wrong .dpt tag {tag} (expected {SINTEL_TAG})")
    width, height = (int(v) for v in np.frombuffer(raw, dtype="<i4", count=2, offset=4))
    if width <= 0 or height <= 0 or width * height > 100_000_000:
        raise DatasetFormatError(f"{path}: implausible .dpt size {width}x{height}")
    if len(raw) != 12 + 4 * width * height:
        raise DatasetFormatError(
            f"{path}: .dpt holds {len(raw) - 12} data bytes, expected {4 * width * height}")
    return np.frombuffer(raw, dtype="<f4", offset=12).reshape(height, width).copy()


def write_sintel_dpt(path: Path, depth: np.ndarray) -> None:
    depth = np.asarray(depth, dtype="<f4")
    if depth.ndim != 2:
        raise ValueError(f"depth must be [H, W], got {depth.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = np.array([SINTEL_TAG], dtype="<f4").tobytes() + np.array(
        [depth.shape[1], depth.shape[0]], dtype="<i4").tobytes()
    path.write_bytes(header + depth.tobytes())


def read_sintel_cam(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Sintel .cam: float32 tag, 9 float64 K (row-major), 12 float64 [R|t] **w2c** → (K, w2c[3,4])."""
    path = require_file(path)
    raw = path.read_bytes()
    if len(raw) != 4 + 8 * 21:
        raise DatasetFormatError(f"{path}: .cam must be {4 + 8 * 21} bytes, got {len(raw)}")
    tag = np.frombuffer(raw, dtype="<f4", count=1)[0]
    if tag != np.float32(SINTEL_TAG):
        raise DatasetFormatError(f"{path}: wrong .cam tag {tag} (expected {SINTEL_TAG})")
    values = np.frombuffer(raw, dtype="<f8", offset=4)
    return values[:9].reshape(3, 3).copy(), values[9:].reshape(3, 4).copy()


def write_sintel_cam(path: Path, intrinsic: np.ndarray, w2c: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    w2c = np.asarray(w2c, dtype="<f8")[:3, :4]
    payload = np.concatenate([np.asarray(intrinsic, dtype="<f8").ravel(), w2c.ravel()])
    path.write_bytes(np.array([SINTEL_TAG], dtype="<f4").tobytes() + payload.tobytes())


# ---------------------------------------------------------------------------- text poses

def _numeric_lines(path: Path) -> list[tuple[int, list[str]]]:
    out = []
    for lineno, line in enumerate(require_file(path).read_text().splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        out.append((lineno, stripped.split()))
    return out


def _floats(path: Path, lineno: int, tokens: list[str]) -> list[float]:
    try:
        return [float(t) for t in tokens]
    except ValueError as exc:
        raise DatasetFormatError(f"{path}:{lineno}: not a number in {' '.join(tokens)!r}") from exc


def read_matrix_txt(path: Path) -> np.ndarray:
    """A whitespace-separated 4×4 matrix (7-Scenes `frame-*.pose.txt`, c2w) → [4, 4] float64."""
    lines = _numeric_lines(path)
    rows = [_floats(path, n, t) for n, t in lines]
    if len(rows) != 4 or any(len(r) != 4 for r in rows):
        raise DatasetFormatError(f"{path}: expected 4 rows of 4 numbers")
    return np.array(rows, dtype=np.float64)


def write_matrix_txt(path: Path, matrix: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.asarray(matrix, dtype=np.float64).reshape(4, 4), fmt="%.10e")


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM `timestamp tx ty tz qx qy qz qw` lines (# comments allowed) → (stamps [S], rows [S, 7])."""
    lines = _numeric_lines(path)
    data = []
    for lineno, tokens in lines:
        if len(tokens) != 8:
            raise DatasetFormatError(f"{path}:{lineno}: expected 8 columns, got {len(tokens)}")
        data.append(_floats(path, lineno, tokens))
    if not data:
        raise DatasetFormatError(f"{path}: no trajectory rows")
    arr = np.array(data, dtype=np.float64)
    return arr[:, 0], arr[:, 1:]


def write_tum_trajectory(path: Path, stamps: np.ndarray, rows: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    table = np.column_stack([np.asarray(stamps, dtype=np.float64), np.asarray(rows, np.float64)])
    np.savetxt(path, table, fmt="%.9f", header="timestamp tx ty tz qx qy qz qw")


def read_nrgbd_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """NRGBD `poses.txt`: 4 lines of 4 floats per frame, OpenGL c2w → (poses [S, 4, 4], valid [S]).

    A frame whose first line contains "nan" gets the identity and valid=False (the upstream quirk,
    eval-protocol §1.2 step 8). The poses are returned as in the file (still OpenGL).
    """
    lines = [ln for ln in require_file(path).read_text().splitlines() if ln.strip()]
    if len(lines) % 4:
        raise DatasetFormatError(f"{path}: {len(lines)} non-empty lines is not a multiple of 4")
    poses, valid = [], []
    for i in range(0, len(lines), 4):
        if "nan" in lines[i]:
            poses.append(np.eye(4))
            valid.append(False)
            continue
        rows = [_floats(path, i + j + 1, lines[i + j].split()) for j in range(4)]
        if any(len(r) != 4 for r in rows):
            raise DatasetFormatError(f"{path}:{i + 1}: expected 4 numbers per line")
        poses.append(np.array(rows))
        valid.append(True)
    return np.array(poses, dtype=np.float64).reshape(-1, 4, 4), np.array(valid, dtype=bool)


def write_nrgbd_poses(path: Path, poses_gl: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        for pose in np.asarray(poses_gl, dtype=np.float64).reshape(-1, 4, 4):
            for row in pose:
                f.write(" ".join(f"{v:.10e}" for v in row) + "\n")


def read_replica_poses(path: Path) -> np.ndarray:
    """ScanNet `pose_90.txt` ("replica" format): 12 or 16 floats a line, row-major c2w → [S, 4, 4]."""
    poses = []
    for lineno, tokens in _numeric_lines(path):
        if len(tokens) not in (12, 16):
            raise DatasetFormatError(f"{path}:{lineno}: expected 12 or 16 numbers, got {len(tokens)}")
        vals = _floats(path, lineno, tokens)
        pose = np.eye(4)
        pose[:3] = np.array(vals[:12]).reshape(3, 4)
        if not np.all(np.isfinite(pose)):
            raise DatasetFormatError(f"{path}:{lineno}: non-finite pose (lost tracking?)")
        poses.append(pose)
    if not poses:
        raise DatasetFormatError(f"{path}: no poses")
    return np.array(poses)


def write_replica_poses(path: Path, c2w: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.asarray(c2w, dtype=np.float64).reshape(-1, 16), fmt="%.10e")


def sorted_files(directory: Path, suffixes: tuple[str, ...]) -> list[Path]:
    """Files of `directory` whose names end in one of `suffixes`, sorted by name."""
    directory = require_dir(directory)
    names = sorted(n for n in os.listdir(directory) if n.lower().endswith(suffixes))
    return [directory / n for n in names]
