"""Helpers of the ODIN tests: small clouds, no network, no data files (collects no tests)."""

from __future__ import annotations

import numpy as np

from engine.core.geometry import make_transform, random_rotation
from engine.matching.resolution import voxel_downsample


def box_surface(rng: np.random.Generator, n: int = 4000, size: tuple[float, float, float] = (2.0, 1.5, 1.0)) -> np.ndarray:
    """Random points on the surface of an axis-aligned box plus a bump (not symmetric)."""
    sx, sy, sz = size
    areas = np.array([sy * sz, sy * sz, sx * sz, sx * sz, sx * sy, sx * sy])
    face = rng.choice(6, n, p=areas / areas.sum())
    u, v = rng.random(n), rng.random(n)
    p = np.zeros((n, 3))
    for f in range(6):
        m = face == f
        a, b = u[m], v[m]
        if f < 2:
            p[m] = np.stack([np.full(m.sum(), f * sx), a * sy, b * sz], 1)
        elif f < 4:
            p[m] = np.stack([a * sx, np.full(m.sum(), (f - 2) * sy), b * sz], 1)
        else:
            p[m] = np.stack([a * sx, b * sy, np.full(m.sum(), (f - 4) * sz)], 1)
    bump = np.linalg.norm(p[:, :2] - [0.6 * sx, 0.4 * sy], axis=1) < 0.3
    p[bump & (face == 5), 2] += 0.15
    return p


def cloud_levels(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """``(fine, dense)`` at ``voxel / 2`` and ``voxel``, as prepare_scan makes them."""
    (fine,) = voxel_downsample(points, voxel / 2)
    (dense,) = voxel_downsample(fine, voxel)
    return fine, dense


def random_pose(rng: np.random.Generator, translation: float = 1.0) -> np.ndarray:
    return make_transform(random_rotation(rng), rng.uniform(-translation, translation, 3))
