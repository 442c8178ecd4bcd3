"""`preview.png`: the point cloud seen from above with the camera trajectory, over a strip of a few frames'
depth maps (each next to its input frame). Drawn with PIL only.

The world frame is the first camera's (OpenCV: x right, y down, z forward), so "from above" is the x-z plane
seen from -y, with z (forward) pointing up the picture.
"""
from __future__ import annotations

import numpy as np

PANEL = 640  # top view side in pixels
BG = (24, 24, 28)

# a perceptual dark-to-bright ramp (approximately matplotlib's "magma"), interpolated
_RAMP = np.array([[0, 0, 4], [28, 16, 68], [79, 18, 123], [129, 37, 129], [181, 54, 122], [229, 80, 100],
                  [251, 135, 97], [254, 194, 135], [252, 253, 191]], np.float64)


def colormap(x: np.ndarray) -> np.ndarray:
    """x in [0, 1] (any shape) -> uint8 RGB [..., 3]."""
    t = np.clip(np.nan_to_num(x), 0.0, 1.0) * (len(_RAMP) - 1)
    i = np.minimum(t.astype(int), len(_RAMP) - 2)
    f = (t - i)[..., None]
    return np.round(_RAMP[i] * (1 - f) + _RAMP[i + 1] * f).astype(np.uint8)


def _top_view(points: np.ndarray, colors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """[PANEL, PANEL, 3] uint8: points (x, z) splatted highest-last, the trajectory drawn on top."""
    from PIL import Image, ImageDraw

    img = np.zeros((PANEL, PANEL, 3), np.uint8)
    img[:] = BG
    cam = centres[:, [0, 2]]
    lo, hi = cam.min(axis=0), cam.max(axis=0)  # every camera is in view, and most of the points
    if len(points):
        lo = np.minimum(lo, np.percentile(points[:, [0, 2]], 1, axis=0))
        hi = np.maximum(hi, np.percentile(points[:, [0, 2]], 99, axis=0))
    span = max(float(np.max(hi - lo)), 1e-9) * 1.1
    mid = (lo + hi) / 2

    def to_px(p):  # [N, 2] (x, z) -> pixel (col, row)
        u = (p[:, 0] - mid[0]) / span * (PANEL - 1) + PANEL / 2
        v = PANEL / 2 - (p[:, 1] - mid[1]) / span * (PANEL - 1)
        return np.stack([u, v], axis=1)

    if len(points):
        order = np.argsort(-points[:, 1])  # larger y (lower) first, so the highest points stay visible
        px = np.round(to_px(points[order][:, [0, 2]])).astype(int)
        inside = np.all((px >= 0) & (px < PANEL - 1), axis=1)
        px, rgb = px[inside], np.clip(np.round(colors[order][inside] * 255), 0, 255).astype(np.uint8)
        for du in (0, 1):  # 2x2 splats
            for dv in (0, 1):
                img[px[:, 1] + dv, px[:, 0] + du] = rgb
    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    traj = [tuple(p) for p in to_px(centres[:, [0, 2]])]
    if len(traj) > 1:
        draw.line(traj, fill=(255, 60, 60), width=3)
    for p, fill in ((traj[0], (60, 220, 90)), (traj[-1], (255, 220, 40))):  # start green, end yellow
        draw.ellipse([p[0] - 6, p[1] - 6, p[0] + 6, p[1] + 6], fill=fill, outline=(0, 0, 0))
    draw.text((8, 6), "top view (x-z): points, camera path (start green, end yellow)", fill=(230, 230, 230))
    return np.asarray(pil)


def _strip(frames: list[tuple[np.ndarray, np.ndarray]], width: int) -> np.ndarray:
    """Input frame over its depth (near bright) for each of the few frames, scaled to fill `width`."""
    from PIL import Image

    h, w = frames[0][1].shape
    cell = width // len(frames)
    gap = 4
    scale = (cell - gap) / w
    ch = max(1, int(round(h * scale)))
    out = np.zeros((2 * ch, width, 3), np.uint8)
    out[:] = BG
    for j, (image, depth) in enumerate(frames):
        d = depth[np.isfinite(depth)]
        lo, hi = (np.percentile(d, 2), np.percentile(d, 98)) if d.size else (0.0, 1.0)
        vis = colormap(1.0 - (depth - lo) / max(hi - lo, 1e-9))
        for row, arr in enumerate((image, vis)):
            tile = np.asarray(Image.fromarray(arr).resize((cell - gap, ch - gap), Image.Resampling.BILINEAR))
            out[row * ch:(row + 1) * ch - gap, j * cell:(j + 1) * cell - gap] = tile
    return out


def write_preview(path, points: np.ndarray, colors: np.ndarray, centres: np.ndarray,
                  frames: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """points [M, 3], colors [M, 3] in [0, 1], centres [N, 3] camera positions, frames: a few
    (image [H, W, 3] uint8, depth [H, W]) pairs."""
    from PIL import Image

    top = _top_view(np.asarray(points, np.float64), np.asarray(colors, np.float64), np.asarray(centres))
    picture = np.concatenate([top, _strip(frames, PANEL)]) if frames else top
    Image.fromarray(picture).save(path)
