"""`stac-jax reconstruct` on the bundled sample frames and tiny model: outputs, cache option, refusals.

Two model runs only (full, then window:3 with --force into the same directory): each new stream shape/policy
costs a compile.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from stac_jax.cli import DEMO_FRAMES, main
from stac_jax.io import read_ply

FRAMES = 8
H, W = 56, 70


def _reconstruct(*args) -> int:
    return main(["reconstruct", *map(str, args), "--no-progress"])


def _check_outputs(out):
    assert sorted(p.name for p in out.iterdir()) == ["depth", "points.ply", "stats.json", "trajectory.txt"]
    pts, cols = read_ply(out / "points.ply")
    assert len(pts) > 0 and pts.shape[1] == 3 and np.all(np.isfinite(pts))
    assert cols is not None and cols.shape == pts.shape and cols.dtype == np.uint8
    rows = [line.split() for line in (out / "trajectory.txt").read_text().splitlines()]
    assert len(rows) == FRAMES and all(len(r) == 8 for r in rows)
    traj = np.array(rows, np.float64)
    np.testing.assert_array_equal(traj[:, 0], np.arange(FRAMES))
    assert np.all(np.isfinite(traj))
    np.testing.assert_allclose(np.linalg.norm(traj[:, 4:], axis=1), 1.0, atol=1e-6)
    depth_files = sorted(p.name for p in (out / "depth").iterdir())
    assert depth_files == [f"{i:06d}.npy" for i in range(FRAMES)]
    depths = np.stack([np.load(out / "depth" / f) for f in depth_files])
    assert depths.shape == (FRAMES, H, W) and depths.dtype == np.float32 and np.all(np.isfinite(depths))
    stats = json.loads((out / "stats.json").read_text())
    assert stats["frames"] == FRAMES and stats["points_written"] == len(pts)
    assert stats["chunk_size"] == 1 and stats["fps"] > 0
    return traj, depths, stats


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "out"
    assert _reconstruct("--out", out) == 0
    return out, _check_outputs(out)


def test_reconstruct_defaults_write_every_output(full_run, capsys):
    _, (traj, _, stats) = full_run
    assert stats["cache"] == "full" and stats["images_dir"] == DEMO_FRAMES
    assert stats["last_step"]["kv_bytes"] > 0
    assert stats["last_step"]["kv_bytes"] == stats["last_step"]["kv_bytes_allocated"]  # 8 of 8 frames cached
    assert np.all(traj[:, 7] >= 0)  # qw >= 0


def test_non_empty_out_is_refused_unless_force_then_window_cache(full_run, capsys):
    out, (_, full_depths, _) = full_run
    before = (out / "stats.json").read_text()
    assert _reconstruct("--out", out) == 2
    err = capsys.readouterr().err
    assert "not empty" in err and "--force" in err
    assert (out / "stats.json").read_text() == before
    assert _reconstruct("--out", out, "--cache", "window:3", "--force") == 0
    assert "wrote" in capsys.readouterr().out
    _, depths, stats = _check_outputs(out)
    assert stats["cache"] == "window"
    # frame 0 plus the last 3 frames: identical to the full cache up to frame 3, different afterwards
    np.testing.assert_allclose(depths[:4], full_depths[:4], rtol=1e-5, atol=1e-5)
    assert np.abs(depths[7] - full_depths[7]).max() > 1e-4


def test_missing_images_dir_exits_2(tmp_path, capsys):
    assert _reconstruct(tmp_path / "no_such_dir", "--out", tmp_path / "out") == 2
    assert "not a directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert _reconstruct(tmp_path / "empty", "--out", tmp_path / "out") == 2
    assert "no images" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_bad_checkpoint_and_cache_exit_2(tmp_path, capsys):
    assert _reconstruct("--out", tmp_path / "out", "--checkpoint", tmp_path / "nowhere") == 2
    assert "checkpoint directory not found" in capsys.readouterr().err
    assert _reconstruct("--out", tmp_path / "out", "--cache", "lru") == 2
    assert "unknown cache spec 'lru'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
