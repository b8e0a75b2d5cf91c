"""Streaming decimation: points arrive chunk by chunk (scan by scan) and each chunk's kept points are chosen
against everything kept before, so a merged export never holds more than the kept set's bookkeeping.

* :class:`VoxelDecimator` keeps the first point of every occupied voxel (original coordinates, never
  averaged); its memory is 8 bytes per kept point (the sorted voxel keys).
* :class:`SpacingDecimator` keeps points so that no two kept points are closer than the spacing (a
  maximal independent set of the "closer than" graph, chosen with seeded random priorities, so the result
  is deterministic); its memory is 24 bytes per kept point.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

_BITS = 21
_HALF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_keys(points: np.ndarray, size: float, origin: np.ndarray) -> np.ndarray:
    """One int64 key per point for the voxel (of edge ``size``, grid anchored at ``origin``) holding it.

    Voxels within 2**20 voxels of the origin on every axis get an exact packed key (non-negative); farther
    ones a 64-bit hash with the sign bit set, so the two kinds never collide (hash collisions between two
    distinct far voxels have a probability of about n^2 / 2^64).
    """
    ijk = np.floor((points - origin) / size).astype(np.int64)
    near = (np.abs(ijk) < _HALF).all(axis=1)
    keys = np.empty(len(points), dtype=np.int64)
    if near.any():
        a = ijk[near] + _HALF
        keys[near] = (a[:, 0] << (2 * _BITS)) | (a[:, 1] << _BITS) | a[:, 2]
    if not near.all():
        u = ijk[~near].astype(np.uint64)
        with np.errstate(over="ignore"):
            h = (
                u[:, 0] * np.uint64(0x9E3779B97F4A7C15)
                ^ u[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)
                ^ u[:, 2] * np.uint64(0x165667B19E3779F9)
            )
            h ^= h >> np.uint64(29)
            h *= np.uint64(0xBF58476D1CE4E5B9)
            h ^= h >> np.uint64(32)
        keys[~near] = (h | np.uint64(1 << 63)).view(np.int64)
    return keys


class _SortedKeySet:
    """A growing set of int64 keys: a few sorted arrays of geometrically decreasing size (merged like a
    binary counter), so adding n keys in chunks costs O(n log n) overall."""

    def __init__(self) -> None:
        self._levels: list[np.ndarray] = []

    def __len__(self) -> int:
        return sum(len(a) for a in self._levels)

    def contains(self, keys: np.ndarray) -> np.ndarray:
        hit = np.zeros(len(keys), dtype=bool)
        for a in self._levels:
            pos = np.searchsorted(a, keys)
            pos[pos == len(a)] = len(a) - 1
            hit |= a[pos] == keys
        return hit

    def add(self, sorted_unique: np.ndarray) -> None:
        if len(sorted_unique) == 0:
            return
        self._levels.append(np.asarray(sorted_unique, dtype=np.int64))
        while len(self._levels) > 1 and len(self._levels[-2]) <= 2 * len(self._levels[-1]):
            b = self._levels.pop()
            a = self._levels.pop()
            self._levels.append(np.sort(np.concatenate([a, b]), kind="stable"))


class VoxelDecimator:
    """Keep the first point of every voxel of edge ``size`` (first over all chunks seen so far).

    Parameters
    ----------
    size:
        Voxel edge in scene units.
    origin:
        Grid anchor (any point near the data; the export offset).
    """

    def __init__(self, size: float, origin: np.ndarray | None = None):
        if not size > 0:
            raise ValueError(f"voxel size must be positive, not {size}")
        self.size = float(size)
        self.origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
        self._seen = _SortedKeySet()

    @property
    def kept(self) -> int:
        return len(self._seen)

    def select(self, points: np.ndarray) -> np.ndarray:
        """Indices (ascending) of the points of this chunk to keep."""
        if len(points) == 0:
            return np.zeros(0, dtype=np.int64)
        keys = voxel_keys(points, self.size, self.origin)
        uk, first = np.unique(keys, return_index=True)
        new = ~self._seen.contains(uk)
        self._seen.add(uk[new])
        return np.sort(first[new])


class SpacingDecimator:
    """Keep points so that no two kept points (over all chunks) are closer than ``spacing``.

    Within a chunk, one candidate per cell of edge ``spacing / sqrt(3)`` (two points of such a cell are
    always closer than the spacing), candidates closer than the spacing to an earlier kept point are
    dropped, and among the rest a maximal independent set of the conflict graph is kept (Luby's rounds
    with seeded random priorities: deterministic, and no long chains along scan lines).

    Parameters
    ----------
    spacing:
        Minimum distance between kept points.
    origin:
        Grid anchor.
    seed:
        Seed of the priorities.
    """

    def __init__(self, spacing: float, origin: np.ndarray | None = None, seed: int = 0):
        if not spacing > 0:
            raise ValueError(f"spacing must be positive, not {spacing}")
        self.spacing = float(spacing)
        self.origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
        self._rng = np.random.default_rng(seed)
        self._kept: list[np.ndarray] = []

    @property
    def kept(self) -> int:
        return sum(len(k) for k in self._kept)

    def _near_kept(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        parts = [k[((k >= lo) & (k <= hi)).all(axis=1)] for k in self._kept]
        parts = [p for p in parts if len(p)]
        return np.concatenate(parts) if parts else np.zeros((0, 3))

    def select(self, points: np.ndarray) -> np.ndarray:
        """Indices (ascending) of the points of this chunk to keep."""
        d = self.spacing
        if len(points) == 0:
            return np.zeros(0, dtype=np.int64)
        keys = voxel_keys(points, d / np.sqrt(3.0) * (1.0 - 1e-9), self.origin)
        _, first = np.unique(keys, return_index=True)
        cand = np.sort(first)
        cp = points[cand]
        near = self._near_kept(cp.min(axis=0) - d, cp.max(axis=0) + d)
        if len(near):
            dist, _ = cKDTree(near).query(cp, distance_upper_bound=d)
            ok = ~(dist < d)
            cand, cp = cand[ok], cp[ok]
        n = len(cand)
        if n == 0:
            return cand
        pairs = cKDTree(cp).query_pairs(d, output_type="ndarray")
        if len(pairs):
            close = np.linalg.norm(cp[pairs[:, 0]] - cp[pairs[:, 1]], axis=1) < d
            pairs = pairs[close]
        keep = np.ones(n, dtype=bool)
        if len(pairs):
            prio = self._rng.permutation(n)
            i, j = pairs[:, 0], pairs[:, 1]
            swap = prio[i] > prio[j]
            a, b = np.where(swap, j, i), np.where(swap, i, j)  # a wins over b when both are still open
            alive = np.ones(n, dtype=bool)
            keep[:] = False
            while True:
                act = alive[a] & alive[b]
                blocked = np.zeros(n, dtype=bool)
                blocked[b[act]] = True
                new = alive & ~keep & ~blocked
                if not new.any():
                    break
                keep |= new
                kill = np.zeros(n, dtype=bool)
                kill[b[act & new[a]]] = True
                kill[a[act & new[b]]] = True
                alive &= ~kill
        self._kept.append(cp[keep].copy())
        if len(self._kept) > 16:
            self._kept = [np.concatenate(self._kept)]
        return cand[keep]


def make_decimator(
    mode: str, size: float | None, origin: np.ndarray | None = None
) -> VoxelDecimator | SpacingDecimator | None:
    """The decimator for an export request's ``decimation`` / ``voxel`` (``None`` when ``size`` is ``None``)."""
    if size is None:
        return None
    if mode == "voxel":
        return VoxelDecimator(size, origin)
    if mode == "spacing":
        return SpacingDecimator(size, origin)
    raise ValueError(f"unknown decimation {mode!r}")
