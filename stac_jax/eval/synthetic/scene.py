"""A procedural room with textured boxes, ray-cast in vectorised numpy (eval-protocol §4 recipe).

The room is the box [−Lx, Lx] × [−Ly, Ly] × [0, Lz] seen from inside (z up); a few boxes rotated
about z stand in its middle and against its walls. Colours are a function of the 3D hit point (a
checker plus a sinusoid on a per-surface base colour, or an aperiodic multi-octave value noise), so all views
agree on the texture.
`Scene.render` returns RGB, z-depth, world points and surface ids; `Scene.surface_distance` gives
the analytic distance of world points to the nearest surface, an independent check of any
unprojection.

Shape letters: `H`, `W` rows/cols, `N` rays / points.
"""
from __future__ import annotations

import dataclasses
import enum

import numpy as np

from stac_jax.eval.geometry import as_homogeneous

_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class Box:
    centre: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float  # rotation about +z, radians
    colour: tuple[float, float, float]

    def rotation(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class TexturePattern(enum.Enum):
    """What varies across a surface. PERIODIC: a checker and sinusoids, the same few cells repeated over every
    wall, so a patch seldom tells where on the wall it is. NOISE: value noise of four octaves in brightness and
    one in hue, nowhere repeated, so (as in real rooms) a patch's content says where it is."""

    PERIODIC = "periodic"
    NOISE = "noise"


NOISE_CELLS = (0.8, 0.3, 0.12, 0.05)  # m: the brightness octaves' lattice spacings (NOISE)
NOISE_HUE_CELLS = (0.4,)  # m: the hue octaves' spacings, one independent noise per colour channel


@dataclasses.dataclass(frozen=True)
class Texture:
    """The procedural texture. PERIODIC: a checker of `checker` m cells, a sinusoid of `wave` rad/m along a
    per-surface direction and a fine sinusoid of `fine` rad/m per axis, mixed with `weights` (base, checker,
    wave, fine). NOISE: multi-octave value noise keyed by `noise_seed` (`value_noise_texture`)."""

    checker: float = 0.25
    wave: float = 9.0
    fine: tuple[float, float, float] = (23.0, 17.0, 29.0)
    weights: tuple[float, float, float, float] = (0.45, 0.3, 0.15, 0.1)
    pattern: TexturePattern = TexturePattern.PERIODIC
    noise_seed: int = 0

    def __post_init__(self):
        if self.checker <= 0:
            raise ValueError(f"checker cell size must be > 0, got {self.checker}")
        if not isinstance(self.pattern, TexturePattern):
            raise TypeError(f"pattern must be a TexturePattern, got {self.pattern!r}")


_TABLE_BITS = 18
_LATTICE_VALUES = np.random.default_rng(0x7E47).random(1 << _TABLE_BITS, dtype=np.float32)  # fixed forever
_PRIMES = (np.int64(73856093), np.int64(19349663), np.int64(83492791), np.int64(2654435761))


def lattice_hash(cells: np.ndarray, key: int) -> np.ndarray:
    """A uniform [0, 1) value per integer lattice point [..., 3] (int64) and `key`: the spatial hash of Teschner
    et al. (xor of coordinate × prime) into a fixed table of 2^18 random values, so equal points give equal
    values in every view and nearby points are unrelated."""
    index = (cells[..., 0] * _PRIMES[0]) ^ (cells[..., 1] * _PRIMES[1]) ^ (cells[..., 2] * _PRIMES[2])
    index ^= np.int64(key) * _PRIMES[3]
    return _LATTICE_VALUES[index & ((1 << _TABLE_BITS) - 1)]


_CORNERS = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), axis=-1).reshape(8, 1, 3)  # [x, y, z]


def value_noise(points: np.ndarray, cell: float, key: int) -> np.ndarray:
    """Smooth aperiodic noise in [0, 1] [N] (float32) at world points [N, 3]: lattice values every `cell` m,
    blended trilinearly with a smoothstep (continuous, so a surface looks the same from any viewpoint)."""
    scaled = (points / cell).astype(np.float32)
    base = np.floor(scaled)
    frac = scaled - base
    weight = frac * frac * (np.float32(3.0) - np.float32(2.0) * frac)  # [N, 3] smoothstep
    values = lattice_hash(base.astype(np.int64)[None] + _CORNERS, key).reshape(2, 2, 2, len(points))  # [x,y,z,N]
    for axis in range(3):  # lerp away the leading (x, then y, then z) corner axis
        values = values[0] + (values[1] - values[0]) * weight[:, axis]
    return values


