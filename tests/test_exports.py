"""Writers read back by independent readers (pycolmap, trimesh, PIL) and the bounded point accumulator."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stac_jax.export.colmap import write_colmap
from stac_jax.export.points import PointAccumulator
from stac_jax.export.preview import write_preview
from stac_jax.export.scene import frustum_corners, write_glb
from stac_jax.model.geometry import camera_to_world

RNG = np.random.default_rng(7)
HW = (48, 64)


def _cameras(n):
    ext = np.concatenate([Rotation.random(n, random_state=3).as_matrix(), RNG.standard_normal((n, 3, 1))], axis=2)
    intr = np.tile(np.array([[50.0, 0, 32.5], [0, 52.0, 23.5], [0, 0, 1]]), (n, 1, 1))
    intr[:, 0, 0] += np.arange(n)
    return ext, intr


# -- accumulator ------------------------------------------------------------------------------------------------


def _reference_voxels(batches, voxel, pct):
    """Plain dict of voxel -> list of (point, colour) after the same per-frame confidence filter."""
    cells = {}
    for pts, cols, conf in batches:
        keep = conf >= np.percentile(conf, pct)
        for p, c in zip(pts[keep], cols[keep]):
            cells.setdefault(tuple(np.floor(p / voxel).astype(int)), []).append(np.concatenate([p, c]))
    return {k: np.mean(v, axis=0) for k, v in cells.items()}


def test_accumulator_equals_a_plain_voxel_mean():
    batches = [(RNG.uniform(-1, 1, (300, 3)), RNG.random((300, 3)), RNG.random(300)) for _ in range(4)]
    acc = PointAccumulator(max_voxels=10**6, voxel=0.25, conf_percentile=30.0)
    for b in batches:
        acc.add(*b)
    pts, cols = acc.points()
    ref = _reference_voxels(batches, 0.25, 30.0)
    assert len(pts) == len(ref)
    got = {tuple(np.floor(p / 0.25).astype(int)): np.concatenate([p, c]) for p, c in zip(pts, cols)}
    for k, v in ref.items():
        np.testing.assert_allclose(got[k], v, rtol=1e-5, atol=1e-6)


def test_accumulator_skips_non_finite_and_round_trips_its_state():
    pts = RNG.standard_normal((100, 3))
    pts[:10] = np.nan
    acc = PointAccumulator(voxel=0.1, conf_percentile=0.0)
    acc.add(pts, RNG.random((100, 3)), np.ones(100))
    assert int(acc.sums[:, 6].sum()) == 90
    again = PointAccumulator.from_state(acc.state())
    more = (RNG.standard_normal((50, 3)), RNG.random((50, 3)), RNG.random(50))
    acc.add(*more)
    again.add(*more)
    assert np.array_equal(acc.keys, again.keys) and np.array_equal(acc.sums, again.sums)


def test_10000_frame_stream_keeps_a_bounded_host_footprint():
    max_voxels = 3000
    acc = PointAccumulator(max_voxels=max_voxels, voxel=0.01, conf_percentile=50.0)
    grid = np.stack(np.meshgrid(np.linspace(-1, 1, 16), np.linspace(-1, 1, 16), indexing="ij"), -1).reshape(-1, 2)
    peak = 0
    for i in range(10_000):  # a camera walking forward: every frame sees new space
        pts = np.concatenate([grid, np.full((len(grid), 1), 2.0)], axis=1) + [0.0, 0.0, 0.01 * i]
        acc.add(pts, np.full((len(grid), 3), 0.5), RNG.random(len(grid)))
        peak = max(peak, acc.nbytes)
    assert len(acc.keys) <= max_voxels and peak <= max_voxels * 64  # 8-byte key + 7 float64 sums per voxel
    assert acc.voxel > 0.01  # it coarsened to stay within the bound
    assert int(acc.sums[:, 6].sum()) == 10_000 * 128  # every kept point is still counted
    pts, _ = acc.points()
    assert pts[:, 2].min() < 3.0 and pts[:, 2].max() > 100.0  # the whole walk (z from 2 to 102) is covered


# -- COLMAP, glb, preview ---------------------------------------------------------------------------------------


def test_colmap_text_model_reads_back_with_pycolmap(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    ext, intr = _cameras(5)
    pts, cols = RNG.standard_normal((40, 3)), RNG.random((40, 3))
    write_colmap(tmp_path, [f"{i:06d}" for i in range(5)], ext, intr, HW, pts, cols)
    rec = pycolmap.Reconstruction(str(tmp_path))
    assert (rec.num_cameras(), rec.num_images(), rec.num_points3D()) == (5, 5, 40)
    for i in range(5):
        cam, img = rec.cameras[i + 1], rec.images[i + 1]
        assert (cam.model.name, cam.width, cam.height) == ("PINHOLE", 64, 48)
        np.testing.assert_allclose(cam.calibration_matrix(), intr[i], rtol=1e-8)
        np.testing.assert_allclose(img.cam_from_world().matrix(), ext[i], atol=1e-9)
        assert img.name == f"{i:06d}"
    got = np.stack([rec.points3D[j + 1].xyz for j in range(40)])
    np.testing.assert_allclose(got, pts, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.stack([rec.points3D[j + 1].color for j in range(40)]),
                                  np.round(cols * 255).astype(np.uint8))


def test_glb_reads_back_with_trimesh(tmp_path):
    import trimesh

    ext, intr = _cameras(3)
    pts, cols = RNG.standard_normal((50, 3)), RNG.random((50, 3))
    write_glb(tmp_path / "s.glb", pts, cols, ext, intr, HW, frustum_depth=0.2)
    scene = trimesh.load(tmp_path / "s.glb")
    clouds = [g for g in scene.geometry.values() if isinstance(g, trimesh.PointCloud)]
    meshes = [g for g in scene.geometry.values() if isinstance(g, trimesh.Trimesh)]
    assert len(clouds) == 1 and len(meshes) == 3
    world = scene.dump(concatenate=False)  # geometry with the scene graph's transforms applied
    cloud = next(g for g in world if isinstance(g, trimesh.PointCloud))
    np.testing.assert_allclose(cloud.vertices, pts, atol=1e-6)
    np.testing.assert_array_equal(cloud.colors[:, :3], np.round(cols * 255).astype(np.uint8))
    apexes = sorted(tuple(np.round(g.vertices[0], 5)) for g in world if isinstance(g, trimesh.Trimesh))
    centres = sorted(tuple(np.round(camera_to_world(e)[:3, 3], 5)) for e in ext)
    np.testing.assert_allclose(apexes, centres, atol=1e-5)
    corners = frustum_corners(ext[0], intr[0], HW, 0.2)
    cam = (corners[1:] - camera_to_world(ext[0])[:3, 3]) @ camera_to_world(ext[0])[:3, :3]
    np.testing.assert_allclose(cam[:, 2], 0.2, atol=1e-12)  # corners at the frustum depth, in front of the camera


def test_preview_shows_points_trajectory_and_depths(tmp_path):
    from PIL import Image

    pts = RNG.uniform(-1, 1, (2000, 3))
    cols = np.tile([[0.0, 0.0, 1.0]], (2000, 1))  # pure blue points
    centres = np.stack([np.linspace(-2, 2, 10), np.zeros(10), np.zeros(10)], axis=1)
    depth = np.tile(np.linspace(1, 3, 64), (48, 1))
    image = RNG.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    write_preview(tmp_path / "p.png", pts, cols, centres, [(image, depth)] * 3)
    pic = np.asarray(Image.open(tmp_path / "p.png").convert("RGB"))
    assert pic.shape[1] == 640 and pic.shape[0] > 640
    top = pic[:640]
    assert np.sum(np.all(top == [0, 0, 255], axis=-1)) > 1000  # the points
    assert np.sum(np.all(top == [255, 60, 60], axis=-1)) > 100  # the trajectory line
    strip = pic[640:]
    assert strip.std() > 20  # frames and depth maps, not a blank band



def test_unusable_intrinsics_are_replaced_and_counted():
    from stac_jax.export.colmap import finite_intrinsics

    _, intr = _cameras(3)
    intr[1, 0, 0] = np.inf
    intr[2, 1, 1] = -1.0
    got, n = finite_intrinsics(intr, HW)
    assert n == 2
    np.testing.assert_array_equal(got[0], intr[0])
    np.testing.assert_array_equal(got[1], [[64, 0, 32], [0, 64, 24], [0, 0, 1]])


# -- point source -----------------------------------------------------------------------------------------------


def _plain_unprojection(depth, ext, k):
    """Pixel (u, v) at depth d -> camera point d * K^-1 [u, v, 1] -> world R^T (x - t), one pixel at a time."""
    out = np.zeros(depth.shape + (3,))
    k_inv, rot, t = np.linalg.inv(k), ext[:, :3], ext[:, 3]
    for v in range(depth.shape[0]):
        for u in range(depth.shape[1]):
            out[v, u] = rot.T @ (depth[v, u] * (k_inv @ [u, v, 1.0]) - t)
    return out


def test_point_source_depth_unprojects_with_the_predicted_camera_and_head_passes_through():
    from stac_jax.export.point_source import PointSource, frame_points, parse_point_source

    ext, intr = _cameras(2)
    frame = {"depth": RNG.uniform(1, 4, HW), "depth_conf": RNG.random(HW), "world_points": RNG.random(HW + (3,)),
             "world_points_conf": RNG.random(HW), "extrinsic": ext[1], "intrinsic": intr[1]}
    pts, conf, replaced = frame_points(PointSource.DEPTH, frame, HW)
    np.testing.assert_allclose(pts, _plain_unprojection(frame["depth"], ext[1], intr[1]), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(conf, frame["depth_conf"])
    assert not replaced
    pts, conf, replaced = frame_points(PointSource.HEAD, frame, HW)
    np.testing.assert_array_equal(pts, frame["world_points"])
    np.testing.assert_array_equal(conf, frame["world_points_conf"])
    # an unusable focal length: the 53-degree camera the other exports use, and said so
    frame["intrinsic"] = np.where(np.eye(3, dtype=bool) & (np.arange(3) == 0), np.inf, intr[1])
    pts, _, replaced = frame_points(PointSource.DEPTH, frame, HW)
    np.testing.assert_allclose(pts, _plain_unprojection(frame["depth"], ext[1], [[64, 0, 32], [0, 64, 24], [0, 0, 1]]),
                               rtol=1e-5, atol=1e-5)
    assert replaced
    assert parse_point_source("head") is PointSource.HEAD
    with pytest.raises(ValueError, match=r"--points-from must be one of \['depth', 'head'\], got 'pointmap'"):
        parse_point_source("pointmap")
