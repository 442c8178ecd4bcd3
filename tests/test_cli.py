"""`stac-jax reconstruct` end to end with the tiny random model and its 56x70 frames (quick to compile): every
output read back by an independent reader, inputs, refusals that leave nothing behind, --force, and --resume
after an interruption. The shipped defaults (trained model, sample with ground truth) are in test_demo.py.

Every model run uses the default STAC cache with 4-frame chunks at 56x70, so they share one compiled step.
"""
from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

import stac_jax.reconstruct as job
from media import write_mp4
from stac_jax.cli import TINY_CHECKPOINT, TINY_FRAMES, main
from stac_jax.export.frames import FIELDS
from stac_jax.io import list_images, read_ply, read_rgb
from stac_jax.model.geometry import camera_to_world

FRAMES = 8
H, W = 56, 70
OUTPUTS = ["frames", "points.ply", "preview.png", "scene.glb", "sparse", "stats.json", "trajectory.txt"]


def _reconstruct(*args) -> int:
    """The job with the tiny model (an own --checkpoint wins) on the tiny frames unless an input is given."""
    args = [str(a) for a in args]
    inputs = [] if args and not args[0].startswith("--") else [TINY_FRAMES]
    return main(["reconstruct", *inputs, "--checkpoint", TINY_CHECKPOINT, *args, "--no-progress"])


def _read_tum(path) -> np.ndarray:
    rows = [line.split() for line in path.read_text().splitlines()]
    assert all(len(r) == 8 for r in rows)
    return np.array(rows, np.float64)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "out"
    assert _reconstruct("--out", out) == 0
    return out


def test_default_run_writes_every_output_readable_elsewhere(full_run):
    import json

    import pycolmap
    import trimesh
    from PIL import Image

    out = full_run
    assert sorted(os.listdir(out)) == OUTPUTS
    assert not [p for p in os.listdir(out.parent) if p.endswith(".partial")]
    stats = json.loads((out / "stats.json").read_text())
    assert stats["cache"] == "stac" and stats["chunk_size"] == 4 and stats["frames"] == FRAMES
    frames = [np.load(out / "frames" / f"{i:06d}.npz") for i in range(FRAMES)]
    assert sorted(os.listdir(out / "frames")) == [f"{i:06d}.npz" for i in range(FRAMES)]
    assert set(frames[0].files) == set(FIELDS)
    assert frames[0]["world_points"].shape == (H, W, 3) and frames[0]["depth"].shape == (H, W)
    np.testing.assert_array_equal(frames[3]["image"], read_rgb(list_images(TINY_FRAMES)[3]))
    ext = np.stack([f["extrinsic"] for f in frames])
    intr = np.stack([f["intrinsic"] for f in frames])
    # points.ply: trimesh's PLY reader agrees with ours
    pts, cols = read_ply(out / "points.ply")
    cloud = trimesh.load(out / "points.ply")
    assert len(pts) == stats["points_written"] > 0
    np.testing.assert_array_equal(np.asarray(cloud.vertices, np.float32), pts)
    np.testing.assert_array_equal(cloud.colors[:, :3], cols)
    # trajectory.txt: camera-to-world of each frame's extrinsic
    traj = _read_tum(out / "trajectory.txt")
    np.testing.assert_array_equal(traj[:, 0], np.arange(FRAMES))
    np.testing.assert_allclose(traj[:, 1:4], camera_to_world(ext.astype(np.float64))[:, :3, 3], atol=1e-6)
    # COLMAP model: pycolmap reads it, with the same cameras and points
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert (rec.num_images(), rec.num_cameras(), rec.num_points3D()) == (FRAMES, FRAMES, len(pts))
    for i in range(FRAMES):
        np.testing.assert_allclose(rec.images[i + 1].cam_from_world().matrix(), ext[i], atol=1e-5)
        if np.all(np.isfinite(intr[i])):  # the random model predicts infinite focal lengths: replaced, counted
            np.testing.assert_allclose(rec.cameras[i + 1].calibration_matrix(), intr[i], rtol=1e-6)
    assert stats["cameras_with_replaced_intrinsics"] == int(np.sum(~np.isfinite(intr).all(axis=(1, 2))))
    # scene.glb: one point cloud and a frustum per camera
    scene = trimesh.load(out / "scene.glb")
    kinds = [type(g).__name__ for g in scene.geometry.values()]
    assert kinds.count("PointCloud") == 1 and kinds.count("Trimesh") == FRAMES
    # preview.png: a picture with content
    pic = np.asarray(Image.open(out / "preview.png").convert("RGB"))
    assert pic.shape[1] == 640 and pic.shape[0] > 640 and pic.std() > 10


