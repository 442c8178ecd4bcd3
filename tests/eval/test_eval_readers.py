"""Each dataset reader on synthetic data written in its layout (eval-protocol §4): names, strides,
depth scale and pose convention via a round trip (generator → reader → GT unprojection lands on
the scene's surfaces), and clear errors for missing or malformed files."""
import os
import shutil

import numpy as np
import pytest
from PIL import Image

from stac_jax.eval.datasets import (DatasetFormatError, DatasetName, DepthEncoding, Task,
                                    decode_depth, list_sequences)
from stac_jax.eval.datasets import formats
from stac_jax.eval.geometry import unproject_depth
from stac_jax.eval.synthetic import Scene, SceneConfig, write_dataset

# dataset → (frames, size, names, task, surface tolerance in metres)
CASES = {
    DatasetName.SEVEN_SCENES: (3, None, ("chess/seq-03", "fire/seq-04"), None, 2e-3),
    DatasetName.NRGBD: (4, None, ("whiteroom",), None, 2e-3),
    DatasetName.TUM: (4, (96, 72), ("rgbd_dataset_freiburg3_walking_xyz",), None, None),
    DatasetName.SCANNET: (4, (96, 72), ("scene0707_00",), None, None),
    DatasetName.SINTEL: (4, (128, 56), ("alley_2",), Task.DEPTH, 1e-4),
    DatasetName.BONN: (4, (96, 72), ("balloon2",), None, 5e-4),
    DatasetName.KITTI: (4, (124, 38), ("2011_09_26_drive_0002_sync_02",), None, 4e-3),
}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    out = {}
    for ds, (frames, size, names, _, _) in CASES.items():
        out[ds] = (root / ds.value, write_dataset(ds, root / ds.value, num_frames=frames,
                                                  names=names, size=size, loops=0.3))
    return out


@pytest.mark.parametrize("dataset", list(CASES), ids=lambda d: d.value)
def test_round_trip(written, dataset):
    frames, size, names, task, tol = CASES[dataset]
    root, truth = written[dataset]
    seqs = list_sequences(dataset, root, task=task, stride=1, names=names)
    assert [s.name for s in seqs] == list(names)
    for seq, gt in zip(seqs, truth):
        assert len(seq) == frames
        if dataset is not DatasetName.KITTI:  # KITTI has no poses on disk
            np.testing.assert_allclose(seq.c2w, gt.c2w, atol=1e-6)
        if seq.intrinsics is not None:
            np.testing.assert_allclose(seq.intrinsics[0], gt.intrinsic, atol=1e-9)
        scene = Scene(SceneConfig(seed=names.index(seq.name)))
        for i in (0, frames - 1):
            fr = seq.frame(i)
            w, h = gt.size
            assert fr.image.shape == (h, w, 3) and fr.image.dtype == np.uint8
            if tol is None:
                assert fr.depth is None
                continue
            valid = fr.depth > 0
            assert valid.mean() > (0.1 if dataset is DatasetName.KITTI else 0.99)
            k = gt.intrinsic if fr.intrinsic is None else fr.intrinsic
            c2w = gt.c2w[i] if fr.c2w is None else fr.c2w
            pts = unproject_depth(fr.depth, k, c2w)[valid][::3]  # every 3rd point is plenty
            assert scene.surface_distance(pts).max() < tol


def test_images_survive_the_round_trip(written):
    root, truth = written[DatasetName.TUM]
    seq = list_sequences(DatasetName.TUM, root)[0]
    scene = Scene(SceneConfig(seed=0))
    ref = scene.render(truth[0].c2w[1], truth[0].intrinsic, 72, 96).image
    np.testing.assert_array_equal(seq.frame(1).image, ref)  # PNG is lossless
    root, truth = written[DatasetName.SCANNET]
    seq = list_sequences(DatasetName.SCANNET, root)[0]
    ref = scene.render(truth[0].c2w[1], truth[0].intrinsic, 72, 96).image
    assert np.abs(seq.frame(1).image.astype(int) - ref).mean() < 10  # JPEG q95 on fine texture


