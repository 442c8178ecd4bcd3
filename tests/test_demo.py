"""The shipped demo: the trained default model, the held-out sample frames and their ground truth.

* The bundled checkpoint is a size preset at 112 px, fits the repository, says how it was trained,
  and on a held-out sequence that is not the sample (seed `OTHER_SEED`) beats the same architecture freshly
  initialised (`init_params(config, 0)`: the trained run's own step-0 weights) by a margin in depth AbsRel,
  δ<1.25 and point Acc (one test), in rotation and in ATE (the 650-step model of 2026-12-15 failed the
  ATE test; the 2700-step model of 2026-12-18 passes it).
* The sample and its ground truth are what `python -m stac_jax.sample frames` renders (not stale), from a
  held-out seed.
* The error `reconstruct` reports is the evaluation code's on the frames it wrote (with --stride, so the
  ground truth is matched by frame index), and is ~0 for a prediction that is the ground truth up to scale.
* A ground truth that does not match the frames (count, names, size, format) is refused up front in one line.

The model runs are the sample's configuration (STAC, 4-frame chunks, 112x112), so they share one compiled step
with tests/test_readme.py's run of the README's first command.
"""
from __future__ import annotations

import json
import os
import re
import shutil

import numpy as np
import pytest
from PIL import Image

import stac_jax
from stac_jax.checkpoint import Model, read_meta
from stac_jax.cli import DEMO_CHECKPOINT, DEMO_FRAMES, main
from stac_jax.eval.depth_metrics import depth_metrics
from stac_jax.eval.pose_metrics import pose_metrics
from stac_jax.eval.synthetic.training import HELD_OUT_START, make_sequence
from stac_jax.ground_truth import (DEPTH_EVAL, FILE_NAME, GroundTruth, load_ground_truth, save_ground_truth,
                                   score)
from stac_jax.io import list_images
from stac_jax.model.geometry import camera_to_world, unproject_depth
from stac_jax import sample as sample_script
from stac_jax.eval.synthetic.scene import TexturePattern
from stac_jax.sample import (SAMPLE_FRAMES, SAMPLE_MAX_STEP_DEG, SAMPLE_PATTERN, SAMPLE_SEED, SAMPLE_SIZE,
                             render_sample)
from stac_jax.train.loop import init_params
from stac_jax.train.sizes import ModelSize, model_config

OTHER_SEED = 1_000_509  # held out, not the sample: a video-like step (~14.5 degrees a frame) like it
GT_FILE = os.path.join(DEMO_FRAMES, FILE_NAME)


@pytest.fixture(scope="module")
def shipped():
    return stac_jax.load(DEMO_CHECKPOINT)


def _stream(model, images) -> dict:
    """The default job's configuration: STAC, 4-frame chunks."""
    session = stac_jax.Session(model, stac_jax.CacheConfig.stac(), 4)
    out = []
    for frame in images:
        out += session.push(frame)
    out += session.flush()
    assert [r.index for r in out] == list(range(len(images)))
    return {f: np.stack([np.asarray(getattr(r, f)) for r in out]) for f in ("depth", "world_points", "extrinsic")}


def _truth_of(seq) -> GroundTruth:
    return GroundTruth(np.where(seq.valid, seq.depth, 0.0), seq.intrinsic.astype(np.float64),
                       seq.extrinsic.astype(np.float64))


def test_the_shipped_checkpoint_is_a_trained_preset_at_the_sample_size(shipped):
    training = read_meta(DEMO_CHECKPOINT)["training"]
    assert training["steps"] > 0 and training["config"]["size"] in ("tiny", "small")
    assert shipped.config == model_config(ModelSize(training["config"]["size"]), img_size=SAMPLE_SIZE)
    size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(DEMO_CHECKPOINT) for f in fs)
    assert size <= 40 * 2**20
    assert (training["config"]["data"]["height"], training["config"]["data"]["width"]) == (SAMPLE_SIZE,) * 2
    # the sample's rooms are of the kind it was trained on (a run from before the option: periodic)
    assert training["config"]["data"].get("texture", "periodic") == SAMPLE_PATTERN.value