def value_noise_texture(points: np.ndarray, base_colour: np.ndarray, noise_seed: int) -> np.ndarray:
    """NOISE colour [N, 3] in [0, 1]: the base colour [N, 3] times a brightness of four octaves (amplitudes
    halving from 0.8 m to 5 cm) times a per-channel hue (`NOISE_HUE_CELLS`)."""
    amplitudes = 0.5 ** np.arange(len(NOISE_CELLS))
    amplitudes = amplitudes / amplitudes.sum()
    brightness = sum(a * value_noise(points, cell, noise_seed * 64 + k)
                     for k, (a, cell) in enumerate(zip(amplitudes, NOISE_CELLS)))
    hue = np.stack([sum(value_noise(points, cell, noise_seed * 64 + 16 + 4 * channel + k)
                        for k, cell in enumerate(NOISE_HUE_CELLS)) / len(NOISE_HUE_CELLS)
                    for channel in range(3)], axis=1)
    return np.clip(base_colour * (0.15 + 1.3 * brightness)[:, None] * (0.55 + 0.9 * hue), 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    room_half: tuple[float, float] = (3.0, 2.5)  # Lx, Ly (m)
    room_height: float = 3.0  # Lz (m)
    num_centre_boxes: int = 3
    num_wall_boxes: int = 4
    seed: int = 0
    texture: Texture = Texture()

    def __post_init__(self):
        if min(self.room_half) <= 1.0 or self.room_height <= 1.0:
            raise ValueError("the room must be larger than 2 m x 2 m x 1 m")
        if self.num_centre_boxes < 0 or self.num_wall_boxes < 0:
            raise ValueError("box counts must be >= 0")


@dataclasses.dataclass(frozen=True)
class Rendered:
    image: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] float32 z-depth (m)
    points: np.ndarray  # [H, W, 3] float64 world hit points
    surface: np.ndarray  # [H, W] int32 surface id (0..5 room faces, 6+ boxes)


def _base_colours(rng: np.random.Generator, n: int) -> np.ndarray:
    return 0.25 + 0.75 * rng.random((n, 3))