def test_depth_scales_are_the_datasets(written):
    cases = {DatasetName.SEVEN_SCENES: 1000.0, DatasetName.BONN: 5000.0, DatasetName.KITTI: 256.0}
    for dataset, units in cases.items():
        root, _ = written[dataset]
        seq = list_sequences(dataset, root, names=CASES[dataset][2][:1], stride=1)[0]
        raw = np.asarray(Image.open(seq.depth_paths[0])).astype(np.float64)
        np.testing.assert_allclose(seq.frame(0).depth, raw / units, rtol=1e-6)


def test_strides(written):
    root, _ = written[DatasetName.SEVEN_SCENES]
    seq = list_sequences(DatasetName.SEVEN_SCENES, root, stride=2, names=["chess/seq-03"])[0]
    assert [p.name for p in seq.image_paths] == ["frame-000000.color.png", "frame-000002.color.png"]
    seq = list_sequences(DatasetName.SEVEN_SCENES, root, names=["chess/seq-03"])[0]
    assert len(seq) == 1  # the default keyframe stride is the paper's 5
    root, _ = written[DatasetName.NRGBD]
    seq = list_sequences(DatasetName.NRGBD, root, stride=5)[0]
    assert [p.name for p in seq.image_paths] == ["img0.png", "img2.png"]  # min(5, N // 2) = 2
    root, _ = written[DatasetName.TUM]
    assert len(list_sequences(DatasetName.TUM, root, stride=3)[0]) == 2


def test_sintel_pose_task_and_default_sequences(written):
    root, truth = written[DatasetName.SINTEL]
    with pytest.raises(FileNotFoundError, match="ambush_4"):
        list_sequences(DatasetName.SINTEL, root)  # the 14 pose sequences are expected by default
    seq = list_sequences(DatasetName.SINTEL, root, names=["alley_2"])[0]
    assert seq.depth_paths is None
    np.testing.assert_allclose(seq.c2w, truth[0].c2w, atol=1e-9)  # w2c on disk, c2w here
    np.testing.assert_array_equal(seq.timestamps, [1, 2, 3, 4])


def test_registry_rejects_wrong_task(written):
    root, _ = written[DatasetName.BONN]
    with pytest.raises(ValueError, match="bonn serves"):
        list_sequences(DatasetName.BONN, root, task=Task.RECON)
    with pytest.raises(TypeError):
        list_sequences("bonn", root)
    with pytest.raises(ValueError, match="stride"):
        list_sequences(DatasetName.BONN, root, stride=0, names=["balloon2"])


def _copy(written, dataset, tmp_path):
    src, _ = written[dataset]
    dst = tmp_path / dataset.value
    shutil.copytree(src, dst)
    return dst


