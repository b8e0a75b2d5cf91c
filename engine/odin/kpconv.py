"""KPConv (Thomas et al., ICCV 2019) as a gather plus kernel-point correlation, and the KPConv-FPN backbone.

A KPConv output at a query point ``x`` is ``sum_k sum_m h(y_k - x, k_m) f_k W_m`` over its neighbours
``y_k`` (features ``f_k``) and the kernel points ``k_m``, with the linear correlation
``h = max(0, 1 - |y - x - k_m| / sigma)``, divided by the number of neighbours. Neighbour lists come from
:mod:`engine.odin.pyramid` (missing neighbours point at a shadow entry with zero features).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from engine.odin.config import ModelConfig
from engine.odin.pyramid import TorchPyramid


def kernel_points(n: int = 15) -> np.ndarray:
    """Deterministic kernel disposition in the unit ball: the centre and ``n - 1`` points on a shell of
    radius 0.66 (octahedron and cube directions for ``n = 15``, a Fibonacci sphere otherwise)."""
    if n < 1:
        raise ValueError("a kernel needs at least one point")
    if n == 15:
        octa = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float64)
        cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
        shell = np.concatenate([octa, cube / math.sqrt(3.0)])
    else:
        i = np.arange(n - 1) + 0.5
        phi = np.arccos(1 - 2 * i / max(n - 1, 1))
        theta = math.pi * (1 + 5**0.5) * i
        shell = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    return np.concatenate([np.zeros((1, 3)), 0.66 * shell]).astype(np.float32)


class KPConv(nn.Module):
    """Rigid KPConv with kernel radius ``radius`` and influence ``sigma`` (network units of the level).

    ``rel_scale`` at call time divides the relative positions (used when a pair's superpoint voxel was
    enlarged by ``s``), so the kernel always sees the same geometry in voxels of its level.
    """

    kernel: torch.Tensor

    def __init__(self, cin: int, cout: int, radius: float, sigma: float, n_kernel: int = 15):
        super().__init__()
        self.cin, self.cout, self.radius, self.sigma = cin, cout, float(radius), float(sigma)
        self.register_buffer("kernel", torch.from_numpy(kernel_points(n_kernel) * float(radius)))
        self.weight = nn.Parameter(torch.empty(n_kernel, cin, cout))
        nn.init.kaiming_uniform_(self.weight.view(n_kernel * cin, cout).T, a=math.sqrt(5))

    def forward(
        self, queries: torch.Tensor, support: torch.Tensor, feats: torch.Tensor | None, nbr: torch.Tensor,
        rel_scale: float = 1.0,
    ) -> torch.Tensor:
        """``(n_q, cout)`` features at ``queries`` from ``feats`` on ``support`` through ``nbr`` ``(n_q, K)``.

        ``feats`` None means a constant input of ones (``cin`` must be 1): a pure geometry convolution.
        """
        n_s = len(support)
        valid = nbr < n_s
        idx = nbr.clamp(max=max(n_s - 1, 0))
        rel = (support[idx] - queries[:, None, :]) / rel_scale  # (n, K, 3)
        d2 = (rel * rel).sum(-1, keepdim=True) + (self.kernel * self.kernel).sum(-1) - 2.0 * rel @ self.kernel.T
        w = torch.relu(1.0 - d2.clamp(min=0.0).sqrt() / self.sigma) * valid[..., None]  # (n, K, M)
        if feats is None:
            wf = w.sum(1)[:, :, None]  # (n, M, 1)
        else:
            wf = w.transpose(1, 2) @ feats[idx]  # (n, M, cin)
        out = wf.reshape(len(queries), -1) @ self.weight.reshape(-1, self.cout)
        return out / valid.sum(1, keepdim=True).clamp(min=1)


class PointNorm(nn.LayerNorm):
    """Per-point layer normalisation over the channels (cheaper on a CPU than GeoTransformer's group
    normalisation over all points, which needs transposes)."""

    def __init__(self, channels: int):
        super().__init__(channels)


class Unary(nn.Module):
    def __init__(self, cin: int, cout: int, act: bool = True):
        super().__init__()
        self.lin = nn.Linear(cin, cout)
        self.norm = PointNorm(cout)
        self.act = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(self.lin(x))
        return nn.functional.leaky_relu(x, 0.1) if self.act else x


class ResBlock(nn.Module):
    """Bottleneck residual KPConv block (unary -> KPConv -> unary, plus a shortcut; strided blocks
    max-pool the shortcut over the neighbours)."""

    def __init__(self, cin: int, cout: int, radius: float, sigma: float, n_kernel: int, strided: bool):
        super().__init__()
        mid = max(cout // 4, 8)
        self.strided = strided
        self.down = Unary(cin, mid)
        self.conv = KPConv(mid, mid, radius, sigma, n_kernel)
        self.norm = PointNorm(mid)
        self.up = Unary(mid, cout, act=False)
        self.short = Unary(cin, cout, act=False) if cin != cout else None

    def forward(self, queries: torch.Tensor, support: torch.Tensor, feats: torch.Tensor, nbr: torch.Tensor,
                rel_scale: float = 1.0) -> torch.Tensor:
        x = self.down(feats)
        x = nn.functional.leaky_relu(self.norm(self.conv(queries, support, x, nbr, rel_scale)), 0.1)
        x = self.up(x)
        if self.strided:
            valid = nbr < len(feats)
            g = feats[nbr.clamp(max=len(feats) - 1)].masked_fill(~valid[..., None], -1e6)
            sc = g.max(dim=1).values
            sc = torch.where(sc < -1e5, torch.zeros_like(sc), sc)
        else:
            sc = feats
        if self.short is not None:
            sc = self.short(sc)
        return nn.functional.leaky_relu(x + sc, 0.1)


class KPConvFPN(nn.Module):
    """KPConv-FPN backbone: returns superpoint features ``(n3, d_model)`` and dense features
    ``(n1, dense_dim)``.

    Level 0 (fine geometry, constant input) is pooled into level 1 by a strided KPConv; level 1 adds the
    embedded FPFH descriptor; two strided stages reach the superpoints; the decoder upsamples by nearest
    neighbour and fuses the skip features back to level 1.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        c = config
        f = c.level_factors
        r = [c.conv_radius * x for x in f]
        s = [c.conv_sigma * x for x in f]
        d1, d2, d3 = c.dims
        m = c.kernel_points
        self.fine_conv = KPConv(1, c.fine_dim, r[0], s[0], m)
        self.fine_norm = PointNorm(c.fine_dim)
        self.fpfh = nn.Linear(c.fpfh_dim, 32) if c.fpfh_dim > 0 else None
        self.stem = Unary(c.fine_dim + (32 if c.fpfh_dim > 0 else 0), d1)
        self.enc1 = ResBlock(d1, d1, r[1], s[1], m, strided=False)
        self.down2 = ResBlock(d1, d2, r[1], s[1], m, strided=True)
        self.enc2 = ResBlock(d2, d2, r[2], s[2], m, strided=False)
        self.down3 = ResBlock(d2, d3, r[2], s[2], m, strided=True)
        self.enc3 = ResBlock(d3, d3, r[3], s[3], m, strided=False)
        self.dec2 = Unary(d3 + d2, d2)
        self.dec1 = Unary(d2 + d1, d1)
        self.dense_out = nn.Linear(d1, c.dense_dim)
        self.coarse_out = nn.Linear(d3, c.d_model)

    def forward(self, p: TorchPyramid, scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        pts = p.points
        x = self.fine_conv(pts[1], pts[0], None, p.pools[0])
        x = nn.functional.leaky_relu(self.fine_norm(x), 0.1)
        if self.fpfh is not None:
            x = torch.cat([x, self.fpfh(p.features)], 1)
        x1 = self.enc1(pts[1], pts[1], self.stem(x), p.neighbours[1])
        x2 = self.down2(pts[2], pts[1], x1, p.pools[1])
        x2 = self.enc2(pts[2], pts[2], x2, p.neighbours[2], scale)
        x3 = self.down3(pts[3], pts[2], x2, p.pools[2], scale)
        x3 = self.enc3(pts[3], pts[3], x3, p.neighbours[3], scale)
        u2 = self.dec2(torch.cat([x3[p.upsamples[2]], x2], 1))
        u1 = self.dec1(torch.cat([u2[p.upsamples[1]], x1], 1))
        return self.coarse_out(x3), self.dense_out(u1)
