"""The edge loss and the guidance step (engine.diffusion.guidance) against direct computations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from engine.core.geometry import invert, make_transform, random_rotation
from engine.core.geometry import so3_exp as so3_exp_np
from engine.diffusion.encoding import decode_np, encode_np, relative_to_reference
from engine.diffusion.guidance import EdgeGuidance, EdgeLoss, so3_exp
from engine.synthetic import make_pose_graph_problem


@pytest.fixture(scope="module")
def problem():
    return make_pose_graph_problem(8, 18, 0, rot_noise_deg=1.0, trans_noise=0.05, n_correspondences=60,
                                   corr_noise=0.02, scene_size=10.0)


def _loss(problem, gamma: float = 1.0) -> tuple[EdgeLoss, dict[str, int], np.ndarray]:
    idx = {n: i for i, n in enumerate(problem.names)}
    E = problem.edges
    L = EdgeLoss([idx[e.source] for e in E], [idx[e.target] for e in E], [e.source_points for e in E],
                 [e.target_points for e in E], gamma)
    gt = np.stack([problem.gt_world_from_scan[n] for n in problem.names])
    return L, idx, gt


def _perturb(P: np.ndarray, seed: int, rot: float = 0.03, trans: float = 0.2, keep: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = P.copy()
    for i in range(len(P)):
        if i != keep:
            out[i] = make_transform(so3_exp_np(rng.normal(0, rot, 3)) @ P[i][:3, :3], P[i][:3, 3] + rng.normal(0, trans, 3))
    return out


def _direct_rmse(problem, idx, P: np.ndarray) -> np.ndarray:
    out = []
    for e in problem.edges:
        rel = invert(P[idx[e.target]]) @ P[idx[e.source]]
        r = e.source_points @ rel[:3, :3].T + rel[:3, 3] - e.target_points
        out.append(np.sqrt((r * r).sum(1).mean()))
    return np.array(out)


def test_moment_rmse_equals_the_direct_rmse(problem):
    L, idx, gt = _loss(problem)
    P = _perturb(gt, 1)
    np.testing.assert_allclose(L.rmse_of_poses(P), _direct_rmse(problem, idx, P), rtol=1e-9, atol=1e-12)
    r = _direct_rmse(problem, idx, P)
    assert L.loss_of_poses(P) == pytest.approx(np.minimum(r, 1.0).sum(), rel=1e-10)
    assert L.loss_of_poses(P) > L.loss_of_poses(gt)


def test_loss_is_gauge_invariant_and_truncated(problem):
    L, _, gt = _loss(problem, gamma=0.05)
    P = _perturb(gt, 2)
    G = make_transform(random_rotation(np.random.default_rng(0)), [100.0, -3.0, 7.0])
    assert L.loss_of_poses(np.einsum("ij,njk->nik", G, P)) == pytest.approx(L.loss_of_poses(P), rel=1e-9)
    assert L.rmse_of_poses(P).max() > 0.05
    assert L.loss_of_poses(P) <= 0.05 * L.num_edges + 1e-12


def test_edges_without_correspondences_are_skipped():
    L = EdgeLoss([0, 1], [1, 2], [np.zeros((0, 3)), np.ones((5, 3))], [np.zeros((0, 3)), np.ones((5, 3))], 1.0)
    assert L.num_edges == 1 and L.skipped == 1 and L.kept == [1]


def test_derivatives_match_finite_differences(problem):
    L, _, gt = _loss(problem)
    P = torch.as_tensor(_perturb(gt, 3))
    R, t = P[:, :3, :3], P[:, :3, 3]
    mse, g, H = L.edge_derivatives(R, t)
    np.testing.assert_allclose(mse.numpy(), L.rmse(R, t).numpy() ** 2, rtol=1e-9)
    e = 4
    s, d = int(L.src[e]), int(L.dst[e])

    def f(v: torch.Tensor) -> float:
        R2, t2 = R.clone(), t.clone()
        R2[s] = so3_exp(v[0:3]) @ R[s]
        t2[s] = t[s] + v[3:6]
        R2[d] = so3_exp(v[6:9]) @ R[d]
        t2[d] = t[d] + v[9:12]
        return float(L.rmse(R2, t2)[e] ** 2)

    h = 1e-5
    eye = torch.eye(12, dtype=torch.float64)
    fd = np.array([(f(h * eye[k]) - f(-h * eye[k])) / (2 * h) for k in range(12)])
    np.testing.assert_allclose(g[e].numpy(), fd, rtol=1e-5, atol=1e-8)
    fdH = np.array([[(f(h * (eye[a] + eye[b])) - f(h * (eye[a] - eye[b])) - f(h * (eye[b] - eye[a])) + f(-h * (eye[a] + eye[b])))
                     / (4 * h * h) for b in range(12)] for a in range(12)])
    np.testing.assert_allclose(H[e].numpy(), fdH, rtol=1e-3, atol=1e-4 * np.abs(fdH).max())


def test_so3_exp_matches_numpy():
    w = np.random.default_rng(0).normal(size=(10, 3))
    w[0] = 0.0
    w[1] = 1e-9
    np.testing.assert_allclose(so3_exp(torch.as_tensor(w)).numpy(), so3_exp_np(w), atol=1e-12)


def _guidance(problem, strength: float = 1.0, iterations: int = 10):
    L, _, gt = _loss(problem)
    P = _perturb(gt, 4)
    scale = 5.0
    x = torch.as_tensor(encode_np(relative_to_reference(P, 0), scale))
    return L, x, EdgeGuidance(L, 0, scale, voxel=0.1, strength=strength, iterations=iterations), gt


def test_guidance_with_a_weak_prior_reaches_the_minimum(problem):
    L, x, G, gt = _guidance(problem)
    y = G(x, 1.0)
    assert G.value(y) < L.loss_of_poses(gt) + 1e-3
    assert G.value(y) < 0.2 * G.value(x)
    torch.testing.assert_close(y[0], x[0], rtol=0, atol=0)
    # a valid pose encoding comes back
    np.testing.assert_allclose(np.linalg.det(decode_np(y.numpy(), 5.0)[:, :3, :3]), 1.0, atol=1e-12)


def test_guidance_moves_within_the_noise_level(problem):
    L, x, G, _ = _guidance(problem)
    y_small = G(x, 1e-4)
    y_mid = G(x, 1e-2)
    d_small = float((y_small - x).abs().max())
    d_mid = float((y_mid - x).abs().max())
    assert d_small < 1e-3 < d_mid
    assert G.value(x) > G.value(y_small) > G.value(y_mid)


def test_zero_strength_is_a_no_op(problem):
    _, x, G, _ = _guidance(problem, strength=0.0)
    torch.testing.assert_close(G(x, 0.5), x, rtol=0, atol=0)
