"""Randomised synthetic training sequences: a new room, texture, camera loop and photometric jitter per seed.

`make_sequence(seed, frames, height, width)` is a pure function of its arguments: the seed picks the room size,
box layout and colours, the texture, the field of view, a camera path on an ellipse (random radii, height,
direction and phase, 3–60° per frame so longer sequences close the loop, with a bob and a pan) and the
lighting/colour jitter (per-sequence gain, gamma and per-channel tint, per-frame flicker, pixel noise). Ground truth is exact: z-depth, world points,
OpenCV world-to-camera extrinsics and intrinsics (principal point at the image centre, as the model's pose
encoding assumes). Seeds below `HELD_OUT_START` are the training split, seeds from it on are held out.

Shape letters: `S` frames, `H`, `W` rows/cols.
"""
from __future__ import annotations

import dataclasses
import enum

import numpy as np

from stac_jax.eval.geometry import look_at
from stac_jax.eval.synthetic.scene import Scene, SceneConfig, Texture, TexturePattern

HELD_OUT_START = 1_000_000  # seeds [0, HELD_OUT_START) train, [HELD_OUT_START, 2**31) held out
_MAX_TRIES = 32  # camera paths drawn until every camera sits in free space


class Split(enum.Enum):
    TRAIN = "train"
    HELD_OUT = "held_out"


def split_seed(split: Split, index: int) -> int:
    """The seed of sequence `index` of a split."""
    if not 0 <= index < HELD_OUT_START:
        raise ValueError(f"sequence index must be in [0, {HELD_OUT_START}), got {index}")
    return index if split is Split.TRAIN else HELD_OUT_START + index


def split_of(seed: int) -> Split:
    if not 0 <= seed < 2 ** 31:
        raise ValueError(f"seed must be in [0, 2**31), got {seed}")
    return Split.TRAIN if seed < HELD_OUT_START else Split.HELD_OUT


@dataclasses.dataclass(frozen=True)
class TrainSequence:
    """One rendered sequence with its ground truth (float32, numpy)."""

    seed: int
    images: np.ndarray  # [S, H, W, 3] float32 in [0, 1] (after photometric jitter)
    depth: np.ndarray  # [S, H, W] z-depth (m)
    world_points: np.ndarray  # [S, H, W, 3] world hit points (m)
    valid: np.ndarray  # [S, H, W] bool: finite ground truth
    extrinsic: np.ndarray  # [S, 3, 4] OpenCV world-to-camera
    intrinsic: np.ndarray  # [S, 3, 3]


def random_scene_config(rng: np.random.Generator, seed: int,
                        pattern: TexturePattern = TexturePattern.PERIODIC) -> SceneConfig:
    """Room 4–8 m × 3.6–7 m × 2.4–3.4 m, 1–4 centre and 2–6 wall boxes, a random texture of `pattern` (the
    same draws for either pattern, so PERIODIC is the original scene bit for bit; NOISE is keyed by `seed`)."""
    texture = Texture(checker=float(rng.uniform(0.12, 0.5)), wave=float(rng.uniform(4.0, 14.0)),
                      fine=tuple(float(f) for f in rng.uniform(10.0, 35.0, 3)),
                      weights=tuple(float(w) for w in rng.dirichlet([4.0, 3.0, 1.5, 1.0]) * 1.05),
                      pattern=pattern, noise_seed=seed)
    return SceneConfig(room_half=(float(rng.uniform(2.0, 4.0)), float(rng.uniform(1.8, 3.5))),
                       room_height=float(rng.uniform(2.4, 3.4)), num_centre_boxes=int(rng.integers(1, 5)),
                       num_wall_boxes=int(rng.integers(2, 7)), seed=seed, texture=texture)


