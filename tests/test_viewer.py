"""`stac-jax view` end to end: the viser server in a subprocess, headless Chromium takes a screenshot, and the
screenshot must show the points (their colours) and the cameras. The server is always stopped."""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import types

import numpy as np
import pytest

from stac_jax.export.frames import write_frame
from stac_jax.io import write_ply

POINT_RGB = (255, 0, 255)  # the accumulated cloud: magenta
FRAME_RGB = (0, 160, 255)  # the selected frame's own points: blue
H, W = 42, 56


def _chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        if os.environ.get("STAC_JAX_REQUIRE_BROWSER"):
            pytest.fail("chromium is not installed (apt-get install -y chromium); .ci/run installs it")
        pytest.skip("chromium is not installed (apt-get install -y chromium)")
    return exe


def _scene(out, points_from="depth"):
    """A small reconstruction folder: a magenta cube of points, 3 cameras looking at it."""
    rng = np.random.default_rng(0)
    os.makedirs(out / "frames")
    (out / "stats.json").write_text(json.dumps({"points_from": points_from}))
    write_ply(out / "points.ply", rng.uniform(-1, 1, (4000, 3)) + [0, 0, 4], np.tile(POINT_RGB, (4000, 1)).astype(np.uint8))
    k = np.array([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]])
    for i in range(3):
        ext = np.concatenate([np.eye(3), [[-0.5 * i], [0.0], [0.0]]], axis=1)
        pts = rng.uniform(-1, 1, (H, W, 3)) * [1, 1, 0.1] + [0, 0, 3]
        write_frame(out / "frames", types.SimpleNamespace(
            index=i, depth=np.full((H, W), 3.0), depth_conf=np.ones((H, W)), world_points=pts,
            world_points_conf=np.ones((H, W)), intrinsic=k, extrinsic=ext,
            image=np.broadcast_to(np.array(FRAME_RGB) / 255.0, (H, W, 3))))


def test_selected_frame_points_come_from_the_exported_source(tmp_path):
    from stac_jax.export.frames import read_frame
    from stac_jax.model.geometry import unproject_depth
    from stac_jax.viewer import _frame_points, load_scene

    for source in ("depth", "head"):
        _scene(tmp_path / source, source)
        scene = load_scene(tmp_path / source, 10_000)
        f = read_frame(tmp_path / source / "frames", 2)
        expect = unproject_depth(f["depth"], f["extrinsic"], f["intrinsic"]) if source == "depth" else f["world_points"]
        pts, cols = _frame_points(scene, 2)
        assert len(pts) >= (H * W) // 2 and cols.shape == pts.shape
        assert all(np.isclose(expect.reshape(-1, 3), p, atol=1e-5).all(axis=1).any() for p in pts[:: len(pts) // 20])
    (tmp_path / "head" / "stats.json").write_text(json.dumps({"points_from": "pointmap"}))
    with pytest.raises(ValueError, match="unknown points_from 'pointmap'"):
        load_scene(tmp_path / "head", 10_000)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_port(port: int, proc, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the viewer exited early:\n{proc.stdout.read()}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.2)
    raise AssertionError(f"the viewer did not listen on 127.0.0.1:{port} within {timeout} s")


def _near(img: np.ndarray, rgb, tol: int = 50) -> int:
    return int(np.sum(np.all(np.abs(img.astype(int) - rgb) <= tol, axis=-1)))


MIN_PIXELS = (500, 2000, 1000)  # points, the frame's points, frusta (of 800x600; a page without a scene: ~600 blue, ~150 red/yellow GUI pixels)


def _counts(img: np.ndarray) -> tuple[int, int, int]:
    img = img[160:]  # below the browser's notifications and the GUI panel's header
    return _near(img, POINT_RGB), _near(img, FRAME_RGB), _near(img, (200, 40, 40)) + _near(img, (255, 200, 0))


def test_view_serves_points_and_cameras_to_a_headless_browser(tmp_path):
    from PIL import Image

    chromium = _chromium()
    out = tmp_path / "scene"
    _scene(out)
    port = _free_port()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the checkout, wherever pytest runs
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-m", "stac_jax.cli", "view", str(out), "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        _wait_for_port(port, proc, timeout=30)
        # a loaded machine may need longer for the scene to arrive: a longer virtual-time budget, then more real
        # time for the server (a full suite beside another job once needed more than three tries)
        for attempt, budget in enumerate((10_000, 20_000, 40_000, 40_000, 40_000)):
            if attempt >= 3:
                time.sleep(10)
            shot = tmp_path / f"shot_{attempt}_{budget}.png"
            subprocess.run([chromium, "--headless", "--no-sandbox", "--use-angle=swiftshader",
                            "--enable-unsafe-swiftshader", "--window-size=800,600",
                            f"--virtual-time-budget={budget}", f"--screenshot={shot}", f"http://127.0.0.1:{port}/"],
                           check=True, timeout=90, capture_output=True, cwd=tmp_path)
            counts = _counts(np.asarray(Image.open(shot).convert("RGB")))
            if all(n > need for n, need in zip(counts, MIN_PIXELS)):
                break
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    log = proc.stdout.read()
    assert f"http://127.0.0.1:{port}" in log  # bound to the loopback address only
    assert Image.open(shot).size == (800, 600)
    points, frame_points, cameras = counts
    assert points > MIN_PIXELS[0], f"the accumulated points are not on screen ({shot})"
    assert frame_points > MIN_PIXELS[1], f"the selected frame's points are not on screen ({shot})"
    assert cameras > MIN_PIXELS[2], f"no camera frusta on screen ({shot})"
