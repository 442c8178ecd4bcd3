"""Camera paths through the synthetic room that leave regions and come back (loops).

`loop_path(n, loops)` puts the camera on an ellipse around the room centre (inside the free
space: centre boxes stay within ~1 m, wall boxes against the walls), `loops` times round, looking
across the room at a point on the far side with a gentle bob and pan, so every region is left and
revisited once per loop. Any length works: tests use a few frames, benchmarks hundreds.

Shape letters: `S` frames.
"""
from __future__ import annotations

import numpy as np

from stac_jax.eval.geometry import look_at
from stac_jax.eval.synthetic.scene import SceneConfig


def loop_path(num_frames: int, loops: float = 1.0, config: SceneConfig = SceneConfig(),
              arc: float = 1.0) -> np.ndarray:
    """[S, 4, 4] OpenCV c2w poses; `arc` < 1 covers only that fraction of each loop."""
    if not isinstance(num_frames, int) or num_frames < 1:
        raise ValueError(f"num_frames must be a positive int, got {num_frames!r}")
    if loops <= 0:
        raise ValueError(f"loops must be > 0, got {loops}")
    lx, ly = config.room_half
    a, b = 0.6 * lx, 0.6 * ly
    # one loop per `num_frames / loops` frames; a single frame sits at angle 0
    theta = 2 * np.pi * loops * arc * np.arange(num_frames) / max(num_frames, 1)
    out = np.empty((num_frames, 4, 4))
    for i, th in enumerate(theta):
        eye = np.array([a * np.cos(th), b * np.sin(th), 1.4 + 0.15 * np.sin(3 * th)])
        pan = 0.5 * np.sin(2 * th)
        target = np.array([-0.8 * lx * np.cos(th + pan), -0.8 * ly * np.sin(th + pan),
                           0.6 + 0.2 * np.cos(2 * th)])
        out[i] = look_at(eye, target)
    return out
