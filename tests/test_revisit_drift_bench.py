"""bench/revisit_drift.py: the revisit distances and the within-radius fraction, against numbers worked out by hand;
its refusals; one short stream end to end."""
from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "bench"))

import revisit_drift as rd  # noqa: E402

import stac_jax  # noqa: E402
from stac_jax.config import CacheConfig, StacOptions  # noqa: E402
from stac_jax.eval.synthetic.scene import TexturePattern  # noqa: E402


def test_a_self_consistent_model_has_no_drift_and_every_voxel_in_reach():
    rng = np.random.default_rng(0)
    loop = rng.uniform(-1, 1, (5, 7, 3))
    points = np.concatenate([loop, loop, loop])  # period 5
    s = rd.pair_stats(points, np.ones(points.shape[:2], bool), 5, 0.05, 2)
    assert s.pairs == 2 * 5 * 7 and s.median == 0.0 and s.within_radius == 1.0


def test_distances_and_reach_by_hand():
    # voxel 0.1, radius 2: a move of 0.25 along x crosses 2 or 3 cells depending on where it starts
    before = np.array([[[0.01, 0, 0], [0.05, 0, 0], [0.0, 0.0, 0.0], [0.3, 0.3, 0.3]]])
    moved = before + np.array([[[0.25, 0, 0], [0.25, 0, 0], [0.0, -0.05, 0.0], [0.0, 0.0, 0.0]]])
    points = np.concatenate([before, moved])  # [2, 4, 3]
    ok = np.array([[True, True, True, False], [True, True, True, True]])
    s = rd.pair_stats(points, ok, 1, 0.1, 2)
    # pairs: 0.01 -> 0.26 (cells 0 -> 2: in reach), 0.05 -> 0.30 (0 -> 3, or 2 by rounding: the float says),
    # 0.0 -> -0.05 in y (cells 0 -> -1: in reach); the fourth is not ok in the first frame
    cells = np.floor(moved[0, 1, 0] / 0.1) - np.floor(before[0, 1, 0] / 0.1)
    assert s.pairs == 3
    assert s.median == pytest.approx(0.25) and s.p25 == pytest.approx(0.15) and s.p75 == pytest.approx(0.25)
    assert s.median_voxels == pytest.approx(2.5)
    assert s.within_radius == pytest.approx((2 + (cells <= 2)) / 3)


def test_no_pairs_gives_nan_not_a_number_made_up():
    points = np.zeros((3, 2, 3))
    s = rd.pair_stats(points, np.zeros((3, 2), bool), 1, 0.05, 2)
    assert s.pairs == 0 and np.isnan(s.median) and np.isnan(s.within_radius)


@pytest.mark.parametrize("shape_points,shape_ok,lag", [((4, 3), (4,), 1), ((4, 2, 3), (4, 3), 1),
                                                       ((4, 2, 3), (4, 2), 4), ((4, 2, 3), (4, 2), 0)])
def test_bad_shapes_and_lags_are_refused(shape_points, shape_ok, lag):
    with pytest.raises(ValueError):
        rd.pair_stats(np.zeros(shape_points), np.ones(shape_ok, bool), lag, 0.05, 2)


def test_the_period_must_be_whole():
    assert rd.period_of(300, 3.0) == 100
    with pytest.raises(ValueError, match="whole"):
        rd.period_of(300, 2.5 * 1.1)
    with pytest.raises(ValueError, match="whole"):
        rd.period_of(10, 1.0)


def test_a_period_that_is_not_whole_is_refused_by_the_parser(capsys):
    with pytest.raises(SystemExit) as exit_info:
        rd.parse_args(["--frames", "300", "--loops", "2.75"])
    assert exit_info.value.code == 2 and "whole number of frames" in capsys.readouterr().err


def test_unknown_policy_is_refused():
    with pytest.raises(SystemExit, match="unknown"):
        rd.parse_args(["--policies", "stac,nope"])


def test_one_short_stream_end_to_end(tmp_path):
    out = tmp_path / "drift.json"
    res = rd.main(["--frames", "8", "--loops", "2", "--scenes", "1", "--height", "56", "--width", "56",
                   "--policies", "stac,window8", "--out", str(out)])
    saved = json.load(open(out))
    assert saved["config"]["period"] == 4 and set(saved["runs"]) == {"stac", "window8"}
    for name in ("stac", "window8"):
        (run,) = res["runs"][name]
        lag = run["all_lag4"]
        assert lag["pairs"] == 4 * 16 and np.isfinite(lag["median"]) and 0.0 <= lag["within_radius"] <= 1.0
        assert 0.0 <= run["gate_pass"] <= 1.0
        assert res["summary"][name]["all_lag4"]["median"] == pytest.approx(lag["median"])
    # the gate pass of the window policy (the whole 8-frame stream fits its window) against the shipped model's own
    # confidences from a plain full-cache stream, sampled at the patch centres by hand
    model = stac_jax.load(saved["config"]["checkpoint"])
    stream = rd.qvm.make_long_stream(saved["config"]["scene_seed"], 8, 56, 56, 2.0,
                                     TexturePattern(saved["config"]["texture"]))
    conf = np.stack([np.asarray(r.world_points_conf, np.float64).reshape(56, 56)
                     for r in stac_jax.stream(stream.frames, model, cache=CacheConfig.full())])
    patch, c0 = model.config.patch_size, (model.config.patch_size - 1) // 2
    patch_conf = np.mean([conf[:, c0 + dy::patch, c0 + dx::patch] for dy in (0, 1) for dx in (0, 1)], axis=0)
    expected = float((patch_conf > StacOptions().conf_threshold).mean())
    assert 0.0 < expected < 1.0  # the gate separates patches here, so the check can fail
    assert res["runs"]["window8"][0]["gate_pass"] == pytest.approx(expected, abs=1e-9)
