"""Tests of engine.odin.losses: ground-truth patch overlaps and point matches, the losses."""

from __future__ import annotations

import numpy as np
import torch

from engine.odin.config import LossConfig
from engine.odin.losses import circle_loss, denoise_loss, fine_labels, fine_loss, patch_overlap_matrix
from tests.test_odin_util import random_pose


def test_patch_overlap_of_a_cloud_with_itself():
    rng = np.random.default_rng(0)
    p = np.stack(np.meshgrid(np.arange(12), np.arange(12), [0.0], indexing="ij"), -1).reshape(-1, 3).astype(float)
    p2n = (p[:, 0] // 4).astype(int) * 3 + (p[:, 1] // 4).astype(int)
    T = random_pose(rng, 5.0)
    q = p @ T[:3, :3].T + T[:3, 3]
    ov = patch_overlap_matrix(p, q, p2n, p2n, 9, 9, T, 0.5)
    np.testing.assert_allclose(np.diag(ov), 1.0)
    np.testing.assert_allclose(ov - np.diag(np.diag(ov)), 0.0)
    far = T.copy()
    far[:3, 3] += 1000
    assert patch_overlap_matrix(p, q, p2n, p2n, 9, 9, far, 0.5).max() == 0.0


def test_circle_loss_prefers_matching_features():
    torch.manual_seed(0)
    cfg = LossConfig()
    ov = torch.eye(20) * 0.8
    f = torch.randn(20, 32)
    good = circle_loss(f, f + 0.01 * torch.randn(20, 32), ov, cfg)
    bad = circle_loss(f, torch.randn(20, 32), ov, cfg)
    assert float(good) < float(bad)
    f.requires_grad_(True)
    circle_loss(f, torch.randn(20, 32), ov, cfg).backward()
    assert f.grad is not None and torch.isfinite(f.grad).all()
    assert float(circle_loss(f, f, torch.zeros(20, 20), cfg).detach()) == 0.0  # no positives: no loss


def test_fine_labels_use_dustbins_for_unmatched_points():
    src = torch.tensor([[[0.0, 0, 0], [5.0, 0, 0], [0, 0, 0]]])
    tgt = torch.tensor([[[0.1, 0, 0], [9.0, 9, 9]]])
    mp = torch.tensor([[True, True, False]])
    mq = torch.tensor([[True, True]])
    lab = fine_labels(src, tgt, mp, mq, 0.5)
    assert lab.shape == (1, 4, 3)
    assert lab[0, 0, 0] and lab[0, 1, 2] and lab[0, 3, 1]
    assert int(lab.sum()) == 3  # padded row 2 has no label
    lz = torch.log(torch.full((1, 4, 3), 0.5))
    torch.testing.assert_close(fine_loss(lz, lab), torch.tensor(np.log(2.0), dtype=torch.float32))


def test_denoise_loss_weights_sparse_positives():
    t = torch.zeros(10, 10)
    t[0, 0] = 1.0
    good = torch.full((10, 10), -5.0)
    good[0, 0] = 5.0
    assert float(denoise_loss(good, t, 50.0)) < float(denoise_loss(torch.zeros(10, 10), t, 50.0))
    assert float(denoise_loss(torch.full((10, 10), -5.0), t, 50.0)) > float(denoise_loss(good, t, 50.0)) * 10
