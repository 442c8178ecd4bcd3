"""The synthetic room: consistent depth / points / surfaces, looping camera paths of any length."""
import numpy as np
import pytest

from stac_jax.eval.geometry import invert_se3, look_at, transform_points
from stac_jax.eval.synthetic import Scene, SceneConfig, loop_path, write_dataset
from stac_jax.eval.datasets import DatasetName

K = np.array([[60.0, 0, 40], [0, 60.0, 30], [0, 0, 1]])


@pytest.mark.parametrize("seed", [0, 3, 7])
def test_render_is_geometrically_consistent(seed):
    config = SceneConfig(seed=seed)
    scene = Scene(config)
    for c2w in loop_path(5, 1.0, config):
        r = scene.render(c2w, K, 60, 80)
        cam = transform_points(invert_se3(c2w), r.points)
        np.testing.assert_allclose(cam[..., 2], r.depth, rtol=1e-5)  # depth is z-depth
        assert scene.surface_distance(r.points.reshape(-1, 3)).max() < 1e-4
        assert r.image.dtype == np.uint8 and r.image.std() > 10  # textured, not flat
        assert np.all(r.depth > 0.2) and np.all(np.isfinite(r.depth))


def test_box_faces_are_hit_where_the_analytic_ray_cast_says():
    scene = Scene(SceneConfig(num_centre_boxes=1, num_wall_boxes=0, seed=1))
    box = scene.boxes[0]
    eye = np.array([2.0, 0.3, box.half[2]])
    c2w = look_at(eye, np.array(box.centre))
    r = scene.render(c2w, K, 60, 80)
    centre_ray_depth = r.depth[30, 40]
    # the centre ray points at the box centre: it must stop on the box, before the centre
    assert r.surface[30, 40] == 6
    assert centre_ray_depth < np.linalg.norm(eye - np.array(box.centre))


def test_paths_loop_and_any_length():
    for n in (1, 7, 300):
        assert loop_path(n).shape == (n, 4, 4)
    path = loop_path(40, loops=2.0)
    np.testing.assert_allclose(path[5], path[25], atol=1e-9)  # the second loop revisits the first
    assert np.linalg.norm(path[5, :3, 3] - path[15, :3, 3]) > 1.0  # ... after leaving the region
    scene = Scene()
    assert scene.inside(path[:, :3, 3]).all()
    rot = path[:, :3, :3]
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.tile(np.eye(3), (40, 1, 1)), atol=1e-12)
    with pytest.raises(ValueError):
        loop_path(0)


def test_errors(tmp_path):
    scene = Scene()
    with pytest.raises(ValueError, match="not inside"):
        scene.render(look_at([10.0, 0, 1], [0, 0, 1]), K, 10, 10)
    with pytest.raises(ValueError, match="640x480"):
        write_dataset(DatasetName.SEVEN_SCENES, tmp_path, num_frames=1, size=(320, 240))
    with pytest.raises(ValueError):
        SceneConfig(room_half=(0.5, 3.0))
