"""A bounded-memory, voxel-downsampled point accumulator (the source of `points.ply`).

Each frame's confident points are binned into voxels of side `voxel`; a voxel keeps the running sums of its
points' positions and colours and their count (its point is the mean). When the number of voxels would exceed
`max_voxels`, the voxel side doubles and the voxels are re-binned, so the host footprint never exceeds
`max_voxels` voxels (`nbytes`) however long the stream is. The state is plain arrays (`state()` /
`from_state()`), so a resumed run continues bit for bit.
"""
from __future__ import annotations

import numpy as np

_BITS = 21  # per axis in the packed voxel key
_OFF = 1 << (_BITS - 1)


def _keys(cells: np.ndarray) -> np.ndarray:
    """[N, 3] int64 voxel coordinates -> [N] int64 keys (coordinates clipped to +-2^20)."""
    c = np.clip(cells, -_OFF, _OFF - 1) + _OFF
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


class PointAccumulator:
    """Voxel means of the points added so far; at most `max_voxels` voxels are held."""

    def __init__(self, max_voxels: int = 2_000_000, voxel: float = 0.0, conf_percentile: float = 50.0):
        if max_voxels < 1:
            raise ValueError(f"max_voxels must be >= 1, got {max_voxels}")
        if not 0.0 <= conf_percentile < 100.0:
            raise ValueError(f"conf_percentile must be in [0, 100), got {conf_percentile}")
        self.max_voxels = int(max_voxels)
        self.conf_percentile = float(conf_percentile)
        self.voxel = float(voxel)  # 0: chosen from the first frame's extent
        self.keys = np.zeros(0, np.int64)  # [V] sorted
        self.sums = np.zeros((0, 7), np.float64)  # [V, 7] x, y, z, r, g, b sums and count

    @property
    def nbytes(self) -> int:
        return self.keys.nbytes + self.sums.nbytes

    def add(self, points: np.ndarray, colors: np.ndarray, conf: np.ndarray) -> None:
        """points [..., 3], colors [..., 3] in [0, 1], conf [...]: keep the frame's points above its confidence
        percentile (and finite), then merge them into the voxels."""
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        cols = np.asarray(colors, np.float64).reshape(-1, 3)
        conf = np.asarray(conf, np.float64).reshape(-1)
        ok = np.all(np.isfinite(pts), axis=1) & np.isfinite(conf)
        if not ok.any():
            return
        keep = ok & (conf >= np.percentile(conf[ok], self.conf_percentile))
        pts, cols = pts[keep], cols[keep]
        if self.voxel <= 0.0:
            extent = float(np.max(np.ptp(pts, axis=0))) if len(pts) > 1 else 1.0
            self.voxel = max(extent, 1e-6) / 512.0
        rows = np.concatenate([pts, cols, np.ones((len(pts), 1))], axis=1)
        self._merge(_keys(np.floor(pts / self.voxel).astype(np.int64)), rows)
        while len(self.keys) > self.max_voxels:
            self._coarsen()

    def _merge(self, keys: np.ndarray, rows: np.ndarray) -> None:
        all_keys = np.concatenate([self.keys, keys])
        uniq, inv = np.unique(all_keys, return_inverse=True)
        rows = np.concatenate([self.sums, rows])
        sums = np.stack([np.bincount(inv, rows[:, j], len(uniq)) for j in range(7)], axis=1)  # [V, 7]
        self.keys, self.sums = uniq, sums

    def _coarsen(self) -> None:
        self.voxel *= 2.0
        means = self.sums[:, :3] / self.sums[:, 6:]
        keys = _keys(np.floor(means / self.voxel).astype(np.int64))
        rows, self.keys, self.sums = self.sums, np.zeros(0, np.int64), np.zeros((0, 7), np.float64)
        self._merge(keys, rows)

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """-> (points [V, 3] float32, colours [V, 3] float32 in [0, 1]): each voxel's mean."""
        n = self.sums[:, 6:]
        return (self.sums[:, :3] / n).astype(np.float32), (self.sums[:, 3:6] / n).astype(np.float32)

    def state(self) -> dict:
        return {"keys": self.keys, "sums": self.sums, "voxel": np.float64(self.voxel),
                "max_voxels": np.int64(self.max_voxels), "conf_percentile": np.float64(self.conf_percentile)}

    @classmethod
    def from_state(cls, state) -> "PointAccumulator":
        acc = cls(int(state["max_voxels"]), float(state["voxel"]), float(state["conf_percentile"]))
        acc.keys, acc.sums = np.asarray(state["keys"], np.int64), np.asarray(state["sums"], np.float64)
        return acc
