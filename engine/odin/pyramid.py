"""Multi-level voxel subsampling of one cloud, the neighbour lists of the KPConv-FPN backbone, and the
superpoint patches (GeoTransformer's point-to-node grouping).

Levels (voxel in units of the working voxel ``v``; see :class:`engine.odin.config.ModelConfig`):

* level 0, the fine working cloud (``0.5 v``): geometry input of the first, strided convolution;
* level 1, the dense points (``v``), carrying the rotation-invariant FPFH input descriptor; point matching
  works on these;
* levels 2 and 3 (``2 v s``, ``4 v s``); level 3 are the superpoints. ``s >= 1`` is chosen per pair so
  that neither cloud has more than ``max_superpoints`` superpoints.

Each dense point is assigned to its nearest superpoint; superpoints without points are dropped; a patch
keeps the ``patch_size`` assigned points nearest to its superpoint. Superpoints are ordered along a Morton
(Z-order) curve so that neighbouring rows and columns of a correlation matrix are neighbouring places,
which the 2D convolutions of the denoiser rely on.

All neighbour searches use ``scipy.spatial.cKDTree``; missing neighbours are the index ``n`` (one past
the support), a shadow point that the backbone treats as absent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from engine.matching.resolution import voxel_downsample
from engine.odin.config import ModelConfig


def morton_order(points: np.ndarray, cell: float) -> np.ndarray:
    """Permutation sorting ``points`` along a 3D Morton (Z-order) curve of cells of size ``cell``."""
    if len(points) == 0:
        return np.zeros(0, np.int64)
    q = np.floor((points - points.min(axis=0)) / cell).astype(np.uint64)
    q = np.minimum(q, np.uint64(2**21 - 1))
    code = np.zeros(len(points), np.uint64)
    for bit in range(21):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return np.argsort(code, kind="stable")


def radius_neighbours(
    support: np.ndarray, queries: np.ndarray, radius: float, k: int, tree: cKDTree | None = None
) -> np.ndarray:
    """``(len(queries), k)`` indices of the ``k`` nearest support points within ``radius`` (padded with
    ``len(support)``); ``tree`` is an optional prebuilt ``cKDTree`` of ``support``."""
    if len(support) == 0:
        return np.zeros((len(queries), k), np.int64)
    tree = tree if tree is not None else cKDTree(support)
    _, idx = tree.query(queries, k=k, distance_upper_bound=radius)
    return np.asarray(idx, np.int64).reshape(len(queries), k)


def superpoint_scale(coarse_a: np.ndarray, coarse_b: np.ndarray, unit: float, config: ModelConfig) -> float:
    """Smallest factor ``s >= 1`` of the level-2/3 voxels that keeps both clouds within
    ``config.max_superpoints`` superpoints."""
    s = 1.0
    f2, f3 = config.level_factors[2], config.level_factors[3]
    for _ in range(12):
        counts = []
        for c in (coarse_a, coarse_b):
            (l2,) = voxel_downsample(c, f2 * unit * s)
            (l3,) = voxel_downsample(l2, f3 * unit * s)
            counts.append(len(l3))
        worst = max(counts)
        if worst <= config.max_superpoints:
            break
        s *= max(1.05, float(np.sqrt(worst / config.max_superpoints)))
    return s


@dataclass
class Pyramid:
    """One cloud prepared for the network.

    Coordinates ``points[l]`` are in network units: ``(p - centre) / unit`` (float32). ``neighbours[l]``
    (levels 1-3) are the convolution neighbours at level ``l``; ``pools[l]`` (``l`` = 0, 1, 2) the strided
    neighbours of level ``l + 1`` queries among level ``l``; ``upsamples[l]`` (``l`` = 1, 2) the nearest level
    ``l + 1`` point of each level ``l`` point. ``patches`` ``(n_superpoints, patch_size)`` holds dense-point
    indices padded with ``n_dense``; ``point_to_node`` the superpoint of every dense point.
    """

    centre: np.ndarray
    unit: float
    scale: float
    points: list[np.ndarray]
    neighbours: dict[int, np.ndarray]
    pools: dict[int, np.ndarray]
    upsamples: dict[int, np.ndarray]
    patches: np.ndarray
    point_to_node: np.ndarray
    features: np.ndarray  # (n_dense, fpfh_dim) input descriptor on level 1

    @property
    def dense(self) -> np.ndarray:
        return self.points[1]

    @property
    def superpoints(self) -> np.ndarray:
        return self.points[3]

    def to_metric(self, p: np.ndarray) -> np.ndarray:
        """Network coordinates back to the scan frame (float64)."""
        return np.asarray(p, np.float64) * self.unit + self.centre

    def tensors(self) -> TorchPyramid:
        return TorchPyramid(
            points=[torch.from_numpy(np.ascontiguousarray(p, np.float32)) for p in self.points],
            neighbours={k: torch.from_numpy(v) for k, v in self.neighbours.items()},
            pools={k: torch.from_numpy(v) for k, v in self.pools.items()},
            upsamples={k: torch.from_numpy(v) for k, v in self.upsamples.items()},
            patches=torch.from_numpy(self.patches),
            features=torch.from_numpy(np.ascontiguousarray(self.features, np.float32)),
        )


@dataclass
class TorchPyramid:
    points: list[torch.Tensor]
    neighbours: dict[int, torch.Tensor]
    pools: dict[int, torch.Tensor]
    upsamples: dict[int, torch.Tensor]
    patches: torch.Tensor
    features: torch.Tensor


def normalise_fpfh(features: np.ndarray | None, n: int, dim: int) -> np.ndarray:
    """Open3D FPFH (three 11-bin histograms summing to 100 each) to square-rooted fractions; zeros when
    absent."""
    if dim == 0:
        return np.zeros((n, 0), np.float32)
    if features is None or len(features) != n:
        return np.zeros((n, dim), np.float32)
    f = np.clip(np.asarray(features, np.float64), 0.0, None) / 100.0
    return np.sqrt(f).astype(np.float32)


def build_pyramid(
    fine: np.ndarray,
    dense: np.ndarray,
    features: np.ndarray | None,
    unit: float,
    config: ModelConfig,
    scale: float = 1.0,
) -> Pyramid:
    """Build the pyramid of one cloud.

    Parameters
    ----------
    fine:
        ``(n0, 3)`` fine working cloud (voxel ``0.5 v``) in the scan frame.
    dense:
        ``(n1, 3)`` dense points (voxel ``v``, e.g. :attr:`engine.matching.preprocess.WorkingScan.coarse`).
    features:
        ``(n1, 33)`` FPFH of the dense points (Open3D layout) or None.
    unit:
        The working voxel ``v`` (scan units).
    scale:
        Factor ``s`` of the level-2/3 voxels (:func:`superpoint_scale`).
    """
    fine = np.asarray(fine, np.float64)
    dense = np.asarray(dense, np.float64)
    if len(dense) == 0:
        raise ValueError("cannot build a pyramid of an empty cloud")
    if len(fine) == 0:
        fine = dense
    centre = dense.mean(axis=0)
    f = config.level_factors
    k = config.neighbours
    l0 = ((fine - centre) / unit).astype(np.float32)
    l1 = ((dense - centre) / unit).astype(np.float32)
    (l2,) = voxel_downsample(l1.astype(np.float64), f[2] * scale)
    (l3,) = voxel_downsample(l2, f[3] * scale)
    # patches: nearest superpoint of every dense point; superpoints without points are dropped
    _, nn = cKDTree(l3).query(l1, k=1)
    used = np.unique(nn)
    l3 = l3[used]
    l3 = l3[morton_order(l3, f[3] * scale)]
    dist, p2n = cKDTree(l3).query(l1, k=1)
    p2n = np.asarray(p2n, np.int64)
    n_sp = len(l3)
    order = np.lexsort((dist, p2n))
    counts = np.bincount(p2n, minlength=n_sp)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(order)) - starts[p2n[order]]
    keep = rank < config.patch_size
    patches = np.full((n_sp, config.patch_size), len(l1), np.int64)
    patches[p2n[order][keep], rank[keep]] = order[keep]
    pts = [l0, l1, l2.astype(np.float32), l3.astype(np.float32)]
    radius = [config.conv_radius * f[0], config.conv_radius * f[1], config.conv_radius * f[2] * scale,
              config.conv_radius * f[3] * scale]
    trees = {lv: cKDTree(pts[lv]) for lv in range(4)}
    neighbours = {lv: radius_neighbours(pts[lv], pts[lv], radius[lv], k, trees[lv]) for lv in (1, 2, 3)}
    pools = {lv: radius_neighbours(pts[lv], pts[lv + 1], radius[lv], k, trees[lv]) for lv in (0, 1, 2)}
    upsamples = {lv: np.asarray(trees[lv + 1].query(pts[lv], k=1)[1], np.int64) for lv in (1, 2)}
    feats = normalise_fpfh(features, len(l1), config.fpfh_dim)
    return Pyramid(
        centre=centre, unit=float(unit), scale=float(scale), points=pts, neighbours=neighbours, pools=pools,
        upsamples=upsamples, patches=patches, point_to_node=p2n, features=feats,
    )


def level_radius(config: ModelConfig, level: int, scale: float) -> float:
    """KPConv radius of a convolution whose support is ``level``."""
    s = scale if level >= 2 else 1.0
    return config.conv_radius * config.level_factors[level] * s


def level_sigma(config: ModelConfig, level: int, scale: float) -> float:
    """KPConv kernel influence distance on ``level``."""
    s = scale if level >= 2 else 1.0
    return config.conv_sigma * config.level_factors[level] * s
