"""Tests of engine.odin.overlap: overlap reintegration scores and anchors."""

from __future__ import annotations

import numpy as np

from engine.core.geometry import invert, transform_points
from engine.odin.overlap import estimate_overlap, patch_scores
from tests.test_odin_util import random_pose


def test_patch_scores():
    s = patch_scores(np.array([1, 0, 1, 1, 0]), np.array([0, 0, 1, 1, 2]), 4)
    np.testing.assert_allclose(s, [0.5, 1.0, 0.0, 0.0])


def test_half_overlapping_clouds():
    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(np.arange(20), np.arange(10), [0.0], indexing="ij"), -1).reshape(-1, 3) * 0.1
    src = g[g[:, 0] < 1.5]  # x in [0, 1.4]
    tgt_world = g[g[:, 0] >= 0.75]  # x in [0.8, 1.9]: share x in [0.8, 1.4]
    T = random_pose(rng)  # target_from_source
    tgt = transform_points(T, tgt_world)
    p2n_s = (src[:, 0] // 0.5).astype(int)
    p2n_t = (tgt_world[:, 0] // 0.5).astype(int) - 1
    est = estimate_overlap(src, tgt, p2n_s, p2n_t, 3, 3, T, 0.05)
    assert abs(est.source_overlap - np.mean(src[:, 0] >= 0.75)) < 1e-9
    assert abs(est.target_overlap - np.mean(tgt_world[:, 0] < 1.5)) < 1e-9
    np.testing.assert_allclose(est.source_scores, [0.0, 0.4, 1.0])
    a_s, a_t = est.anchors(0.5)
    assert a_s.tolist() == [False, False, True]
    # a wrong pose overlaps nowhere
    far = invert(T) @ np.diag([1.0, 1, 1, 1])
    far[:3, 3] += 100
    assert estimate_overlap(src, tgt, p2n_s, p2n_t, 3, 3, far, 0.05).overlap == 0.0
