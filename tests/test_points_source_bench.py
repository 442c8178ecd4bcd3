"""bench/points_source.py: the depth branch's cloud is the depth unprojected with the camera (it reproduces the
ground truth's world points from the true depth and camera), an unusable focal length is refused, and a perfect
prediction scores ~0 for both clouds."""
from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from stac_jax.eval.synthetic.training import HELD_OUT_START, make_sequence

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "bench"))
import heldout_quality as hq  # noqa: E402
import points_source as ps  # noqa: E402


@pytest.fixture(scope="module")
def perfect():
    seq = make_sequence(HELD_OUT_START + 7, 3, 56, 56)
    truth = hq._truth(seq)
    c2w = truth.camera_to_world
    to_cam0 = np.linalg.inv(c2w[0])  # the model's world is the first camera's frame
    points = np.nan_to_num(truth.world_points() @ to_cam0[:3, :3].T + to_cam0[:3, 3])
    extrinsic = np.linalg.inv(to_cam0[None] @ c2w)[:, :3, :4]
    pred = {"depth": truth.depth.astype(np.float32), "world_points": points.astype(np.float32),
            "extrinsic": extrinsic.astype(np.float32), "intrinsic": seq.intrinsic.astype(np.float32)}
    return truth, pred, points


def test_depth_branch_reproduces_the_true_world_points(perfect):
    truth, pred, points = perfect
    valid = truth.depth > 0
    np.testing.assert_allclose(ps.depth_points(pred)[valid], points[valid], atol=1e-4)


def test_a_perfect_prediction_scores_zero_for_both_clouds(perfect):
    truth, pred, _ = perfect
    for name, err in ps.score_both(truth, pred).items():
        assert err["acc_m"] < 1e-3 and err["comp_m"] < 1e-3, name


def test_an_unusable_focal_length_is_refused(perfect):
    _, pred, _ = perfect
    bad = dict(pred, intrinsic=pred["intrinsic"].copy())
    bad["intrinsic"][1, 1, 1] = np.inf
    with pytest.raises(ValueError, match="focal length"):
        ps.depth_points(bad)
