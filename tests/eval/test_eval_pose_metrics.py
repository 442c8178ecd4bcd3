"""ATE / RPE (eval-protocol §2.3): zero on GT, invariance to Sim(3), constructed errors, and equality
with evo's own `main_ape.ape` / `main_rpe.rpe` on random trajectories."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stac_jax.eval.pose_metrics import (PoseBackend, Sim3, apply_sim3, pose_metrics,
                                        pose_metrics_evo, umeyama)


def random_trajectory(rng, n, step=0.1):
    """A smooth-ish random walk of c2w poses [n, 4, 4]."""
    out = np.tile(np.eye(4), (n, 1, 1))
    rot = Rotation.random(random_state=int(rng.integers(1 << 30)))
    pos = rng.normal(size=3)
    for i in range(n):
        rot = rot * Rotation.from_rotvec(rng.normal(scale=0.05, size=3))
        pos = pos + rng.normal(scale=step, size=3)
        out[i, :3, :3], out[i, :3, 3] = rot.as_matrix(), pos
    return out


def reference_umeyama(x, y):
    """Readable Umeyama (1991) written out with explicit loops, for the test."""
    n = len(x)
    mx = sum(x) / n
    my = sum(y) / n
    var = sum(float(np.dot(a - mx, a - mx)) for a in x) / n
    cov = sum(np.outer(b - my, a - mx) for a, b in zip(x, y)) / n
    u, d, vt = np.linalg.svd(cov)
    s = np.diag([1.0, 1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt))])
    r = u @ s @ vt
    c = float(np.sum(d * np.diag(s)) / var)
    return r, my - c * r @ mx, c


def sim3_matrix(scale, rot, trans):
    return Sim3(rot, np.asarray(trans, dtype=np.float64), scale)


def test_umeyama_matches_reference_and_recovers_known_sim3():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 3))
    rot = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix()
    y = 2.5 * x @ rot.T + [1.0, -2.0, 0.5]
    s3 = umeyama(x, y)
    np.testing.assert_allclose(s3.rotation, rot, atol=1e-12)
    np.testing.assert_allclose(s3.translation, [1.0, -2.0, 0.5], atol=1e-12)
    assert s3.scale == pytest.approx(2.5, abs=1e-12)
    y_noisy = y + rng.normal(scale=0.1, size=y.shape)
    ours = umeyama(x, y_noisy)
    r, t, c = reference_umeyama(list(x), list(y_noisy))
    np.testing.assert_allclose(ours.rotation, r, atol=1e-12)
    np.testing.assert_allclose(ours.translation, t, atol=1e-12)
    assert ours.scale == pytest.approx(c, rel=1e-12)


def test_umeyama_handles_reflection_and_rejects_degenerate():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(20, 3))
    y = x * [1, 1, -1]  # a mirror image: the best *rotation* is not the identity
    s3 = umeyama(x, y)
    assert np.linalg.det(s3.rotation) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="degenerate"):
        umeyama(np.zeros((5, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="equal shape"):
        umeyama(np.zeros((5, 3)), np.zeros((4, 3)))


def test_gt_as_prediction_gives_zero():
    gt = random_trajectory(np.random.default_rng(2), 30)
    m = pose_metrics(gt, gt)
    assert m.ate == pytest.approx(0.0, abs=1e-9)
    assert m.rpe_trans == pytest.approx(0.0, abs=1e-9)
    assert m.rpe_rot == pytest.approx(0.0, abs=1e-5)


def test_known_sim3_of_gt_is_aligned_away():
    gt = random_trajectory(np.random.default_rng(3), 40)
    rot = Rotation.from_rotvec([0.5, 1.0, -0.3]).as_matrix()
    # predictions live in another frame with another scale: the inverse map aligns them back
    pred = apply_sim3(sim3_matrix(0.37, rot, [3.0, -1.0, 2.0]), gt)
    for backend in PoseBackend:
        m = pose_metrics(gt, pred, backend=backend)
        assert m.ate == pytest.approx(0.0, abs=1e-9)
        assert m.rpe_trans == pytest.approx(0.0, abs=1e-9)
        assert m.rpe_rot == pytest.approx(0.0, abs=1e-5)
    # without alignment the ATE would be large: the metric is not trivially zero
    assert np.sqrt(np.mean(np.sum((pred[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))) > 1.0


def test_single_rotation_error_gives_expected_rpe_rot():
    gt = random_trajectory(np.random.default_rng(4), 21)
    pred = gt.copy()
    angle = 4.0  # degrees, about the camera's own z axis at frame k
    k = 10
    pred[k, :3, :3] = gt[k, :3, :3] @ Rotation.from_euler("z", angle, degrees=True).as_matrix()
    m = pose_metrics(gt, pred)
    assert m.ate == pytest.approx(0.0, abs=1e-9)  # positions are untouched
    # pairs (k-1, k) and (k, k+1) each carry exactly `angle`; the other 18 pairs carry 0
    assert m.rpe_rot == pytest.approx(angle * np.sqrt(2 / 20), rel=1e-9)


def test_translation_noise_ate_matches_direct_rmse_after_alignment():
    rng = np.random.default_rng(5)
    gt = random_trajectory(rng, 50, step=0.3)
    pred = gt.copy()
    pred[:, :3, 3] += rng.normal(scale=0.02, size=(50, 3))
    m = pose_metrics(gt, pred)
    s3 = umeyama(pred[:, :3, 3], gt[:, :3, 3])
    aligned = s3.scale * pred[:, :3, 3] @ s3.rotation.T + s3.translation
    expected = np.sqrt(np.mean(np.sum((aligned - gt[:, :3, 3]) ** 2, axis=1)))
    assert m.ate == pytest.approx(expected, rel=1e-12)
    assert 0.005 < m.ate < 0.05


@pytest.mark.parametrize("seed", range(6))
def test_numpy_backend_equals_evo_on_random_trajectories(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(5, 60))
    gt = random_trajectory(rng, n)
    pred = random_trajectory(rng, n) if seed % 2 else apply_sim3(
        sim3_matrix(rng.uniform(0.2, 3), Rotation.random(random_state=seed).as_matrix(),
                    rng.normal(size=3)), gt)
    pred[:, :3, 3] += rng.normal(scale=0.05, size=(n, 3))
    ours = pose_metrics(gt, pred, backend=PoseBackend.NUMPY)
    ref = pose_metrics_evo(gt, pred)
    assert ours.ate == pytest.approx(ref.ate, rel=1e-9, abs=1e-12)
    assert ours.rpe_trans == pytest.approx(ref.rpe_trans, rel=1e-9, abs=1e-12)
    assert ours.rpe_rot == pytest.approx(ref.rpe_rot, rel=1e-7, abs=1e-6)


def test_bad_input_errors():
    gt = random_trajectory(np.random.default_rng(6), 10)
    with pytest.raises(ValueError, match="10 poses but the prediction has 9"):
        pose_metrics(gt, gt[:9])
    with pytest.raises(ValueError, match="at least 3"):
        pose_metrics(gt[:2], gt[:2])
    bad = gt.copy()
    bad[3, 0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        pose_metrics(gt, bad)
    with pytest.raises(TypeError, match="PoseBackend"):
        pose_metrics(gt, gt, backend="evo")
    with pytest.raises(ValueError, match="delta"):
        pose_metrics(gt, gt, delta=0)
