"""PLY and TUM writers, camera maths (pose encoding, quaternions, unprojection) against scipy and plain loops."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stac_jax.io import read_ply, rotation_to_quaternion, write_ply, write_tum
from stac_jax.model.geometry import camera_to_world, pose_encoding_to_extri_intri, quat_to_mat, unproject_depth

RNG = np.random.default_rng(1234)


# -- PLY --------------------------------------------------------------------------------------------------------


def _header(path) -> list[str]:
    data = path.read_bytes()
    return data[:data.index(b"end_header\n")].decode("ascii").splitlines()


def test_ply_round_trip_without_colours(tmp_path):
    pts = RNG.standard_normal((257, 3)).astype(np.float32)
    write_ply(tmp_path / "p.ply", pts)
    got, cols = read_ply(tmp_path / "p.ply")
    assert cols is None
    assert got.dtype == np.float32 and np.array_equal(got, pts)
    assert _header(tmp_path / "p.ply") == ["ply", "format binary_little_endian 1.0", "element vertex 257",
                                           "property float x", "property float y", "property float z"]


def test_ply_round_trip_with_float_colours(tmp_path):
    pts = RNG.standard_normal((100, 3)) * 10  # float64 in: stored as float32
    cols = RNG.random((100, 3))
    cols[0] = [0.0, 1.0, 0.5]
    write_ply(tmp_path / "c.ply", pts, cols)
    got, got_cols = read_ply(tmp_path / "c.ply")
    np.testing.assert_array_equal(got, pts.astype(np.float32))
    assert got_cols.dtype == np.uint8
    np.testing.assert_array_equal(got_cols, np.round(cols * 255).astype(np.uint8))
    assert list(got_cols[0]) == [0, 255, 128]  # round half to even: 127.5 -> 128


def test_ply_round_trip_with_uint8_colours_and_binary_layout(tmp_path):
    pts = RNG.standard_normal((4, 5, 3)).astype(np.float32)  # any leading shape is flattened
    cols = RNG.integers(0, 256, (4, 5, 3), dtype=np.uint8)
    path = tmp_path / "u.ply"
    write_ply(path, pts, cols)
    got, got_cols = read_ply(path)
    np.testing.assert_array_equal(got, pts.reshape(-1, 3))
    np.testing.assert_array_equal(got_cols, cols.reshape(-1, 3))
    assert _header(path)[2:] == ["element vertex 20", "property float x", "property float y", "property float z",
                                 "property uchar red", "property uchar green", "property uchar blue"]
    # independent reader: 12 little-endian float bytes then 3 colour bytes per vertex
    data = path.read_bytes()
    body = data[data.index(b"end_header\n") + len(b"end_header\n"):]
    assert len(body) == 20 * 15
    rows = np.frombuffer(body, np.uint8).reshape(20, 15)
    np.testing.assert_array_equal(rows[:, :12].copy().view("<f4"), pts.reshape(-1, 3))
    np.testing.assert_array_equal(rows[:, 12:], cols.reshape(-1, 3))


def test_ply_with_no_points(tmp_path):
    write_ply(tmp_path / "e.ply", np.zeros((0, 3)), np.zeros((0, 3)))
    got, cols = read_ply(tmp_path / "e.ply")
    assert got.shape == (0, 3) and cols.shape == (0, 3)


def test_ply_rejects_mismatched_input(tmp_path):
    with pytest.raises(ValueError, match=r"one colour per point \(5\).*\(4, 3\)"):
        write_ply(tmp_path / "x.ply", np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"points must be \[\.\.\., 3\].*\(6, 2\)"):
        write_ply(tmp_path / "x.ply", np.zeros((6, 2)))
    assert not (tmp_path / "x.ply").exists()


# -- TUM trajectories -------------------------------------------------------------------------------------------


def _rotations() -> list[np.ndarray]:
    axes = [np.eye(3)[i] for i in range(3)] + [v / np.linalg.norm(v) for v in RNG.standard_normal((4, 3))]
    mats = [np.eye(3)]
    mats += list(Rotation.random(12, random_state=5).as_matrix())
    for axis in axes:  # exactly 180°, just below and just above it
        for angle in (math.pi, math.pi - 1e-6, math.pi + 1e-6, math.pi - 1e-3):
            mats.append(Rotation.from_rotvec(axis * angle).as_matrix())
    return mats


def _read_tum(path) -> np.ndarray:
    rows = [line.split() for line in path.read_text().splitlines()]
    assert all(len(r) == 8 for r in rows)
    return np.array(rows, np.float64)


def test_tum_lines_reproduce_the_poses(tmp_path):
    mats = _rotations()
    poses = np.zeros((len(mats), 4, 4))
    poses[:, :3, :3] = mats
    poses[:, :3, 3] = RNG.standard_normal((len(mats), 3)) * 5
    poses[:, 3, 3] = 1
    stamps = np.arange(len(mats)) * 0.5 + 100.0
    write_tum(tmp_path / "t.txt", stamps, poses)
    rows = _read_tum(tmp_path / "t.txt")
    assert rows.shape == (len(mats), 8)
    np.testing.assert_allclose(rows[:, 0], stamps, atol=1e-6)
    np.testing.assert_allclose(rows[:, 1:4], poses[:, :3, 3], atol=1e-8)
    q = rows[:, 4:8]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-8)
    assert np.all(q[:, 3] >= 0.0), "qw must be >= 0"
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), np.stack(mats), atol=1e-7)
    # away from qw = 0 the canonical quaternion is unique: compare with scipy's (sign fixed to qw >= 0)
    ref = Rotation.from_matrix(np.stack(mats)).as_quat()
    ref *= np.where(ref[:, 3:] < 0, -1.0, 1.0)
    unique = ref[:, 3] > 1e-3
    np.testing.assert_allclose(q[unique], ref[unique], atol=1e-8)


def test_rotation_to_quaternion_near_180_is_accurate():
    for axis in (np.array([1.0, 2.0, -0.5]), np.array([0.0, 0.0, 1.0])):
        axis /= np.linalg.norm(axis)
        r = Rotation.from_rotvec(axis * (math.pi - 1e-7)).as_matrix()
        q = rotation_to_quaternion(r)
        assert q[3] >= 0 and q[3] < 1e-6
        np.testing.assert_allclose(np.abs(q[:3]), np.abs(axis), atol=1e-7)


def test_tum_accepts_3x4_poses(tmp_path):
    m = np.concatenate([Rotation.from_euler("xyz", [0.1, -0.2, 0.3]).as_matrix(), [[1.0], [2.0], [3.0]]], axis=1)
    write_tum(tmp_path / "t.txt", [0], m[None])
    row = _read_tum(tmp_path / "t.txt")[0]
    np.testing.assert_allclose(row[1:4], [1, 2, 3])
    np.testing.assert_allclose(Rotation.from_quat(row[4:]).as_matrix(), m[:, :3], atol=1e-8)


# -- camera maths -----------------------------------------------------------------------------------------------


def _extrinsics(n):
    r = Rotation.random(n, random_state=7).as_matrix()
    t = RNG.standard_normal((n, 3, 1)) * 3
    return np.concatenate([r, t], axis=-1)  # [n, 3, 4] world-to-camera


def test_camera_to_world_inverts_extrinsics():
    e = _extrinsics(6).reshape(2, 3, 3, 4)
    c2w = camera_to_world(e)
    assert c2w.shape == (2, 3, 4, 4)
    w2c = np.concatenate([e, np.broadcast_to([0.0, 0.0, 0.0, 1.0], (2, 3, 1, 4))], axis=-2)
    np.testing.assert_allclose(c2w @ w2c, np.broadcast_to(np.eye(4), (2, 3, 4, 4)), atol=1e-12)
    np.testing.assert_allclose(c2w, np.linalg.inv(w2c), atol=1e-12)


def test_unproject_depth_matches_a_pixel_loop():
    h, w = 5, 7
    depth = RNG.random((h, w)) * 4 + 0.5
    k = np.array([[20.0, 0.0, 3.2], [0.0, 25.0, 2.1], [0.0, 0.0, 1.0]])
    e = _extrinsics(1)[0]
    got = unproject_depth(depth, e, k)
    assert got.shape == (h, w, 3) and got.dtype == np.float32
    r, t = e[:, :3], e[:, 3]
    want = np.zeros((h, w, 3))
    for v in range(h):
        for u in range(w):
            cam = depth[v, u] * np.array([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], 1.0])
            want[v, u] = np.linalg.solve(r, cam - t)  # x_cam = R x_world + t
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-5)


def test_pose_encoding_hand_built_example():
    h, w = 56, 70
    fov_h = 2 * math.atan(0.5)  # tan(fov/2) = 0.5 -> fy = (h/2) / 0.5 = 56
    fov_w = math.pi / 2  # tan = 1 -> fx = w/2 = 35
    s = math.sqrt(0.5)
    enc = np.array([[[1.0, -2.0, 3.0, 0, 0, 0, 1, fov_h, fov_w],
                     [0.0, 0.0, 0.5, 0, 0, s, s, fov_h, fov_w]]], np.float32)  # second: 90° about z
    extr, intr = pose_encoding_to_extri_intri(enc, (h, w))
    extr, intr = np.asarray(extr), np.asarray(intr)
    assert extr.shape == (1, 2, 3, 4) and intr.shape == (1, 2, 3, 3)
    np.testing.assert_allclose(extr[0, 0], [[1, 0, 0, 1], [0, 1, 0, -2], [0, 0, 1, 3]], atol=1e-6)
    np.testing.assert_allclose(extr[0, 1], [[0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0.5]], atol=1e-6)
    for k in intr[0]:
        np.testing.assert_allclose(k, [[35, 0, 35], [0, 56, 28], [0, 0, 1]], rtol=1e-5)


def test_quat_to_mat_matches_scipy():
    unit = Rotation.random(64, random_state=3).as_quat()  # XYZW
    scale = RNG.uniform(0.05, 20.0, (64, 1))
    for q in (unit, unit * scale, -unit * scale):
        got = np.asarray(quat_to_mat(q.astype(np.float32)))
        np.testing.assert_allclose(got, Rotation.from_quat(q).as_matrix(), atol=2e-6)
    batched = np.asarray(quat_to_mat(unit.reshape(4, 16, 4).astype(np.float32)))
    assert batched.shape == (4, 16, 3, 3)