@pytest.fixture(scope="module")
def held_out_scores(shipped):
    """(trained, fresh) error on the held-out sequence `OTHER_SEED`, 16 frames as the sample."""
    assert OTHER_SEED >= HELD_OUT_START and OTHER_SEED != SAMPLE_SEED
    seq = make_sequence(OTHER_SEED, SAMPLE_FRAMES, SAMPLE_SIZE, SAMPLE_SIZE, SAMPLE_MAX_STEP_DEG, SAMPLE_PATTERN)
    truth = _truth_of(seq)
    fresh = Model(init_params(shipped.config, 0), shipped.config, shipped.kind)
    out = []
    for m in (shipped, fresh):
        pred = _stream(m, seq.images)
        out.append(score(truth, pred["depth"], pred["world_points"], pred["extrinsic"]))
    print("trained", json.dumps(out[0]), "\nfresh", json.dumps(out[1]))
    return out


# better by a margin (10% of AbsRel, Acc and ATE, 0.05 of δ<1.25), fixed before the final model was scored
def test_the_shipped_model_beats_its_initialisation_in_depth_and_points(held_out_scores):
    trained, fresh = held_out_scores
    assert trained["depth"]["abs_rel"] < 0.9 * fresh["depth"]["abs_rel"]
    assert trained["depth"]["delta_125"] > fresh["depth"]["delta_125"] + 0.05
    assert trained["points"]["acc_m"] < 0.9 * fresh["points"]["acc_m"]


def test_the_shipped_model_beats_its_initialisation_in_camera_rotation(held_out_scores):
    trained, fresh = held_out_scores  # the random initialisation is worse than predicting no rotation
    assert trained["camera"]["rpe_rot_deg"] < 0.75 * fresh["camera"]["rpe_rot_deg"]


def test_the_shipped_model_beats_its_initialisation_in_camera_trajectory(held_out_scores):
    trained, fresh = held_out_scores
    assert trained["camera"]["ate_m"] < 0.9 * fresh["camera"]["ate_m"]


def test_the_sample_is_what_the_script_renders_from_a_held_out_seed():
    assert SAMPLE_SEED >= HELD_OUT_START
    images, seq = render_sample()
    files = list_images(DEMO_FRAMES)
    assert [os.path.basename(f) for f in files] == [f"frame_{i:03d}.png" for i in range(SAMPLE_FRAMES)]
    for f, img in zip(files, images):  # uint8 rounding of a float render may flip a level on another CPU
        diff = np.abs(np.asarray(Image.open(f).convert("RGB")).astype(int) - img.astype(int))
        assert diff.max() <= 1 and (diff > 0).mean() < 1e-3, (f, int(diff.max()), float((diff > 0).mean()))
    gt = load_ground_truth(GT_FILE)
    assert gt.meta["seed"] == SAMPLE_SEED and gt.meta["split"] == "held_out"
    assert gt.names == tuple(os.path.basename(f) for f in files)
    np.testing.assert_array_equal(gt.depth, np.where(seq.valid, seq.depth, 0.0).astype(np.float16))
    np.testing.assert_allclose(gt.extrinsic, seq.extrinsic, atol=1e-6)
    np.testing.assert_allclose(gt.intrinsic, seq.intrinsic, atol=1e-6)
    np.testing.assert_allclose(gt.world_points()[gt.valid], seq.world_points[seq.valid], atol=5e-3)  # fp16 depth
    assert sum(os.path.getsize(os.path.join(DEMO_FRAMES, f)) for f in os.listdir(DEMO_FRAMES)) < 700_000


def test_the_sample_script_renders_the_texture_and_camera_steps_it_is_told(tmp_path):
    assert sample_script.main(["frames", "--out", str(tmp_path), "--frames", "2", "--size", "32", "--texture",
                               "noise", "--max-step-deg", "20"]) == 0
    gt = load_ground_truth(str(tmp_path / FILE_NAME))
    assert gt.meta["texture"] == "noise" and gt.meta["max_step_deg"] == 20.0
    noise, seq = render_sample(SAMPLE_SEED, 2, 32, TexturePattern.NOISE, 20.0)
    periodic, _ = render_sample(SAMPLE_SEED, 2, 32, TexturePattern.PERIODIC, 20.0)
    wrote = np.stack([np.asarray(Image.open(f).convert("RGB")) for f in list_images(str(tmp_path))])
    assert np.abs(wrote.astype(int) - noise.astype(int)).max() <= 1
    assert np.abs(wrote.astype(int) - periodic.astype(int)).mean() > 5  # the texture is not the default's
    np.testing.assert_allclose(gt.extrinsic, seq.extrinsic, atol=1e-6)


