"""The automatic working resolution (engine/matching/resolution.py) on clouds whose density is far from
uniform, as a terrestrial setup's is (points crowd near the scanner)."""

from __future__ import annotations

import numpy as np
import pytest

from engine.core.config import ResolutionConfig
from engine.matching.resolution import choose_resolution, occupied_voxels, voxel_downsample


def _setup_like(n: int, seed: int = 0) -> np.ndarray:
    """Ground and walls around a scanner, the point density falling with range (uniform in log range)."""
    rng = np.random.default_rng(seed)
    r = np.exp(rng.uniform(np.log(1.0), np.log(60.0), n))
    a = rng.uniform(0.0, 2.0 * np.pi, n)
    z = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(0.0, 8.0, n))
    return np.c_[r * np.cos(a), r * np.sin(a), z] + rng.normal(scale=0.003, size=(n, 3))


def test_occupied_voxels_counts_what_downsampling_keeps() -> None:
    p = _setup_like(200_000)
    for v in (0.05, 0.5, 2.0, 40.0):
        assert occupied_voxels(p, v) == len(voxel_downsample(p, v)[0])
    assert occupied_voxels(p[:0], 1.0) == 0
    assert occupied_voxels(p[:1], 1.0) == 1


def test_the_point_count_rule_counts_all_points_of_a_dense_setup() -> None:
    """1.5 M points: their voxel count at extent/50 lies inside [min_points, max_points], so the voxel stays
    extent/50. (Counting a 400 k subsample and scaling by the sampling fraction put it at several times
    max_points and coarsened the voxel 2.4-fold: the 10 M-point setups of bench_tls got 2.2 m instead of 0.9 m.)"""
    cfg = ResolutionConfig()
    p = _setup_like(1_500_000)
    res = choose_resolution([p], cfg)
    n = occupied_voxels(p, res.voxel)
    assert cfg.min_points <= n <= cfg.max_points, n
    assert res.voxel == pytest.approx(res.median_extent * cfg.extent_fraction, rel=1e-12)
    # and the rule still acts where the count is out of range
    few = choose_resolution([p], ResolutionConfig(max_points=2000))
    assert few.voxel > res.voxel and occupied_voxels(p, few.voxel) <= 2000
