"""Pose encoding of the diffusion refinement (engine.diffusion.encoding): round trips, validity, gauge."""

from __future__ import annotations

import numpy as np
import torch

from engine.core.geometry import make_transform, random_rotation
from engine.diffusion import encoding as enc


def _poses(n: int, seed: int = 0, spread: float = 5.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([make_transform(random_rotation(rng), rng.normal(0, spread, 3)) for _ in range(n)])


def test_round_trip_numpy_and_torch():
    P = _poses(20)
    for scale in (0.1, 1.0, 37.0):
        x = enc.encode_np(P, scale)
        assert x.shape == (20, enc.POSE_DIM)
        np.testing.assert_allclose(enc.decode_np(x, scale), P, atol=1e-12)
        xt = enc.encode(torch.as_tensor(P), scale)
        np.testing.assert_allclose(enc.decode(xt, scale).numpy(), P, atol=1e-12)


def test_translation_is_divided_by_the_scale():
    P = _poses(3)
    x = enc.encode_np(P, 4.0)
    np.testing.assert_allclose(x[:, 6:], P[:, :3, 3] / 4.0)
    np.testing.assert_allclose(x[:, :3], P[:, :3, 0])
    np.testing.assert_allclose(x[:, 3:6], P[:, :3, 1])


def test_any_vector_decodes_to_a_rigid_transform():
    x = np.random.default_rng(1).normal(size=(500, 9))
    T = enc.decode_np(x, 2.0)
    R = T[:, :3, :3]
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(T[:, 3], np.broadcast_to([0, 0, 0, 1.0], (500, 4)))


def test_decode_is_differentiable():
    x = torch.randn(5, 9, dtype=torch.float64, requires_grad=True)
    R, t = enc.decode_rt(x, 3.0)
    (R.sum() + t.sum()).backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_relative_to_reference_and_back():
    P = _poses(6, seed=3)
    for ref in (0, 4):
        rel = enc.relative_to_reference(P, ref)
        np.testing.assert_allclose(rel[ref], np.eye(4), atol=0)
        np.testing.assert_allclose(enc.to_world(rel, P[ref]), P, atol=1e-12)
        # relative poses between scans do not depend on the gauge
        a, b = 1, 2
        np.testing.assert_allclose(np.linalg.inv(rel[a]) @ rel[b], np.linalg.inv(P[a]) @ P[b], atol=1e-12)


def test_identity_encoding():
    np.testing.assert_allclose(enc.identity_encoding(torch.float64).numpy(), enc.encode_np(np.eye(4)[None], 5.0)[0])