def test_the_truth_itself_scores_zero_and_noise_scores_what_the_metrics_say():
    gt = load_ground_truth(GT_FILE)
    c2w = gt.camera_to_world
    to_cam0 = np.linalg.inv(c2w[0])  # the model's world is the first camera's frame, in its own unit
    s = 0.37
    pts = gt.world_points() @ to_cam0[:3, :3].T + to_cam0[:3, 3]
    ext = np.linalg.inv(to_cam0[None] @ c2w)[:, :3, :4]  # w2c in the camera-0 frame ...
    ext[:, :, 3] *= s  # ... and the model's unit
    exact = score(gt, s * gt.depth, np.nan_to_num(s * pts), ext)
    assert exact["depth"]["abs_rel"] < 1e-6 and exact["depth"]["delta_125"] == 1.0
    assert exact["camera"]["ate_m"] < 1e-4 and exact["camera"]["rpe_rot_deg"] < 1e-2
    assert exact["points"]["acc_m"] < 1e-4 and exact["points"]["comp_m"] < 1e-4
    still = score(gt, s * gt.depth, np.nan_to_num(s * pts), np.repeat(ext[:1], gt.frames, axis=0))  # no motion
    centres = c2w[:, :3, 3]
    no_motion = np.sqrt(np.mean(np.sum((centres - centres.mean(axis=0)) ** 2, axis=1)))
    assert still["camera"]["degenerate"] and still["camera"]["ate_m"] == pytest.approx(no_motion) and no_motion > 1.0
    assert exact["camera"]["ate_no_motion_m"] == pytest.approx(no_motion)
    rng = np.random.default_rng(0)
    noisy_depth = gt.depth * rng.uniform(0.8, 1.2, gt.depth.shape)
    noisy = score(gt, noisy_depth, np.nan_to_num(s * pts), ext)
    want = depth_metrics(noisy_depth, gt.depth, DEPTH_EVAL)
    assert noisy["depth"]["abs_rel"] == pytest.approx(want.abs_rel) and 0.05 < want.abs_rel < 0.15


def _run(*args, out) -> int:
    return main(["reconstruct", *map(str, args), "--out", str(out), "--no-progress"])


