"""Randomised synthetic training sequences: deterministic per seed, varied across seeds, exact ground truth,
a held-out split; the VGGT normalisation and pose encoding of `stac_jax.train.data`."""
import dataclasses

import numpy as np
import pytest

from stac_jax.eval.synthetic import Scene, SceneConfig
from stac_jax.eval.synthetic.training import HELD_OUT_START, Split, make_sequence, split_of, split_seed
from stac_jax.model.geometry import pose_encoding_to_extri_intri, unproject_depth as unproject
from stac_jax.train.data import (DATA_SEEDS, SEQUENCES_PER_SEED, DataConfig, DataWalk, extri_intri_to_pose_encoding,
                                  make_batch, normalise, sequence_seed)

S, HH, WW = 5, 28, 42


def test_same_seed_same_sequence_other_seed_other_scene():
    a, b, c = make_sequence(3, S, HH, WW), make_sequence(3, S, HH, WW), make_sequence(4, S, HH, WW)
    for name in ("images", "depth", "world_points", "extrinsic", "intrinsic"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert np.abs(a.images - c.images).mean() > 0.05
    assert not np.allclose(a.extrinsic, c.extrinsic)
    assert a.images.shape == (S, HH, WW, 3) and a.images.dtype == np.float32
    assert 0.0 <= a.images.min() and a.images.max() <= 1.0 and a.images.std() > 0.05


@pytest.mark.parametrize("seed", [0, HELD_OUT_START + 11])
def test_ground_truth_is_exact(seed):
    seq = make_sequence(seed, S, HH, WW)
    assert seq.valid.all()
    for i in range(S):  # depth + K + extrinsic unproject to the world points
        pts = unproject(seq.depth[i], seq.extrinsic[i], seq.intrinsic[i])
        np.testing.assert_allclose(pts, seq.world_points[i], atol=2e-4)
    k = seq.intrinsic[0]
    assert k[0, 2] == WW / 2 and k[1, 2] == HH / 2 and k[0, 0] == k[1, 1]


def test_textures_vary_and_the_default_texture_is_unchanged():
    # a SceneConfig without a texture renders exactly as before the texture became a field
    scene = Scene(SceneConfig(seed=2))
    pts = np.array([[0.3, -1.2, 0.7], [2.0, 1.0, 2.5]])
    tex = scene.config.texture
    assert (tex.checker, tex.wave, tex.fine, tex.weights) == (0.25, 9.0, (23.0, 17.0, 29.0), (0.45, 0.3, 0.15, 0.1))
    q = np.floor((pts + 0.1) / 0.25).astype(np.int64)
    checker = (q.sum(axis=1) & 1).astype(np.float64)
    wave = 0.5 + 0.5 * np.sin(np.einsum("ni,ni->n", pts, scene._pattern_dirs[[0, 1]]) * 9.0)
    fine = 0.5 + 0.5 * np.sin(pts[:, 0] * 23.0 + pts[:, 1] * 17.0 + pts[:, 2] * 29.0)
    want = np.clip(scene.colours[[0, 1]] * (0.45 + 0.3 * checker + 0.15 * wave + 0.1 * fine)[:, None], 0, 1)
    np.testing.assert_allclose(scene.shade(pts, np.array([0, 1])), want)


def test_splits_are_disjoint_seed_ranges():
    assert split_seed(Split.TRAIN, 5) == 5 and split_seed(Split.HELD_OUT, 5) == HELD_OUT_START + 5
    assert split_of(HELD_OUT_START - 1) is Split.TRAIN and split_of(HELD_OUT_START) is Split.HELD_OUT
    cfg = DataConfig(batch=3, frames=2, height=28, width=28, seed=7)
    train_seeds = {sequence_seed(cfg, step, slot) for step in range(50) for slot in range(3)}
    assert len(train_seeds) == 150 and max(train_seeds) < HELD_OUT_START
    assert min(sequence_seed(cfg, s, 0, Split.HELD_OUT) for s in range(50)) >= HELD_OUT_START
    with pytest.raises(ValueError, match="seed"):
        make_sequence(-1, 2, 28, 28)


def test_each_data_seed_walks_its_own_block_of_rooms():
    """Pieces of a chain given different data seeds train on different rooms (the walk used to be shifted by
    the seed, so seeds 0-8 shared all but a few of their rooms); seed 0's walk is the one it always was."""
    def seeds(seed, steps=3000, batch=1):
        cfg = DataConfig(batch=batch, frames=2, height=28, width=28, seed=seed)
        return {sequence_seed(cfg, step, slot) for step in range(steps) for slot in range(batch)}
    assert seeds(0, 5) == {0, 1, 2, 3, 4}
    walks = [seeds(s) for s in (0, 1, 2, DATA_SEEDS - 1)]
    assert all(len(w) == 3000 for w in walks)
    assert all(not (a & b) for i, a in enumerate(walks) for b in walks[i + 1:])
    assert max(walks[-1]) < HELD_OUT_START
    cfg = DataConfig(batch=2, frames=2, height=28, width=28, seed=1)  # a walk wraps inside its own block
    assert sequence_seed(cfg, SEQUENCES_PER_SEED // 2, 0) == sequence_seed(cfg, 0, 0) == SEQUENCES_PER_SEED
    for bad in (-1, DATA_SEEDS):
        with pytest.raises(ValueError, match="data seed must be in"):
            DataConfig(seed=bad)


def test_the_shifted_walk_of_earlier_runs_is_kept_and_a_run_config_without_a_walk_reads_as_it():
    """Runs before session 22 walked one shared order from `seed` on; their train_config.json has no walk, so
    it reads as SHIFTED: they rerun and resume on their own rooms, and a BLOCKS run cannot resume in them."""
    from stac_jax.train.loop import TrainConfig
    old = DataConfig(batch=2, frames=2, height=28, width=28, seed=3, walk="shifted")
    assert old.walk is DataWalk.SHIFTED
    assert [sequence_seed(old, step, slot) for step in range(3) for slot in range(2)] == [3, 4, 5, 6, 7, 8]
    assert sequence_seed(DataConfig(seed=25, walk=DataWalk.SHIFTED), 0, 0) == 25  # any seed >= 0, as it was
    new = TrainConfig(data=DataConfig(frames=2, height=28, width=28, seed=3))
    saved = new.to_dict()
    assert saved["data"]["walk"] == "blocks" and TrainConfig.from_dict(saved) == new
    del saved["data"]["walk"]
    before = TrainConfig.from_dict(saved)
    assert before.data.walk is DataWalk.SHIFTED and before != new  # so `--resume` refuses the other walk
    with pytest.raises(ValueError, match="data seed must be >= 0"):
        DataConfig(seed=-1, walk="shifted")


def test_normalisation_first_camera_identity_mean_distance_one():
    seq = make_sequence(9, S, HH, WW)
    depth, pts, extr, scale = normalise(seq)
    np.testing.assert_allclose(extr[0], np.eye(3, 4), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(pts[0], axis=-1).mean(), 1.0, rtol=1e-5)  # the first frame's
    _, pts_all, _, scale_all = normalise(seq, "all")  # VGGT's: every frame's points
    np.testing.assert_allclose(np.linalg.norm(pts_all, axis=-1).mean(), 1.0, rtol=1e-5)
    assert abs(scale_all / scale - 1) > 1e-3
    with pytest.raises(ValueError, match="scale_from"):
        normalise(seq, "last")
    np.testing.assert_allclose(depth, seq.depth / scale, rtol=1e-6)
    for i in range(S):  # normalised depth + cameras still unproject to the normalised points
        np.testing.assert_allclose(unproject(depth[i], extr[i], seq.intrinsic[i]), pts[i], atol=1e-4)
    # the pose encoding decodes (with the model's decoder) back to the normalised cameras
    enc = extri_intri_to_pose_encoding(extr, seq.intrinsic, (HH, WW))
    e, k = pose_encoding_to_extri_intri(enc, (HH, WW))
    np.testing.assert_allclose(np.asarray(e), extr, atol=1e-5)
    np.testing.assert_allclose(np.asarray(k), seq.intrinsic, rtol=1e-5)
    batch = make_batch(DataConfig(batch=2, frames=S, height=HH, width=WW), 3)
    assert batch.images.shape == (2, S, HH, WW, 3) and batch.pose_enc.shape == (2, S, 9)


def test_camera_paths_range_from_short_arcs_to_closed_loops():
    swept = []
    for seed in range(40):
        seq = make_sequence(seed, 8, 14, 14)
        centres = -np.einsum("sji,sj->si", seq.extrinsic[:, :, :3], seq.extrinsic[:, :, 3])  # -R^T t
        polar = np.unwrap(np.arctan2(centres[:, 1], centres[:, 0]))
        steps = np.abs(np.diff(polar))
        assert steps.min() > np.deg2rad(0.5) and steps.max() < np.deg2rad(90)
        swept.append(abs(polar[-1] - polar[0]))
    # video-like arcs, and loops whose last view comes back to within ~70° of the first (a revisit)
    assert min(swept) < np.pi / 2 and max(swept) > 1.6 * np.pi


def test_normalised_targets_are_causal():
    # a frame-causal model predicts frame i from frames <= i: its targets must not depend on later frames
    seq = make_sequence(12, S, HH, WW)
    for k in (1, 3):
        head = dataclasses.replace(seq, **{f: getattr(seq, f)[:k] for f in
                                           ("images", "depth", "world_points", "valid", "extrinsic", "intrinsic")})
        for whole, part in zip(normalise(seq)[:3], normalise(head)[:3]):
            np.testing.assert_array_equal(whole[:k], part)


def test_max_step_narrows_the_camera_steps_and_keeps_the_scene():
    for seed in range(6):
        wide, narrow = make_sequence(seed, 4, 14, 14), make_sequence(seed, 4, 14, 14, max_step_deg=10.0)
        np.testing.assert_array_equal(wide.images[0], narrow.images[0])  # same room, same first view
        centres = -np.einsum("sji,sj->si", narrow.extrinsic[:, :, :3], narrow.extrinsic[:, :, 3])
        polar = np.unwrap(np.arctan2(centres[:, 1], centres[:, 0]))
        assert np.abs(np.diff(polar)).max() < np.deg2rad(10.0 * 1.6)  # ellipse: polar angle != path parameter
    assert make_sequence(0, 3, 14, 14, max_step_deg=60.0).extrinsic.tolist() == make_sequence(0, 3, 14, 14).extrinsic.tolist()
    with pytest.raises(ValueError, match="max_step_deg"):
        make_sequence(0, 3, 14, 14, max_step_deg=90.0)


def _noise_reference(point, cell, key):
    """One point's value noise the plain way: the 8 lattice corners, smoothstep weights, a weighted sum."""
    from stac_jax.eval.synthetic.scene import lattice_hash

    scaled = np.asarray(point, np.float32) / np.float32(cell)
    base = np.floor(scaled)
    frac = scaled - base
    weight = frac * frac * (3 - 2 * frac)
    total = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                corner = (base + np.array([dx, dy, dz])).astype(np.int64)[None]
                w = [weight[a] if d else 1 - weight[a] for a, d in enumerate((dx, dy, dz))]
                total += w[0] * w[1] * w[2] * float(lattice_hash(corner, key)[0])
    return total


def test_value_noise_equals_a_per_point_trilinear_blend_of_lattice_values():
    from stac_jax.eval.synthetic.scene import value_noise

    rng = np.random.default_rng(0)
    pts = rng.uniform(-4, 4, (40, 3))
    for cell, key in ((0.8, 0), (0.05, 7)):
        want = [_noise_reference(p, cell, key) for p in pts]
        np.testing.assert_allclose(value_noise(pts, cell, key), want, rtol=1e-5, atol=1e-6)
    lattice = np.array([[1.0, -2.0, 3.0], [0.0, 0.0, 0.0]]) * 0.1  # on lattice points it is the lattice value
    from stac_jax.eval.synthetic.scene import lattice_hash

    np.testing.assert_allclose(value_noise(lattice, 0.1, 3), lattice_hash(np.array([[1, -2, 3], [0, 0, 0]]), 3),
                               atol=1e-6)
    assert not np.allclose(value_noise(pts, 0.2, 1), value_noise(pts, 0.2, 2))  # the key changes the pattern


def test_noise_texture_does_not_repeat_where_the_checker_does():
    from stac_jax.eval.synthetic.scene import Texture, TexturePattern

    # points on a wall and the same points shifted by two checker cells along it: the periodic pattern's
    # checker repeats exactly there; the noise does not repeat at any of these shifts
    rng = np.random.default_rng(1)
    pts = np.stack([np.full(400, -1.9), rng.uniform(-1.5, 1.5, 400), rng.uniform(0.2, 2.2, 400)], axis=1)
    surf = np.zeros(400, np.int32)
    noise = Scene(SceneConfig(seed=5, room_half=(2.0, 2.0),
                              texture=Texture(pattern=TexturePattern.NOISE, noise_seed=5)))
    base = noise.shade(pts, surf)
    assert base.std(axis=0).min() > 0.03  # varied over the wall
    for shift in (0.05, 0.5, 2 * 0.25, 1.0, 2.0):
        moved = noise.shade(pts + np.array([0.0, shift, 0.0]), surf)
        assert np.abs(moved - base).mean() > 0.02, shift
    np.testing.assert_array_equal(noise.shade(pts, surf), base)  # a function of the point: every view agrees
    periodic = Scene(SceneConfig(seed=5, room_half=(2.0, 2.0), texture=Texture(checker=0.25, weights=(0.5, 0.5, 0, 0))))
    np.testing.assert_allclose(periodic.shade(pts + np.array([0.0, 0.5, 0.0]), surf), periodic.shade(pts, surf))


def test_noise_pattern_keeps_the_room_path_and_ground_truth_and_rejects_unknown_patterns():
    from stac_jax.eval.synthetic.scene import Texture, TexturePattern

    periodic, noise = make_sequence(9, 3, 28, 28), make_sequence(9, 3, 28, 28, pattern=TexturePattern.NOISE)
    for name in ("depth", "world_points", "valid", "extrinsic", "intrinsic"):
        np.testing.assert_array_equal(getattr(periodic, name), getattr(noise, name))
    assert np.abs(periodic.images - noise.images).mean() > 0.05
    np.testing.assert_array_equal(make_sequence(9, 3, 28, 28, pattern=TexturePattern.PERIODIC).images,
                                  periodic.images)  # the default is the periodic texture, bit for bit
    cfg = DataConfig(frames=2, height=28, width=28, texture="noise")
    assert cfg.texture is TexturePattern.NOISE
    np.testing.assert_array_equal(make_batch(cfg, 0).images[0], make_sequence(
        sequence_seed(cfg, 0, 0), 2, 28, 28, pattern=TexturePattern.NOISE).images)
    with pytest.raises(ValueError, match="TexturePattern 'marble'"):
        DataConfig(texture="marble")
    with pytest.raises(TypeError, match="TexturePattern"):
        Texture(pattern="noise")
