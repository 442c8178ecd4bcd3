"""`stac-jax view OUT`: serve a reconstruction in the browser with viser (points, cameras, a frame slider).

The server binds to 127.0.0.1 only. The scene is in the first camera's frame (OpenCV: y down), so the viewer's
up direction is -y. The slider picks a frame: its camera is highlighted and its own confident points (from the
source the run exported, `stats.json`'s `points_from`) are shown over the accumulated cloud; cameras after it are
hidden.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np

from stac_jax.export.colmap import finite_intrinsics
from stac_jax.export.frames import read_cameras, read_frame
from stac_jax.export.point_source import PointSource, frame_points
from stac_jax.io import read_ply, rotation_to_quaternion
from stac_jax.model.geometry import camera_to_world

HOST = "127.0.0.1"
FRAME_POINTS = 20_000  # points of the selected frame sent to the browser


def _count_frames(out: str) -> int:
    frames = os.path.join(out, "frames")
    if not os.path.isdir(frames):
        raise ValueError(f"{out} is not a reconstruction folder (no frames/); write one with stac-jax reconstruct")
    return len([f for f in os.listdir(frames) if f.endswith(".npz")])


def load_scene(out, max_points: int) -> dict:
    """The arrays the viewer shows: points [M, 3] + colours uint8, c2w [N, 4, 4], intrinsics [N, 3, 3], (H, W)."""
    out = os.fspath(out)
    if not os.path.isfile(os.path.join(out, "points.ply")):
        raise ValueError(f"{out} is not a reconstruction folder (no points.ply); write one with stac-jax reconstruct")
    n = _count_frames(out)
    pts, cols = read_ply(os.path.join(out, "points.ply"))
    if len(pts) > max_points:
        keep = np.random.default_rng(0).choice(len(pts), max_points, replace=False)
        pts, cols = pts[keep], cols[keep]
    ext, intr = read_cameras(os.path.join(out, "frames"), n)
    hw = read_frame(os.path.join(out, "frames"), 0)["depth"].shape
    return {"points": pts, "colors": cols, "c2w": camera_to_world(ext.astype(np.float64)),
            "intrinsics": finite_intrinsics(intr, hw)[0], "hw": hw, "frames": n, "dir": out,
            "points_from": _point_source(out)}


def _point_source(out: str) -> PointSource:
    """What the run exported (`stats.json`'s `points_from`; folders written before it existed used the head)."""
    try:
        with open(os.path.join(out, "stats.json")) as f:
            name = json.load(f).get("points_from", PointSource.HEAD.value)
    except (OSError, ValueError) as e:
        raise ValueError(f"{out}: cannot read stats.json ({e}); write the folder with stac-jax reconstruct") from e
    try:
        return PointSource(name)
    except ValueError:
        raise ValueError(f"{out}/stats.json: unknown points_from {name!r}") from None


def _frame_points(scene: dict, i: int) -> tuple[np.ndarray, np.ndarray]:
    f = read_frame(os.path.join(scene["dir"], "frames"), i)
    pts, conf, _ = frame_points(scene["points_from"], f, scene["hw"])
    pts, conf, img = pts.reshape(-1, 3), conf.reshape(-1), f["image"].reshape(-1, 3)
    ok = np.all(np.isfinite(pts), axis=1) & (conf >= np.median(conf))
    idx = np.flatnonzero(ok)[:: max(1, int(ok.sum()) // FRAME_POINTS)]
    return pts[idx], img[idx]


def build(server, scene: dict) -> None:
    """Add the cloud, the cameras and the slider to a running `viser.ViserServer`."""
    pts, c2w, (h, w) = scene["points"], scene["c2w"], scene["hw"]
    extent = float(np.max(np.ptp(pts, axis=0))) if len(pts) > 1 else 1.0
    lo, hi = c2w[:, :3, 3].min(axis=0), c2w[:, :3, 3].max(axis=0)  # every camera, and most points
    if len(pts):
        lo, hi = np.minimum(lo, np.percentile(pts, 2, axis=0)), np.maximum(hi, np.percentile(pts, 98, axis=0))
    size = max(float(np.linalg.norm(hi - lo)), 1e-3)  # of the points and cameras together
    server.scene.set_up_direction("-y")
    server.scene.add_point_cloud("/points", pts, scene["colors"], point_size=extent / 150,
                                 point_shading="flat")
    frusta = []
    for i, (m, k) in enumerate(zip(c2w, scene["intrinsics"])):
        q = rotation_to_quaternion(m[:3, :3])  # (x, y, z, w)
        frusta.append(server.scene.add_camera_frustum(
            f"/cameras/{i:06d}", fov=2 * math.atan(h / 2 / k[1, 1]), aspect=w / h, scale=0.04 * size,
            color=(200, 40, 40), wxyz=(q[3], q[0], q[1], q[2]), position=tuple(m[:3, 3])))
    last = scene["frames"] - 1
    slider = server.gui.add_slider("frame", min=0, max=max(last, 1), step=1, initial_value=last,
                                   disabled=last == 0)

    def show(i: int) -> None:
        i = min(int(i), last)
        for j, f in enumerate(frusta):
            f.visible = j <= i
            f.color = (255, 200, 0) if j == i else (200, 40, 40)
        fp, fc = _frame_points(scene, i)
        server.scene.add_point_cloud("/frame_points", fp, fc, point_size=extent / 100, point_shading="flat")

    slider.on_update(lambda _: show(slider.value))
    show(last)
    centre = (lo + hi) / 2  # points and cameras in view: from behind and above the first camera
    server.initial_camera.look_at = tuple(centre)
    server.initial_camera.position = tuple(centre + np.array([0.0, -0.35, -0.75]) * size)
    server.initial_camera.up = (0.0, -1.0, 0.0)


def serve(out, port: int = 8080, max_points: int = 500_000, *, block: bool = True):
    """Serve `out` on http://127.0.0.1:port; blocks until interrupted unless `block=False` (then returns the
    server; call `.stop()`)."""
    import viser

    scene = load_scene(out, max_points)
    server = viser.ViserServer(host=HOST, port=port, verbose=False)
    try:
        build(server, scene)
    except BaseException:
        server.stop()
        raise
    if not block:
        return server
    print(f"serving {os.fspath(out)} on http://{HOST}:{server.get_port()} (Ctrl-C stops)", flush=True)
    try:
        server.sleep_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return None