def _cloud_of(frames, points_of, conf_of) -> np.ndarray:
    """The voxel cloud the job should write from the frames' points and confidences (sorted rows)."""
    from stac_jax.export.points import PointAccumulator

    acc = PointAccumulator(2_000_000, 0.0, 50.0)
    for f in frames:
        acc.add(points_of(f), f["image"] / 255.0, conf_of(f))
    return np.sort(acc.points()[0], axis=0)


def test_points_from_depth_by_default_and_head_on_request(full_run, tmp_path):
    from stac_jax.export.colmap import finite_intrinsics

    frames = [dict(np.load(full_run / "frames" / f"{i:06d}.npz")) for i in range(FRAMES)]

    def unprojected(f):  # depth * K^-1 [u, v, 1] in camera, then camera-to-world (the 53-degree K if unusable)
        k = finite_intrinsics(f["intrinsic"][None], (H, W))[0][0]
        u, v = np.meshgrid(np.arange(W), np.arange(H))
        rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones((H, W))], axis=-1)
        c2w = camera_to_world(f["extrinsic"].astype(np.float64))
        return (f["depth"][..., None] * rays) @ c2w[:3, :3].T + c2w[:3, 3]

    stats = json.loads((full_run / "stats.json").read_text())
    assert stats["points_from"] == "depth"
    depth_cloud = _cloud_of(frames, unprojected, lambda f: f["depth_conf"])
    np.testing.assert_allclose(np.sort(read_ply(full_run / "points.ply")[0], axis=0), depth_cloud, atol=1e-4)
    out = tmp_path / "head"
    assert _reconstruct("--out", out, "--points-from", "head") == 0
    assert json.loads((out / "stats.json").read_text())["points_from"] == "head"
    head_cloud = _cloud_of(frames, lambda f: f["world_points"], lambda f: f["world_points_conf"])
    np.testing.assert_allclose(np.sort(read_ply(out / "points.ply")[0], axis=0), head_cloud, atol=1e-5)
    assert head_cloud.shape != depth_cloud.shape or not np.allclose(head_cloud, depth_cloud, atol=1e-2)


def test_video_input_with_stride(tmp_path):
    video = tmp_path / "clip.mp4"
    write_mp4(video, np.stack([read_rgb(p) for p in list_images(TINY_FRAMES)]))
    out = tmp_path / "out"
    assert _reconstruct(video, "--stride", "2", "--out", out) == 0
    assert len(_read_tum(out / "trajectory.txt")) == 4
    assert len(os.listdir(out / "frames")) == 4


