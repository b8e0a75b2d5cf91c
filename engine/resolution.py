"""Working resolution chosen from the data, so one config serves a 15 cm object and a 100 m site.

The registration voxel is a fraction of the median scan extent (default 1/50), at least a few point
spacings, then adjusted until a median scan keeps a workable number of points. Every radius and threshold
of the pairwise and global stages is a multiple of this voxel.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from engine.config import ResolutionConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Resolution:
    voxel: float
    fine_voxel: float
    point_spacing: float
    median_extent: float
    source: str  # "auto" or "config"

    def to_dict(self) -> dict[str, float | str]:
        return asdict(self)


def voxel_downsample(points: np.ndarray, voxel: float, *extra: np.ndarray) -> tuple[np.ndarray, ...]:
    """Average the points (and extra per-point float arrays) falling in each voxel. Deterministic:
    output voxels are ordered by their integer key."""
    if len(points) == 0:
        return (points, *extra)
    keys = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
    dims = keys.max(axis=0) + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) < 2.0**62:
        flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
        _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    else:
        _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    del keys
    inv = inv.reshape(-1)
    out = []
    for arr in (points, *extra):
        acc = np.zeros((len(counts), arr.shape[1]))
        np.add.at(acc, inv, arr)
        out.append(acc / counts[:, None])
    return tuple(out)


def robust_extent(points: np.ndarray) -> float:
    """Largest side of the 1st-99th percentile box (ignores a few flying points)."""
    lo, hi = np.percentile(points, [1, 99], axis=0)
    return float(np.max(hi - lo))


def point_spacing(points: np.ndarray, rng: np.random.Generator, sample: int = 2000) -> float:
    """Median nearest-neighbour distance, estimated on a random sample of query points."""
    if len(points) < 2:
        return 0.0
    tree = cKDTree(points)
    q = points[rng.choice(len(points), size=min(sample, len(points)), replace=False)]
    d, _ = tree.query(q, k=2)
    return float(np.median(d[:, 1]))


def choose_resolution(
    clouds: Sequence[np.ndarray], config: ResolutionConfig, seed: int = 0
) -> Resolution:
    """Pick the working voxel for a set of scans (each ``(N, 3)``)."""
    rng = np.random.default_rng(seed)
    clouds = [c for c in clouds if len(c) > 0]
    if not clouds:
        raise ValueError("no points to choose a resolution from")
    extents = [robust_extent(c) for c in clouds]
    spacings = [point_spacing(c, rng) for c in clouds]
    ext = float(np.median(extents))
    spacing = float(np.median(spacings))
    if config.voxel_size is not None:
        v = float(config.voxel_size)
        src = "config"
    else:
        v = max(ext * config.extent_fraction, config.min_spacing_factor * spacing)
        median_cloud = clouds[int(np.argsort([len(c) for c in clouds])[len(clouds) // 2])]
        sample = median_cloud
        if len(sample) > 400_000:
            sample = sample[rng.choice(len(sample), 400_000, replace=False)]
        # keep a median scan within [min_points, max_points] after downsampling
        for _ in range(12):
            n = len(voxel_downsample(sample, v)[0]) * (len(median_cloud) / len(sample))
            if n < config.min_points and v > spacing:
                v *= 0.8
            elif n > config.max_points:
                v *= 1.25
            else:
                break
        src = "auto"
    res = Resolution(
        voxel=v, fine_voxel=v * config.fine_factor, point_spacing=spacing, median_extent=ext, source=src
    )
    log.info(
        "working resolution (%s): voxel %.4g, fine voxel %.4g (point spacing %.4g, median extent %.4g)",
        src, res.voxel, res.fine_voxel, spacing, ext,
    )
    return res