def test_missing_and_malformed_files_are_named(written, tmp_path):
    root = _copy(written, DatasetName.SEVEN_SCENES, tmp_path)
    victim = root / "chess" / "seq-03" / "frame-000001.depth.proj.png"
    victim.unlink()
    with pytest.raises(FileNotFoundError, match="frame-000001.depth.proj.png"):
        list_sequences(DatasetName.SEVEN_SCENES, root, stride=1)
    pose = root / "fire" / "seq-04" / "frame-000002.pose.txt"
    pose.write_text("1 0 0\n0 1 0\n")
    with pytest.raises(DatasetFormatError, match="frame-000002.pose.txt"):
        list_sequences(DatasetName.SEVEN_SCENES, root, stride=1, names=["fire/seq-04"])
    (root / "fire" / "TestSplit.txt").unlink()
    with pytest.raises(FileNotFoundError, match="TestSplit.txt"):
        list_sequences(DatasetName.SEVEN_SCENES, root, stride=1)

    root = _copy(written, DatasetName.TUM, tmp_path)
    gt = next(root.glob("*/groundtruth_90.txt"))
    gt.write_text("\n".join(gt.read_text().splitlines()[:-1]) + "\n")  # one pose short
    with pytest.raises(DatasetFormatError, match="groundtruth_90.txt"):
        list_sequences(DatasetName.TUM, root)
    gt.write_text("# header\n0.0 1 2 3 0 0 0\n")
    with pytest.raises(DatasetFormatError, match="expected 8 columns"):
        list_sequences(DatasetName.TUM, root)

    root = _copy(written, DatasetName.SINTEL, tmp_path)
    dpt = next((root / "training" / "depth").glob("*/*.dpt"))
    raw = bytearray(dpt.read_bytes())
    raw[:4] = np.array([1.0], "<f4").tobytes()
    dpt.write_bytes(bytes(raw))
    seq = list_sequences(DatasetName.SINTEL, root, task=Task.DEPTH)[0]
    with pytest.raises(DatasetFormatError, match="wrong .dpt tag"):
        [seq.frame(i) for i in range(len(seq))]

    root = _copy(written, DatasetName.BONN, tmp_path)
    depth = sorted((root / "rgbd_bonn_dataset" / "rgbd_bonn_balloon2" / "depth_110").iterdir())[0]
    formats.write_png16(depth, np.full((72, 96), 200, np.uint16))
    seq = list_sequences(DatasetName.BONN, root, names=["balloon2"])[0]
    with pytest.raises(DatasetFormatError, match="<= 255"):
        seq.frame(0)

    root = _copy(written, DatasetName.KITTI, tmp_path)
    gt_dir = next((root / "depth_selection" / "val_selection_cropped" /
                   "groundtruth_depth_gathered").iterdir())
    first = sorted(gt_dir.iterdir())[0]
    os.rename(first, gt_dir / "0000000000.png")
    with pytest.raises(DatasetFormatError, match="no GT of the same name"):
        list_sequences(DatasetName.KITTI, root)

    root = _copy(written, DatasetName.SCANNET, tmp_path)
    poses = next(root.glob("*/pose_90.txt"))
    lines = poses.read_text().splitlines()
    lines[1] = " ".join(["-inf"] * 16)
    poses.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetFormatError, match="pose_90.txt:2"):
        list_sequences(DatasetName.SCANNET, root)


def test_nrgbd_nan_pose_and_gl_convention(written, tmp_path):
    root = _copy(written, DatasetName.NRGBD, tmp_path)
    poses_file = root / "whiteroom" / "poses.txt"
    lines = poses_file.read_text().splitlines()
    lines[4] = "nan nan nan nan"
    poses_file.write_text("\n".join(lines) + "\n")
    poses_gl, valid = formats.read_nrgbd_poses(poses_file)
    assert valid.tolist() == [True, False, True, True]
    np.testing.assert_array_equal(poses_gl[1], np.eye(4))
    seq = list_sequences(DatasetName.NRGBD, root, stride=1)[0]
    # the loader negates columns 1 and 2 (OpenGL → OpenCV), also of the identity stand-in
    np.testing.assert_array_equal(seq.c2w[1], np.diag([1.0, -1.0, -1.0, 1.0]))


def test_depth_decoding_rules(tmp_path):
    raw = np.array([[0, 65535, 1500, 12000, 400]], dtype=np.uint16)
    path = tmp_path / "d.png"
    formats.write_png16(path, raw)
    np.testing.assert_allclose(decode_depth(path, DepthEncoding.SEVEN_SCENES_MM),
                               [[0, 0, 1.5, 0, 0.4]])  # 65535 and > 10 m become invalid
    np.testing.assert_allclose(decode_depth(path, DepthEncoding.NRGBD_MM),
                               [[0, 0, 1.5, 0, 0.4]], atol=1e-7)
    np.testing.assert_allclose(decode_depth(path, DepthEncoding.BONN_5000), raw / 5000.0, rtol=1e-6)
    np.testing.assert_allclose(decode_depth(path, DepthEncoding.KITTI_256), raw / 256.0, rtol=1e-6)
    rgb = tmp_path / "rgb.png"
    Image.fromarray(np.zeros((2, 5, 3), np.uint8)).save(rgb)
    with pytest.raises(DatasetFormatError, match="16-bit"):
        decode_depth(rgb, DepthEncoding.NRGBD_MM)
    with pytest.raises(FileNotFoundError, match="nope.png"):
        decode_depth(tmp_path / "nope.png", DepthEncoding.NRGBD_MM)