class Scene:
    """The room and its boxes, built deterministically from a `SceneConfig`."""

    def __init__(self, config: SceneConfig = SceneConfig()):
        self.config = config
        rng = np.random.default_rng(config.seed)
        lx, ly = config.room_half
        boxes = []
        for i in range(config.num_centre_boxes):
            ang = 2 * np.pi * (i / max(config.num_centre_boxes, 1)) + rng.uniform(-0.3, 0.3)
            r = rng.uniform(0.15, 0.45)
            half = tuple(rng.uniform([0.15, 0.15, 0.2], [0.3, 0.3, 0.6]))
            boxes.append(Box((r * np.cos(ang), r * np.sin(ang), half[2]), half,
                             rng.uniform(0, np.pi), tuple(_base_colours(rng, 1)[0])))
        for i in range(config.num_wall_boxes):
            half = tuple(rng.uniform([0.2, 0.2, 0.3], [0.3, 0.3, 0.8]))
            side = i % 4
            along = rng.uniform(-0.6, 0.6)
            if side == 0:
                centre = (lx - half[0], along * ly, half[2])
            elif side == 1:
                centre = (-lx + half[0], along * ly, half[2])
            elif side == 2:
                centre = (along * lx, ly - half[1], half[2])
            else:
                centre = (along * lx, -ly + half[1], half[2])
            boxes.append(Box(centre, half, 0.0, tuple(_base_colours(rng, 1)[0])))
        self.boxes: tuple[Box, ...] = tuple(boxes)
        self.colours = np.concatenate([_base_colours(rng, 6),
                                       np.array([b.colour for b in boxes]).reshape(-1, 3)])
        self._lo = np.array([-lx, -ly, 0.0])
        self._hi = np.array([lx, ly, config.room_height])
        self._pattern_dirs = rng.normal(size=(len(self.colours), 3))

    # ------------------------------------------------------------------ ray casting
    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit `t` [N] (points = origin + t·d) and surface id [N] of rays from one origin [3]."""
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        # float32 rays: half the memory traffic; hits are exact to ~1e-6 relative
        dx, dy, dz = (np.ascontiguousarray(dirs[:, i], dtype=np.float32) for i in range(3))
        t_axes = []
        for i, d in enumerate((dx, dy, dz)):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(d > 0, float(self._hi[i] - origin[i]) / d,
                             float(self._lo[i] - origin[i]) / d)
            t_axes.append(np.where(np.abs(d) < 1e-12, np.inf, t))
        # faces: 0/1 = −x/+x, 2/3 = −y/+y, 4/5 = floor/ceiling
        t_best = np.minimum(np.minimum(t_axes[0], t_axes[1]), t_axes[2])
        axis = np.where(t_best == t_axes[0], 0, np.where(t_best == t_axes[1], 1, 2))
        positive = np.where(axis == 0, dx > 0, np.where(axis == 1, dy > 0, dz > 0))
        surf = 2 * axis + positive
        for b_id, box in enumerate(self.boxes):
            rot = box.rotation()
            o_l = (origin - np.array(box.centre)) @ rot  # world → box frame
            r = [[float(v) for v in row] for row in rot]  # python floats keep float32 arrays
            d_l = (dx * r[0][0] + dy * r[1][0], dx * r[0][1] + dy * r[1][1], dz)
            t_near = np.full_like(dx, -np.inf)
            t_far = np.full_like(dx, np.inf)
            for i in range(3):
                d = d_l[i]
                with np.errstate(divide="ignore", invalid="ignore"):
                    inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
                t1 = float(-box.half[i] - o_l[i]) * inv
                t2 = float(box.half[i] - o_l[i]) * inv
                t_near = np.maximum(t_near, np.minimum(t1, t2))
                t_far = np.minimum(t_far, np.maximum(t1, t2))
            hit = (t_near <= t_far) & (t_near > _EPS) & (t_near < t_best)
            t_best = np.where(hit, t_near, t_best)
            surf = np.where(hit, 6 + b_id, surf)
        return t_best.astype(np.float64), surf.astype(np.int32)

    def shade(self, points: np.ndarray, surface: np.ndarray) -> np.ndarray:
        """Texture colour [N, 3] in [0, 1] of surface points [N, 3]."""
        tex = self.config.texture
        if tex.pattern is TexturePattern.NOISE:
            return value_noise_texture(points, self.colours[surface], tex.noise_seed)
        q = np.floor((points + 0.1) / tex.checker).astype(np.int64)  # offset: walls sit off the edges
        checker = (q.sum(axis=1) & 1).astype(np.float64)
        wave = 0.5 + 0.5 * np.sin(np.einsum("ni,ni->n", points, self._pattern_dirs[surface]) * tex.wave)
        fx, fy, fz = tex.fine
        fine = 0.5 + 0.5 * np.sin(points[:, 0] * fx + points[:, 1] * fy + points[:, 2] * fz)
        w0, w1, w2, w3 = tex.weights
        shade = w0 + w1 * checker + w2 * wave + w3 * fine
        return np.clip(self.colours[surface] * shade[:, None], 0.0, 1.0)

    def render(self, c2w: np.ndarray, intrinsic: np.ndarray, height: int, width: int) -> Rendered:
        """Ray-cast one pinhole view (pixel (u, v) at integer indices, the loaders' convention)."""
        c2w = as_homogeneous(c2w)
        k = np.asarray(intrinsic, dtype=np.float64)
        v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64),
                           indexing="ij")
        rays_cam = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1],
                             np.ones_like(u)], axis=-1).reshape(-1, 3)  # z = 1: t is z-depth
        dirs = rays_cam @ c2w[:3, :3].T
        origin = c2w[:3, 3]
        if not self.inside(origin[None])[0]:
            raise ValueError(f"camera at {origin} is not inside the free space of the room")
        t, surf = self.intersect(origin, dirs)
        points = origin + t[:, None] * dirs
        colour = self.shade(points, surf)
        return Rendered(
            image=np.round(colour * 255).astype(np.uint8).reshape(height, width, 3),
            depth=t.astype(np.float32).reshape(height, width),
            points=points.reshape(height, width, 3),
            surface=surf.reshape(height, width))

    # ------------------------------------------------------------------ analytic geometry
    def inside(self, points: np.ndarray) -> np.ndarray:
        """[N] bool: strictly inside the room and outside every box."""
        ok = np.all((points > self._lo) & (points < self._hi), axis=1)
        for box in self.boxes:
            local = np.abs((points - np.array(box.centre)) @ box.rotation())
            ok &= ~np.all(local < np.array(box.half), axis=1)
        return ok

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """[N] distance of world points [N, 3] to the nearest surface (walls or box faces)."""
        points = np.asarray(points, dtype=np.float64)
        dist = np.min(np.minimum(np.abs(points - self._lo), np.abs(points - self._hi)), axis=1)
        for box in self.boxes:
            local = np.abs((points - np.array(box.centre)) @ box.rotation()) - np.array(box.half)
            outside = np.linalg.norm(np.maximum(local, 0.0), axis=1)
            inside = np.minimum(local.max(axis=1), 0.0)
            dist = np.minimum(dist, np.abs(outside + inside))
        return dist
