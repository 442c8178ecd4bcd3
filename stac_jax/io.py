"""Image loading and preprocessing (upstream `load_and_preprocess_images`), PLY and TUM-trajectory writers."""
from __future__ import annotations

import os
from typing import Iterable, Sequence

import numpy as np

TARGET = 518
PATCH = 14
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".webp")


def _pil():
    from PIL import Image

    return Image


def _to_rgb(img):
    Image = _pil()
    if img.mode == "RGBA":
        background = Image.new("RGBA", img.size, (255, 255, 255, 255))
        img = Image.alpha_composite(background, img)
    return img.convert("RGB")


def _target_size(width: int, height: int, mode: str, target: int) -> tuple[int, int]:
    if mode == "pad" and width < height:
        new_h = target
        new_w = round(width * (new_h / height) / PATCH) * PATCH
    else:
        new_w = target
        new_h = round(height * (new_w / width) / PATCH) * PATCH
    return new_w, new_h


def _pad_to(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """Centre-pad a [3, h0, w0] float image with white (1.0) to [3, h, w]."""
    dh, dw = h - img.shape[1], w - img.shape[2]
    if dh <= 0 and dw <= 0:
        return img
    top, left = dh // 2, dw // 2
    return np.pad(img, ((0, 0), (top, dh - top), (left, dw - left)), constant_values=1.0)


def preprocess_pil(img, mode: str = "crop", target: int = TARGET) -> np.ndarray:
    """One PIL image -> [3, H, W] float32 in [0, 1], H and W multiples of 14 (upstream semantics)."""
    if mode not in ("crop", "pad"):
        raise ValueError(f"mode must be 'crop' or 'pad', got {mode!r}")
    Image = _pil()
    img = _to_rgb(img)
    new_w, new_h = _target_size(img.size[0], img.size[1], mode, target)
    img = img.resize((new_w, new_h), Image.Resampling.BICUBIC)
    arr = np.asarray(img, np.float32).transpose(2, 0, 1) / 255.0
    if mode == "crop" and new_h > target:
        start = (new_h - target) // 2
        arr = arr[:, start:start + target]
    if mode == "pad":
        arr = _pad_to(arr, target, target)
    return arr


def read_rgb(path) -> np.ndarray:
    """Read an image file as [H, W, 3] uint8 RGB (alpha composited on white)."""
    Image = _pil()
    try:
        with Image.open(path) as im:
            return np.asarray(_to_rgb(im), np.uint8)
    except OSError as e:
        raise ValueError(f"cannot read image {os.fspath(path)}: {e}") from e


def load_images(paths: Sequence[str | os.PathLike], mode: str = "crop", target: int = TARGET) -> np.ndarray:
    """Load and preprocess image files -> [N, 3, H, W] float32 in [0, 1] (mixed sizes padded white, centred)."""
    Image = _pil()
    if len(paths) == 0:
        raise ValueError("load_images needs at least one path")
    out = []
    for p in paths:
        try:
            with Image.open(p) as im:
                im.load()
                out.append(preprocess_pil(im, mode, target))
        except (OSError, ValueError) as e:
            raise ValueError(f"cannot read image {os.fspath(p)}: {e}") from e
    h = max(a.shape[1] for a in out)
    w = max(a.shape[2] for a in out)
    return np.stack([_pad_to(a, h, w) for a in out])


def preprocess_frame(frame: np.ndarray, mode: str = "crop", target: int = TARGET) -> np.ndarray:
    """An in-memory [H, W, 3] frame -> [H', W', 3] float32 in [0, 1].

    Frames whose sides are multiples of 14 are used as given; others go through the upstream resize/crop.
    """
    frame = np.asarray(frame)
    if frame.dtype == np.uint8:
        as_float = frame.astype(np.float32) / 255.0
    elif np.issubdtype(frame.dtype, np.floating):
        as_float = frame.astype(np.float32)
    else:
        raise TypeError(f"frame dtype {frame.dtype} not supported: use uint8 or float in [0, 1]")
    h, w = frame.shape[:2]
    if h % PATCH == 0 and w % PATCH == 0:
        return as_float
    Image = _pil()
    u8 = frame if frame.dtype == np.uint8 else np.clip(np.round(as_float * 255.0), 0, 255).astype(np.uint8)
    return preprocess_pil(Image.fromarray(u8, "RGB"), mode, target).transpose(1, 2, 0)


def list_images(directory: str | os.PathLike) -> list[str]:
    """Sorted image files (png/jpg/jpeg/bmp/webp) in a directory."""
    directory = os.fspath(directory)
    if not os.path.isdir(directory):
        raise ValueError(f"input not found: {directory}" if not os.path.exists(directory)
                         else f"not a directory: {directory}")
    files = sorted(os.path.join(directory, f) for f in os.listdir(directory) if f.lower().endswith(IMAGE_EXTS))
    if not files:
        raise ValueError(f"no images (png/jpg/jpeg/bmp/webp) in {directory}")
    return files


def write_ply(path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of points [N, 3] float and optional colors [N, 3] in [0, 1] or uint8."""
    points = np.asarray(points, np.float32)
    if points.ndim < 1 or points.shape[-1] != 3:
        raise ValueError(f"points must be [..., 3]; got shape {points.shape}")
    points = points.reshape(-1, 3)
    n = len(points)
    props = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.size != points.size or colors.shape[-1:] != (3,):
            raise ValueError(f"colors must be [..., 3] with one colour per point ({n}); got shape {colors.shape}")
        colors = colors.reshape(-1, 3)
        if colors.dtype != np.uint8:
            colors = np.clip(np.round(colors * 255.0), 0, 255).astype(np.uint8)
        props += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.empty(n, dtype=props)
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    if colors is not None:
        rec["red"], rec["green"], rec["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    ply_type = {"f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {ply_type[t]} {name}" for name, t in props] + ["end_header"]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(rec.tobytes())


def read_ply(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read back a PLY written by `write_ply` -> (points [N, 3], colors [N, 3] uint8 or None)."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    lines = data[:end].decode("ascii").splitlines()
    n = int(next(l for l in lines if l.startswith("element vertex")).split()[-1])
    names = [l.split()[-1] for l in lines if l.startswith("property")]
    types = {"float": "<f4", "uchar": "u1"}
    dt = [(l.split()[-1], types[l.split()[1]]) for l in lines if l.startswith("property")]
    rec = np.frombuffer(data[end:], dtype=dt, count=n)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=-1)
    cols = np.stack([rec["red"], rec["green"], rec["blue"]], axis=-1) if "red" in names else None
    return pts, cols


def rotation_to_quaternion(r: np.ndarray) -> np.ndarray:
    """[3, 3] rotation -> quaternion (qx, qy, qz, qw) with qw >= 0."""
    r = np.asarray(r, np.float64)
    tr = np.trace(r)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif r[1, 1] > r[2, 2]:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def write_tum(path, timestamps: Iterable[float], cam_to_world: np.ndarray) -> None:
    """TUM trajectory: one line `t tx ty tz qx qy qz qw` per camera-to-world pose [N, 4, 4] (or [N, 3, 4])."""
    with open(path, "w") as f:
        for t, m in zip(timestamps, np.asarray(cam_to_world, np.float64)):
            q = rotation_to_quaternion(m[:3, :3])
            x = m[:3, 3]
            f.write(f"{float(t):.6f} {x[0]:.9f} {x[1]:.9f} {x[2]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")
