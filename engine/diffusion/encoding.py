"""Pose encoding: rigid transforms <-> 9-vectors for the denoiser.

A pose ``T = [R | t]`` becomes ``x = [r1, r2, t / scale]`` where ``r1, r2`` are the first two columns of
``R`` (the continuous 6D representation of Zhou et al., CVPR 2019) and ``scale`` is the scene scale (the
median scan extent of :mod:`engine.matching.resolution`), so one network serves a 15 cm object and a 100 m site.
Decoding orthonormalises the two columns by Gram-Schmidt and takes their cross product as the third, so
any 9-vector decodes to a valid rigid transform, differentiably (torch).

Poses are expressed relative to the reference scan (the gauge): ``ref_from_scan = inv(world_from_ref) @
world_from_scan``; the reference itself is the identity and stays fixed.
"""

from __future__ import annotations

import numpy as np
import torch

#: length of one encoded pose
POSE_DIM = 9


def rotation_to_6d(R: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotations -> ``(..., 6)``: the first two columns, stacked."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def rotation_from_6d(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """``(..., 6)`` -> ``(..., 3, 3)`` rotations by Gram-Schmidt (differentiable; any input is valid).

    Parameters
    ----------
    x:
        Two 3-vectors ``a, b`` per row; ``b`` must not be parallel to ``a`` (a tiny ``eps`` keeps the
        result finite if it is).
    eps:
        Floor of the norms.
    """
    a, b = x[..., :3], x[..., 3:6]
    c1 = a / a.norm(dim=-1, keepdim=True).clamp(min=eps)
    b = b - (c1 * b).sum(-1, keepdim=True) * c1
    c2 = b / b.norm(dim=-1, keepdim=True).clamp(min=eps)
    c3 = torch.linalg.cross(c1, c2, dim=-1)
    return torch.stack([c1, c2, c3], dim=-1)


def encode(T: torch.Tensor, scale: float) -> torch.Tensor:
    """``(..., 4, 4)`` transforms -> ``(..., 9)`` encodings (translation divided by ``scale``)."""
    return torch.cat([rotation_to_6d(T[..., :3, :3]), T[..., :3, 3] / scale], dim=-1)


def decode_rt(x: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(..., 9)`` encodings -> rotations ``(..., 3, 3)`` and translations ``(..., 3)`` (scan units)."""
    return rotation_from_6d(x[..., :6]), x[..., 6:9] * scale


def decode(x: torch.Tensor, scale: float) -> torch.Tensor:
    """``(..., 9)`` encodings -> ``(..., 4, 4)`` rigid transforms."""
    R, t = decode_rt(x, scale)
    T = torch.zeros(x.shape[:-1] + (4, 4), dtype=x.dtype, device=x.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def relative_to_reference(poses: np.ndarray, ref: int) -> np.ndarray:
    """``(N, 4, 4)`` world-from-scan poses -> reference-from-scan poses (the reference becomes identity)."""
    P = np.asarray(poses, dtype=np.float64)
    Rr, tr = P[ref, :3, :3], P[ref, :3, 3]
    out = np.zeros_like(P)
    out[:, :3, :3] = np.einsum("ji,njk->nik", Rr, P[:, :3, :3])
    out[:, :3, 3] = np.einsum("ji,nj->ni", Rr, P[:, :3, 3] - tr)
    out[:, 3, 3] = 1.0
    out[ref] = np.eye(4)
    return out


def to_world(rel: np.ndarray, world_from_ref: np.ndarray) -> np.ndarray:
    """Inverse of :func:`relative_to_reference`: ``world_from_ref @ ref_from_scan`` for every scan."""
    return np.einsum("ij,njk->nik", np.asarray(world_from_ref, np.float64), np.asarray(rel, np.float64))


def encode_np(poses: np.ndarray, scale: float) -> np.ndarray:
    """numpy version of :func:`encode` (float64)."""
    return encode(torch.as_tensor(np.asarray(poses, np.float64)), scale).numpy()


def decode_np(x: np.ndarray, scale: float) -> np.ndarray:
    """numpy version of :func:`decode` (float64)."""
    return decode(torch.as_tensor(np.asarray(x, np.float64)), scale).numpy()


def identity_encoding(dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The encoding of the identity pose (the reference scan's constant value)."""
    return torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0], dtype=dtype)