def test_ground_truth_file_with_stride_scores_the_frames_it_names(tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    for f in list_images(DEMO_FRAMES):
        shutil.copy(f, frames)
    truth = tmp_path / "truth.npz"
    shutil.copy(GT_FILE, truth)
    out = tmp_path / "out"
    assert _run(frames, "--ground-truth", truth, "--stride", "2", out=out) == 0
    printed = capsys.readouterr().out
    stats = json.loads((out / "stats.json").read_text())["ground_truth"]
    assert stats["frames"] == SAMPLE_FRAMES // 2 and stats["file"] == str(truth)
    got = [np.load(out / "frames" / f"{i:06d}.npz") for i in range(SAMPLE_FRAMES // 2)]
    gt = load_ground_truth(truth).select(range(0, SAMPLE_FRAMES, 2))
    depth = depth_metrics(np.stack([g["depth"] for g in got]), gt.depth, DEPTH_EVAL)
    pose = pose_metrics(gt.camera_to_world, camera_to_world(np.stack([g["extrinsic"] for g in got])))
    assert stats["depth"]["abs_rel"] == pytest.approx(depth.abs_rel)
    assert stats["depth"]["delta_125"] == pytest.approx(depth.delta_125)
    assert stats["camera"]["ate_m"] == pytest.approx(pose.ate)
    assert f"AbsRel {depth.abs_rel:.3f}" in printed and f"ATE {pose.ate:.3f} m" in printed
    # the scored cloud is the exported one: by default the depth maps unprojected with the predicted cameras
    cloud = np.stack([unproject_depth(g["depth"], g["extrinsic"], g["intrinsic"]) for g in got])
    points = score(gt, np.stack([g["depth"] for g in got]), cloud, np.stack([g["extrinsic"] for g in got]))["points"]
    assert stats["points"]["source"] == "depth" and stats["points"]["acc_m"] == pytest.approx(points["acc_m"])
    assert f"Acc {points['acc_m']:.3f} m" in printed and "(depth + camera, median-scaled + ICP" in printed


def _sample_copy(tmp_path, drop_last=False):
    d = tmp_path / "frames"
    shutil.copytree(DEMO_FRAMES, d)
    if drop_last:
        os.remove(list_images(d)[-1])
    return d


def _edited_truth(tmp_path, **changes):
    gt = dict(np.load(GT_FILE))
    gt.update(changes)
    for k in [k for k, v in changes.items() if v is None]:
        del gt[k]
    path = tmp_path / "gt.npz"
    np.savez(path, **gt)
    return path


@pytest.mark.parametrize("case, expect", [
    ("auto_count", r"ground_truth.npz has 16 frames but the input has 15 \(before --start"),
    ("count", r"gt.npz has 15 frames but the input has 16"),
    ("names", r"input frame 0 is frame_000.png, the ground truth's is other_000.png"),
    ("size", r"gt.npz is for 56x56 frames, but the model sees these at 112x112"),
    ("missing", r"gt.npz lacks intrinsic"),
    ("inverse", r"camera_to_world is not the inverse of extrinsic"),
    ("not_npz", r"cannot read ground truth .*gt.npz"),
    ("absent", r"ground truth not found: .*nowhere.npz"),
    ("both", r"--ground-truth and --no-ground-truth exclude each other"),
])
def test_ground_truth_that_does_not_match_the_frames_is_refused_up_front(tmp_path, capsys, case, expect):
    gt = dict(np.load(GT_FILE))
    frames, args = DEMO_FRAMES, []
    if case == "auto_count":
        frames = _sample_copy(tmp_path, drop_last=True)
    elif case == "count":
        args = ["--ground-truth", _edited_truth(tmp_path, **{k: gt[k][:15] for k in
                                                             ("depth", "intrinsic", "extrinsic", "camera_to_world",
                                                              "names")})]
    elif case == "names":
        args = ["--ground-truth", _edited_truth(tmp_path, names=np.char.replace(gt["names"], "frame", "other"))]
    elif case == "size":
        args = ["--ground-truth", _edited_truth(tmp_path, depth=gt["depth"][:, :56, :56])]
    elif case == "missing":
        args = ["--ground-truth", _edited_truth(tmp_path, intrinsic=None)]
    elif case == "inverse":
        args = ["--ground-truth", _edited_truth(tmp_path, extrinsic=gt["extrinsic"][::-1])]
    elif case == "not_npz":
        (tmp_path / "gt.npz").write_text("depth,intrinsic\n")
        args = ["--ground-truth", tmp_path / "gt.npz"]
    elif case == "absent":
        args = ["--ground-truth", tmp_path / "nowhere.npz"]
    else:
        args = ["--ground-truth", GT_FILE, "--no-ground-truth"]
    out = tmp_path / "out"
    before = sorted(os.listdir(tmp_path))
    assert _run(frames, *args, out=out) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert re.search(expect, err), err
    assert sorted(os.listdir(tmp_path)) == before  # nothing written


def test_no_ground_truth_skips_the_samples_truth(tmp_path, capsys):
    assert _run(DEMO_FRAMES, "--no-ground-truth", "--max-frames", "4", out=tmp_path / "out") == 0
    assert "ground_truth" not in json.loads((tmp_path / "out" / "stats.json").read_text())
    assert "error against the ground truth" not in capsys.readouterr().out


def test_save_ground_truth_checks_what_it_writes(tmp_path):
    with pytest.raises(ValueError, match=r"intrinsic must be \[2, 3, 3\]"):
        save_ground_truth(tmp_path / "x.npz", np.ones((2, 4, 4)), np.ones((3, 3, 3)), np.zeros((2, 3, 4)))
    assert not (tmp_path / "x.npz").exists()
