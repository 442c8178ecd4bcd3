"""Plain, sequential numpy reference of the STAC cache algorithms (for the tests only).

Written straight from the paper (Algorithm 1, Supplementary B) and the rules in
`stac_jax/cache/{temporal,voxel,retrieval}.py`, with Python loops, dicts and lists, and no
vectorization. The jitted implementation must equal it.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

EMPTY_CODE = 2**31 - 1
COS_EPS = np.float32(1e-6)
f32 = np.float32


# ----------------------------------------------------------------------------------------------
# Temporal cache
# ----------------------------------------------------------------------------------------------


def decay_scores_ref(scores, colsum, gamma):
    out = np.zeros(scores.shape, f32)
    for idx in np.ndindex(scores.shape):
        out[idx] = f32(gamma) * f32(scores[idx]) + f32(colsum[idx])
    return out


def select_anchors_ref(scores, valid, k):
    """TOP_K: per (l, h), sort by (invalid, -score, index); evicted re-sorted by (invalid, index)."""
    L, H, M = scores.shape
    keep = np.zeros((L, H, k), np.int32)
    evict = np.zeros((L, H, M - k), np.int32)
    for l in range(L):
        for h in range(H):
            def key(i):
                s = float(scores[l, h, i])
                if math.isnan(s):
                    s = -math.inf
                return (not valid[l, h, i], -s, i)

            order = sorted(range(M), key=key)
            keep[l, h] = order[:k]
            evict[l, h] = sorted(order[k:], key=lambda i: (not valid[l, h, i], i))
    return keep, evict


# ----------------------------------------------------------------------------------------------
# Morton codes, voxelization, the table
# ----------------------------------------------------------------------------------------------


def morton_encode_ref(ijk):
    out = []
    for i, j, k in np.asarray(ijk).tolist():
        if not all(-512 <= c <= 511 for c in (i, j, k)):
            out.append(-1)
            continue
        code = 0
        for bit in range(10):
            for axis, c in enumerate((i + 512, j + 512, k + 512)):
                code |= ((c >> bit) & 1) << (3 * bit + axis)
        out.append(code)
    return np.array(out, np.int32)


def morton_decode_ref(codes):
    out = []
    for code in np.asarray(codes).tolist():
        c = [0, 0, 0]
        for bit in range(10):
            for axis in range(3):
                c[axis] |= ((code >> (3 * bit + axis)) & 1) << bit
        out.append([x - 512 for x in c])
    return np.array(out, np.int32).reshape(-1, 3)


def voxelize_ref(xyz, valid, voxel_size):
    N = len(xyz)
    ijk = np.zeros((N, 3), np.int32)
    code = np.full((N,), -1, np.int32)
    has = np.zeros((N,), bool)
    for n in range(N):
        f = [math.floor(f32(x) / f32(voxel_size)) if math.isfinite(f32(x) / f32(voxel_size))
             else None for x in xyz[n]]
        if not valid[n] or any(c is None or not -512 <= c <= 511 for c in f):
            continue
        ijk[n] = f
        code[n] = morton_encode_ref(np.array([f]))[0]
        has[n] = True
    return ijk, code, has


class TableRef:
    """Code -> slot map with capacity V; new codes take slots in order of first appearance."""

    def __init__(self, V):
        self.V = V
        self.slot = {}
        self.dropped = 0

    def assign(self, code, has_voxel, valid=None):
        out = []
        for n, c in enumerate(np.asarray(code).tolist()):
            if not has_voxel[n] or not 0 <= c < 2**30:
                if valid is not None and valid[n]:
                    self.dropped += 1
                out.append(-1)
            elif c in self.slot:
                out.append(self.slot[c])
            elif len(self.slot) < self.V:
                self.slot[c] = len(self.slot)
                out.append(self.slot[c])
            else:
                self.dropped += 1
                out.append(-1)
        return np.array(out, np.int32)


# ----------------------------------------------------------------------------------------------
# Online token merging (Algorithm 1)
# ----------------------------------------------------------------------------------------------


def cos_ref(a, b):
    a = a.astype(f32)
    b = b.astype(f32)
    na = max(f32(np.sqrt(np.sum(a * a))), COS_EPS)
    nb = max(f32(np.sqrt(np.sum(b * b))), COS_EPS)
    return f32(min(max(f32(np.sum(a * b)) / f32(na * nb), f32(-1.0)), f32(1.0)))


@dataclasses.dataclass
class Rep:
    """A merged representative of G_u."""

    k: np.ndarray
    v: np.ndarray
    z: np.float32
    n: np.float32
    score: np.float32


@dataclasses.dataclass
class Tok:
    """A buffered evicted token of E_u."""

    k: np.ndarray
    v: np.ndarray
    score: np.float32


@dataclasses.dataclass
class VoxelRef:
    G: list  # length G capacity: Rep or None (a free slot)
    E: list  # Tok, in arrival order


class MergeRef:
    """The dual caches of every (layer, head, slot), processed token by token."""

    def __init__(self, L, H, V, G, E, D, dtype=np.float32):
        self.L, self.H, self.V, self.Gcap, self.Ecap, self.D = L, H, V, G, E, D
        self.dtype = dtype
        self.vox = {}

    def voxel(self, l, h, s):
        if (l, h, s) not in self.vox:
            self.vox[(l, h, s)] = VoxelRef(G=[None] * self.Gcap, E=[])
        return self.vox[(l, h, s)]

    def _round(self, x):
        return np.asarray(x, f32).astype(self.dtype).astype(f32)

    def merge(self, slot, k, v, score, lam, uniform=False):
        L, H, N = slot.shape
        weight = (lambda c: f32(1.0)) if uniform else (lambda c: f32(np.exp(f32(c))))
        for l in range(L):
            for h in range(H):
                for n in range(N):
                    s = int(slot[l, h, n])
                    if not 0 <= s < self.V:
                        continue  # no voxel: ignored
                    m = Tok(k=np.asarray(k[l, h, n], f32), v=np.asarray(v[l, h, n], f32),
                            score=f32(score[l, h, n]))
                    vox = self.voxel(l, h, s)
                    self._process(vox, m, f32(lam), weight, uniform)
                    self._round_voxel(vox)

    def _process(self, vox, m, lam, weight, uniform):
        G = vox.G
        live = [j for j in range(self.Gcap) if G[j] is not None]
        merged = False
        if live:
            # p = argmax cos (ties -> lower index)
            p, best = None, None
            for j in live:
                c = cos_ref(m.k, G[j].k)
                if best is None or c > best:
                    p, best = j, c
            if best >= lam:
                w = weight(best)
                rep = G[p]
                rep.k = (rep.z * rep.k + w * m.k) / (rep.z + w)
                rep.v = (rep.z * rep.v + w * m.v) / (rep.z + w)
                rep.z = f32(rep.z + w)
                rep.n = f32(rep.n + 1)
                rep.score = max(rep.score, m.score)
                merged = True
        if not merged:
            vox.E.append(m)
        if len(vox.E) == self.Ecap:
            new = self._aggregate(vox.E, weight)
            vox.E = []
            if all(r is not None for r in G):
                self._remerge(G, uniform)
            free = next(j for j in range(self.Gcap) if G[j] is None)
            G[free] = new

    def _aggregate(self, E, weight):
        q = 0
        for i in range(1, len(E)):
            if E[i].score > E[q].score:
                q = i
        omega = [weight(cos_ref(t.k, E[q].k)) for t in E]
        z = f32(0.0)
        ks = np.zeros(self.D, f32)
        vs = np.zeros(self.D, f32)
        for w, t in zip(omega, E):
            z = f32(z + w)
            ks = ks + w * t.k
            vs = vs + w * t.v
        return Rep(k=ks / z, v=vs / z, z=z, n=f32(len(E)), score=E[q].score)

    def _remerge(self, G, uniform):
        lo = 0
        for j in range(1, self.Gcap):
            if G[j].z < G[lo].z:
                lo = j
        p, best = None, None
        for j in range(self.Gcap):
            if j == lo:
                continue
            c = cos_ref(G[lo].k, G[j].k)
            if best is None or c > best:
                p, best = j, c
        w_hat = G[lo].z if uniform else f32(G[lo].z * f32(np.exp(f32(best - f32(1.0)))))
        rep, low = G[p], G[lo]
        rep.k = (rep.z * rep.k + w_hat * low.k) / (rep.z + w_hat)
        rep.v = (rep.z * rep.v + w_hat * low.v) / (rep.z + w_hat)
        rep.z = f32(rep.z + w_hat)
        rep.n = f32(rep.n + low.n)
        rep.score = max(rep.score, low.score)
        G[lo] = None

    def _round_voxel(self, vox):
        for r in vox.G:
            if r is not None:
                r.k, r.v = self._round(r.k), self._round(r.v)
        for t in vox.E:
            t.k, t.v = self._round(t.k), self._round(t.v)

    # -- conversion to / from the array layout of VoxelStore ------------------------------------

    @classmethod
    def from_arrays(cls, a, dtype=np.float32):
        """a: dict of numpy arrays with the VoxelStore merge fields."""
        L, H, V, G, D = a["g_k"].shape
        E = a["e_k"].shape[3]
        ref = cls(L, H, V, G, E, D, dtype)
        for l in range(L):
            for h in range(H):
                for s in range(V):
                    if not (a["g_valid"][l, h, s].any() or a["e_valid"][l, h, s].any()):
                        continue
                    vox = ref.voxel(l, h, s)
                    for j in range(G):
                        if a["g_valid"][l, h, s, j]:
                            vox.G[j] = Rep(k=a["g_k"][l, h, s, j].astype(f32),
                                           v=a["g_v"][l, h, s, j].astype(f32),
                                           z=f32(a["g_z"][l, h, s, j]), n=f32(a["g_n"][l, h, s, j]),
                                           score=f32(a["g_score"][l, h, s, j]))
                    for i in range(E):
                        if a["e_valid"][l, h, s, i]:
                            vox.E.append(Tok(k=a["e_k"][l, h, s, i].astype(f32),
                                             v=a["e_v"][l, h, s, i].astype(f32),
                                             score=f32(a["e_score"][l, h, s, i])))
        return ref

    def to_arrays(self):
        L, H, V, G, E, D = self.L, self.H, self.V, self.Gcap, self.Ecap, self.D
        a = {
            "g_k": np.zeros((L, H, V, G, D), f32), "g_v": np.zeros((L, H, V, G, D), f32),
            "g_z": np.zeros((L, H, V, G), f32), "g_n": np.zeros((L, H, V, G), f32),
            "g_score": np.zeros((L, H, V, G), f32), "g_valid": np.zeros((L, H, V, G), bool),
            "e_k": np.zeros((L, H, V, E, D), f32), "e_v": np.zeros((L, H, V, E, D), f32),
            "e_score": np.zeros((L, H, V, E), f32), "e_valid": np.zeros((L, H, V, E), bool),
        }
        for (l, h, s), vox in self.vox.items():
            for j, r in enumerate(vox.G):
                if r is not None:
                    a["g_k"][l, h, s, j], a["g_v"][l, h, s, j] = r.k, r.v
                    a["g_z"][l, h, s, j], a["g_n"][l, h, s, j] = r.z, r.n
                    a["g_score"][l, h, s, j], a["g_valid"][l, h, s, j] = r.score, True
            for i, t in enumerate(vox.E):
                a["e_k"][l, h, s, i], a["e_v"][l, h, s, i] = t.k, t.v
                a["e_score"][l, h, s, i], a["e_valid"][l, h, s, i] = t.score, True
        return a


# ----------------------------------------------------------------------------------------------
# Retrieval
# ----------------------------------------------------------------------------------------------


def neighbor_voxels_ref(slot_ijk, n_used, V, query_ijk, query_valid, radius):
    """Brute force: slot s is selected if some valid query voxel is within `radius` voxels."""
    sel = np.zeros((V,), bool)
    for s in range(n_used):
        for q in range(len(query_ijk)):
            if not query_valid[q]:
                continue
            d2 = sum((int(a) - int(b)) ** 2 for a, b in zip(slot_ijk[s], query_ijk[q]))
            if d2 <= radius * radius:
                sel[s] = True
                break
    return sel


def retrieve_ref(a, selected, R, count_bias=True):
    """a: dict of numpy store arrays. Returns k, v, bias, valid, n_retrieved."""
    L, H, V, G, D = a["g_k"].shape
    E = a["e_k"].shape[3]
    dt = a["g_k"].dtype
    k = np.zeros((L, H, R, D), dt)
    v = np.zeros((L, H, R, D), dt)
    bias = np.full((L, H, R), -np.inf, f32)
    valid = np.zeros((L, H, R), bool)
    for l in range(L):
        for h in range(H):
            cands = []
            for s in range(V):
                if not selected[s]:
                    continue
                for j in range(G):
                    if a["g_valid"][l, h, s, j]:
                        cands.append((0, -float(a["g_z"][l, h, s, j]), s, j))
                for i in range(E):
                    if a["e_valid"][l, h, s, i]:
                        cands.append((1, -float(a["e_score"][l, h, s, i]), s, i))
            cands.sort()
            for r, (kind, _, s, j) in enumerate(cands[:R]):
                valid[l, h, r] = True
                if kind == 0:
                    k[l, h, r], v[l, h, r] = a["g_k"][l, h, s, j], a["g_v"][l, h, s, j]
                    bias[l, h, r] = math.log(a["g_n"][l, h, s, j]) if count_bias else 0.0
                else:
                    k[l, h, r], v[l, h, r] = a["e_k"][l, h, s, j], a["e_v"][l, h, s, j]
                    bias[l, h, r] = 0.0
    return k, v, bias, valid, int(valid.sum())