def random_loop(rng: np.random.Generator, config: SceneConfig, num_frames: int,
                max_step_deg: float = 60.0) -> np.ndarray:
    """[S, 4, 4] OpenCV c2w on an ellipse inside the free space, looking across the room.

    The camera moves 3–60° round the ellipse per frame (log-uniform), so short sequences are video-like arcs and
    sequences of 8+ frames at the larger steps close the loop (revisit where they started); random radii,
    height, direction, phase, bob and pan. `max_step_deg` < 60 narrows the step range to 3–max (same random
    draws, so 60 is the default sequence bit for bit).
    """
    lx, ly = config.room_half
    a, b = rng.uniform(0.45, 0.7) * lx, rng.uniform(0.45, 0.7) * ly
    height = rng.uniform(1.0, min(1.8, config.room_height - 0.5))
    step = np.deg2rad(np.exp(rng.uniform(np.log(3.0), np.log(max_step_deg)))) * rng.choice([-1.0, 1.0])
    phase = rng.uniform(0, 2 * np.pi)
    bob, pan, look_z = rng.uniform(0.0, 0.25), rng.uniform(0.0, 0.7), rng.uniform(0.3, 1.2)
    theta = phase + step * np.arange(num_frames)
    out = np.empty((num_frames, 4, 4))
    for i, th in enumerate(theta):
        eye = np.array([a * np.cos(th), b * np.sin(th), height + bob * np.sin(3 * th)])
        p = pan * np.sin(2 * th)
        target = np.array([-0.8 * lx * np.cos(th + p), -0.8 * ly * np.sin(th + p), look_z + 0.2 * np.cos(2 * th)])
        out[i] = look_at(eye, target)
    return out


def centred_intrinsic(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """[3, 3] K with a horizontal field of view of 50–80° and square pixels, principal point (W/2, H/2)."""
    fov_w = np.deg2rad(rng.uniform(50.0, 80.0))
    f = (width / 2.0) / np.tan(fov_w / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def photometric_jitter(rng: np.random.Generator, images: np.ndarray) -> np.ndarray:
    """Per-sequence gain, gamma and tint, per-frame flicker, Gaussian pixel noise. [S, H, W, 3] in [0, 1]."""
    s = images.shape[0]
    gain = rng.uniform(0.7, 1.3) * rng.uniform(0.85, 1.15, 3)  # [3]
    gamma = rng.uniform(0.75, 1.35)
    flicker = rng.uniform(0.92, 1.08, (s, 1, 1, 1))
    noise = rng.normal(0.0, rng.uniform(0.0, 0.02), images.shape)
    out = np.clip(images, 0.0, 1.0) ** gamma * gain * flicker + noise
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def make_sequence(seed: int, frames: int, height: int, width: int, max_step_deg: float = 60.0,
                  pattern: TexturePattern = TexturePattern.PERIODIC) -> TrainSequence:
    """Render the randomised sequence of `seed` (deterministic); `max_step_deg`: see `random_loop`; `pattern`:
    the surfaces' texture (`TexturePattern`; the room, boxes, path and jitter are the same for either)."""
    split_of(seed)
    if not 3.0 <= max_step_deg <= 60.0:
        raise ValueError(f"max_step_deg must be in [3, 60], got {max_step_deg}")
    if frames < 1 or height < 1 or width < 1:
        raise ValueError(f"frames, height and width must be >= 1, got {frames}, {height}, {width}")
    rng = np.random.default_rng([seed, 0x5EC])
    config = random_scene_config(rng, seed, pattern)
    scene = Scene(config)
    for _ in range(_MAX_TRIES):
        c2w = random_loop(rng, config, frames, max_step_deg)
        if scene.inside(c2w[:, :3, 3]).all():
            break
    else:
        raise RuntimeError(f"seed {seed}: no camera path in free space after {_MAX_TRIES} tries")
    k = centred_intrinsic(rng, height, width)
    views = [scene.render(c2w[i], k, height, width) for i in range(frames)]
    images = np.stack([v.image for v in views]).astype(np.float32) / 255.0
    depth = np.stack([v.depth for v in views])
    points = np.stack([v.points for v in views]).astype(np.float32)
    valid = np.isfinite(depth) & (depth > 0) & np.isfinite(points).all(axis=-1)
    w2c = np.linalg.inv(c2w)[:, :3, :4].astype(np.float32)
    return TrainSequence(seed, photometric_jitter(rng, images), depth.astype(np.float32), points, valid, w2c,
                         np.broadcast_to(k.astype(np.float32), (frames, 3, 3)).copy())