def _corrupt_folder(tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    for i, p in enumerate(list_images(TINY_FRAMES)[:3]):
        data = open(p, "rb").read()
        (d / f"{i}.png").write_bytes(data if i != 2 else data[:100])
    return d


@pytest.mark.parametrize("case, expect", [
    ("--conf-percentile 150", "--conf-percentile must be in [0, 100), got 150"),
    ("--chunk-size 0", "--chunk-size must be >= 1, got 0"),
    ("--max-frames 0", "--max-frames must be >= 1, got 0"),
    ("--stride 0", "--stride must be >= 1, got 0"),
    ("--start 99", "--start 99 is past the end of"),
    ("--cache lru", "unknown cache spec 'lru'"),
    ("--checkpoint {tmp}/nowhere", "checkpoint directory not found"),
    ("{tmp}/missing_dir", "input not found"),
    ("{tmp}/frames", "cannot read image {tmp}/frames/2.png"),
    ("--out-file", "is an existing file, not a folder"),
    ("--out-under-file", "a_file is a file, not a folder"),
])
def test_bad_options_and_paths_exit_2_with_one_line_and_leave_nothing(tmp_path, capsys, case, expect):
    _corrupt_folder(tmp_path)
    (tmp_path / "a_file").write_text("keep me")
    before = sorted(os.listdir(tmp_path))
    out = {"--out-file": tmp_path / "a_file", "--out-under-file": tmp_path / "a_file" / "out"}.get(
        case, tmp_path / "new" / "deeper" / "out")
    args = [] if case.startswith("--out-") else case.format(tmp=tmp_path).split()
    assert _reconstruct(*args, "--out", out) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert expect.format(tmp=tmp_path) in err
    assert sorted(os.listdir(tmp_path)) == before and (tmp_path / "a_file").read_text() == "keep me"


def test_full_cache_that_does_not_fit_is_refused_up_front(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("stac_jax.memcheck.device_memory_bytes", lambda device=None: 1000)
    assert _reconstruct("--cache", "full", "--out", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert "CacheConfig.full(max_frames=8) preallocates" in err and "bytes" in err and "--cache stac" in err
    assert os.listdir(tmp_path) == []


def test_failure_mid_run_leaves_nothing(tmp_path, capsys, monkeypatch):
    calls = []

    def failing_write(directory, r):
        calls.append(r.index)
        if len(calls) == 3:
            raise OSError("No space left on device")

    monkeypatch.setattr(job, "write_frame", failing_write)
    assert _reconstruct("--out", tmp_path / "a" / "out") == 2
    assert "No space left on device" in capsys.readouterr().err
    assert os.listdir(tmp_path) == []  # neither the partial folder nor the parent it created


def test_non_empty_out_is_refused_and_force_replaces_it_whole(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "stale.txt").write_text("old run")
    assert _reconstruct("--out", out, "--max-frames", "4") == 2
    assert "not empty; pass --force" in capsys.readouterr().err
    assert (out / "stale.txt").exists()
    assert _reconstruct("--out", out, "--max-frames", "4", "--force") == 0
    assert sorted(os.listdir(out)) == OUTPUTS and len(os.listdir(out / "frames")) == 4
    assert sorted(os.listdir(tmp_path)) == ["out"]


def test_interrupted_run_resumes_bit_identically(full_run, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    real_write = job.write_frame

    def interrupt_at_6(directory, r):
        if r.index == 6:  # after the checkpoint at frame 4, in the middle of the second chunk
            raise KeyboardInterrupt
        real_write(directory, r)

    monkeypatch.setattr(job, "write_frame", interrupt_at_6)
    assert _reconstruct("--out", out, "--checkpoint-every", "4") == 130
    assert "--resume" in capsys.readouterr().err
    partial = tmp_path / ".out.partial"
    assert not out.exists() and (partial / "_resume" / "session" / "meta.json").exists()
    monkeypatch.setattr(job, "write_frame", real_write)
    assert _reconstruct("--out", out) == 2
    assert "pass --resume to continue it" in capsys.readouterr().err
    assert _reconstruct("--out", out, "--resume", "--conf-percentile", "40") == 2
    assert "conf_percentile = 50.0, this one 40.0" in capsys.readouterr().err
    assert _reconstruct("--out", out, "--resume", "--points-from", "head") == 2
    assert "points_from = 'depth', this one 'head'" in capsys.readouterr().err
    assert _reconstruct("--out", out, "--resume") == 0
    assert not partial.exists() and sorted(os.listdir(out)) == OUTPUTS
    assert json.loads((out / "stats.json").read_text())["frames_resumed"] == 4  # resumed, not restarted
    for name in ("points.ply", "trajectory.txt", "scene.glb", "preview.png", "sparse/0/points3D.txt",
                 "sparse/0/images.txt", "sparse/0/cameras.txt"):
        assert (out / name).read_bytes() == (full_run / name).read_bytes(), name
    for i in range(FRAMES):
        a, b = np.load(out / "frames" / f"{i:06d}.npz"), np.load(full_run / "frames" / f"{i:06d}.npz")
        for f in FIELDS:
            np.testing.assert_array_equal(a[f], b[f])


def test_resume_without_an_interrupted_run_is_refused(tmp_path, capsys):
    assert _reconstruct("--out", tmp_path / "out", "--resume") == 2
    assert "no interrupted run" in capsys.readouterr().err


def test_view_of_a_folder_that_is_not_a_result_exits_2(tmp_path, capsys):
    assert main(["view", str(tmp_path)]) == 2
    assert "is not a reconstruction folder (no points.ply)" in capsys.readouterr().err


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("stac-jax 0.")


def test_train_subcommand_reaches_the_training_cli(capsys):
    from stac_jax.cli import main

    with pytest.raises(SystemExit) as e:
        main(["train", "--help"])
    assert e.value.code == 0
    assert "usage: stac-jax train" in capsys.readouterr().out


def test_force_never_replaces_a_folder_that_holds_the_inputs(tmp_path, capsys):
    frames = tmp_path / "frames"
    shutil.copytree(TINY_FRAMES, frames)
    before = sorted(os.listdir(frames))
    assert _reconstruct(frames, "--out", frames, "--force", "--max-frames", "4") == 2
    assert "contains" in capsys.readouterr().err
    assert sorted(os.listdir(frames)) == before
    assert _reconstruct(frames, "--out", tmp_path, "--force", "--max-frames", "4") == 2  # a parent of them too
    assert sorted(os.listdir(frames)) == before


def test_resume_before_the_first_checkpoint_starts_over_cleanly(tmp_path, monkeypatch):
    out = tmp_path / "out"
    real_write = job.write_frame

    def interrupt_at_6(directory, r):
        if r.index == 6:  # no checkpoint yet (every 64 frames)
            raise KeyboardInterrupt
        real_write(directory, r)

    monkeypatch.setattr(job, "write_frame", interrupt_at_6)
    assert _reconstruct("--out", out) == 130
    monkeypatch.setattr(job, "write_frame", real_write)
    assert _reconstruct("--out", out, "--resume", "--max-frames", "4") == 0
    assert sorted(os.listdir(out / "frames")) == [f"{i:06d}.npz" for i in range(4)]  # no stale frames 4, 5
    assert json.loads((out / "stats.json").read_text())["frames"] == 4
