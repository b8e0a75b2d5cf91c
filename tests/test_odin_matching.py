"""Tests of engine.odin.matching: Sinkhorn, mutual top-k, weighted SVD, local-to-global registration."""

from __future__ import annotations

import numpy as np
import torch

from engine.odin.matching import (
    PointMatcher,
    apply,
    local_to_global,
    log_optimal_transport,
    mutual_topk,
    superpoint_correspondences,
    weighted_svd,
)
from tests.test_odin_util import random_pose


def _masks(b, n, m, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, n, generator=g) > 0.2, torch.rand(b, m, generator=g) > 0.2


def test_sinkhorn_rows_sum_to_one_and_exp_domain_agrees():
    torch.manual_seed(0)
    s = torch.randn(4, 10, 12) * 3
    mp, mq = _masks(4, 10, 12)
    a = torch.tensor(0.5)
    lz = log_optimal_transport(s, a, mp, mq, 100)
    p = lz.exp()
    rows = p[:, :-1, :].sum(2)
    torch.testing.assert_close(rows[mp], torch.ones(int(mp.sum())), atol=1e-3, rtol=1e-3)
    cols = p[:, :, :-1].sum(1)
    torch.testing.assert_close(cols[mq], torch.ones(int(mq.sum())), atol=1e-3, rtol=1e-3)
    pe = log_optimal_transport(s, a, mp, mq, 100, exp_domain=True).exp()
    valid = torch.cat([mp, torch.ones(4, 1, dtype=torch.bool)], 1)[:, :, None] & torch.cat(
        [mq, torch.ones(4, 1, dtype=torch.bool)], 1)[:, None, :]
    assert float((p - pe).abs()[valid].max()) < 1e-4


def test_point_matcher_and_mutual_topk_find_a_permutation():
    torch.manual_seed(1)
    f = torch.nn.functional.normalize(torch.randn(1, 8, 16), dim=-1) * 6
    perm = torch.randperm(8)
    pm = PointMatcher(16)
    mp = mq = torch.ones(1, 8, dtype=torch.bool)
    lz = pm(f, f[:, perm], mp, mq, 50)
    sel, z = mutual_topk(lz, mp, mq, k=1, threshold=0.05)
    i, j = torch.nonzero(sel[0], as_tuple=True)
    assert len(i) == 8
    assert (perm[j] == i).all()


def test_superpoint_correspondences_top_k():
    s = torch.full((5, 6), 0.01)
    s[1, 2], s[3, 4], s[0, 0] = 0.9, 0.8, 0.7
    i, j, v = superpoint_correspondences(s, 3)
    assert set(zip(i.tolist(), j.tolist(), strict=True)) == {(1, 2), (3, 4), (0, 0)}
    assert (v[:-1] >= v[1:]).all()


def test_weighted_svd_recovers_a_pose_and_ignores_zero_weights():
    rng = np.random.default_rng(2)
    T = torch.from_numpy(random_pose(rng))
    src = torch.from_numpy(rng.random((30, 3)))
    tgt = apply(T, src)
    tgt[:10] += 5.0  # outliers with zero weight
    w = torch.ones(30, dtype=torch.float64)
    w[:10] = 0
    torch.testing.assert_close(weighted_svd(src, tgt, w), T, atol=1e-8, rtol=1e-8)
    Tb = weighted_svd(src[None].repeat(3, 1, 1), tgt[None].repeat(3, 1, 1), w[None].repeat(3, 1))
    assert Tb.shape == (3, 4, 4)


def test_local_to_global_registration_with_forty_percent_outliers():
    rng = np.random.default_rng(3)
    T = torch.from_numpy(random_pose(rng, 2.0))
    n_patch, k = 20, 6
    src = torch.from_numpy(rng.random((n_patch, k, 3)) * 3)
    tgt = apply(T, src) + torch.from_numpy(rng.normal(0, 0.005, (n_patch, k, 3)))
    bad = rng.random(n_patch) < 0.4
    tgt[torch.from_numpy(bad)] = torch.from_numpy(rng.random((int(bad.sum()), k, 3)) * 3)
    w = torch.ones(n_patch, k, dtype=torch.float64)
    H, cnt = local_to_global(src, tgt, w, src.reshape(-1, 3), tgt.reshape(-1, 3), w.reshape(-1), 0.05, 5, keep=3)
    assert H.shape[1:] == (4, 4)
    assert int(cnt[0]) >= int((~bad).sum()) * k - 2
    err = (apply(H[0], src.reshape(-1, 3)) - apply(T, src.reshape(-1, 3))).norm(dim=-1).max()
    assert float(err) < 0.02


def test_local_to_global_with_too_few_correspondences():
    e = torch.zeros((0, 3), dtype=torch.float64)
    H, c = local_to_global(e[None], e[None], torch.zeros((1, 0), dtype=torch.float64), e, e,
                           torch.zeros(0, dtype=torch.float64), 0.1)
    assert len(H) == 0 and len(c) == 0
