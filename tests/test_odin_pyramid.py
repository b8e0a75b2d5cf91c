"""Tests of engine.odin.pyramid: voxel levels, neighbour lists, superpoint patches."""

from __future__ import annotations

import numpy as np
import pytest

from engine.odin.config import ModelConfig
from engine.odin.pyramid import build_pyramid, morton_order, radius_neighbours, superpoint_scale
from tests.test_odin_util import box_surface, cloud_levels


@pytest.fixture(scope="module")
def pyr():
    rng = np.random.default_rng(0)
    fine, dense = cloud_levels(box_surface(rng, 6000), 0.1)
    return build_pyramid(fine, dense, None, 0.1, ModelConfig()), fine, dense


def test_morton_order_is_a_local_permutation():
    rng = np.random.default_rng(1)
    p = rng.random((500, 3)) * 10
    o = morton_order(p, 1.0)
    assert sorted(o.tolist()) == list(range(500))
    steps = np.linalg.norm(np.diff(p[o], axis=0), axis=1)
    rand = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert np.median(steps) < 0.5 * np.median(rand)


def test_radius_neighbours_pads_missing_with_support_length():
    s = np.array([[0.0, 0, 0], [1, 0, 0], [5, 0, 0]])
    nb = radius_neighbours(s, np.array([[0.1, 0, 0]]), radius=1.5, k=3)
    assert nb.shape == (1, 3)
    assert nb[0, 0] == 0 and nb[0, 1] == 1 and nb[0, 2] == 3


def test_levels_shrink_and_neighbours_are_in_range(pyr):
    p, fine, dense = pyr
    n = [len(x) for x in p.points]
    assert n[0] == len(fine) and n[1] == len(dense)
    assert n[0] > n[1] > n[2] > n[3] > 10
    for lv, nb in p.neighbours.items():
        assert nb.shape == (n[lv], ModelConfig().neighbours)
        assert nb.min() >= 0 and nb.max() <= n[lv]
        assert (nb[:, 0] < n[lv]).all()  # every point is its own nearest neighbour
    for lv, nb in p.pools.items():
        assert nb.shape[0] == n[lv + 1] and nb.max() <= n[lv]
    for lv, up in p.upsamples.items():
        assert up.shape == (n[lv],) and up.max() < n[lv + 1]
    np.testing.assert_allclose(p.to_metric(p.dense), dense, atol=1e-5)


def test_patches_are_the_nearest_assigned_points(pyr):
    p, _, _ = pyr
    n_dense, n_sp = len(p.dense), len(p.superpoints)
    counts = np.bincount(p.point_to_node, minlength=n_sp)
    assert (counts > 0).all()  # superpoints without points were dropped
    for s in range(0, n_sp, 7):
        row = p.patches[s]
        real = row[row < n_dense]
        assert len(real) == min(counts[s], ModelConfig().patch_size)
        assert (p.point_to_node[real] == s).all()
        d = np.linalg.norm(p.dense[real] - p.superpoints[s], axis=1)
        assert np.all(np.diff(d) >= -1e-6)  # nearest first


def test_superpoint_scale_caps_the_count():
    rng = np.random.default_rng(2)
    _, dense = cloud_levels(box_surface(rng, 30000, (8.0, 6.0, 3.0)), 0.05)
    cfg = ModelConfig(max_superpoints=150)
    s = superpoint_scale(dense / 0.05, dense / 0.05, 1.0, cfg)
    assert s > 1.0
    p = build_pyramid(dense, dense, None, 0.05, cfg, s)
    assert len(p.superpoints) <= 150


def test_empty_cloud_is_an_error():
    with pytest.raises(ValueError):
        build_pyramid(np.zeros((0, 3)), np.zeros((0, 3)), None, 0.1, ModelConfig())
