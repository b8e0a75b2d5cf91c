"""The denoiser ``D_theta``: a small Transformer over the set of scans.

One token per scan: the embedding of its noisy pose encoding, of its feature vector ``psi(P_i)``
(:mod:`engine.diffusion.features`) and of the diffusion time, plus a learned marker on the reference scan
(whose pose is the identity, known exactly: the gauge). There is no positional encoding -- the scans are a
set, and the output is equivariant to their order. Padding masks let one batch hold sets of different sizes.

The network predicts the clean poses ``x_0`` (as in the paper and PoseDiffusion). Inputs and outputs are
preconditioned as in Karras et al. (EDM, NeurIPS 2022), which keeps the regression target at unit variance
at every noise level: with the noisy poses written ``y = x_0 + sigma * eps``,

    D(y, sigma) = c_skip(sigma) y + c_out(sigma) F(c_in(sigma) y, log sigma, psi)

with ``c_skip = s_d^2 / (sigma^2 + s_d^2)``, ``c_out = sigma s_d / sqrt(sigma^2 + s_d^2)``, ``c_in = 1 /
sqrt(sigma^2 + s_d^2)`` and ``s_d`` the data spread. The reference token's output is its input, exactly.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from engine.core.config import dataclass_from_dict
from engine.diffusion.encoding import POSE_DIM


@dataclass(frozen=True)
class DenoiserConfig:
    """Architecture of the denoiser (saved with the weights).

    Attributes
    ----------
    feature_dim:
        Width of the per-scan features (set by the feature extractor).
    d_model, layers, heads, ffn:
        Transformer width, depth, attention heads and feed-forward width.
    time_dim:
        Width of the sinusoidal embedding of ``log sigma``.
    sigma_data:
        Spread ``s_d`` of the clean pose encodings (preconditioning).
    """

    feature_dim: int = 50
    d_model: int = 128
    layers: int = 4
    heads: int = 4
    ffn: int = 256
    time_dim: int = 64
    sigma_data: float = 0.5

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DenoiserConfig:
        return dataclass_from_dict(cls, data, "denoiser")


def sinusoidal(u: torch.Tensor, dim: int) -> torch.Tensor:
    """``(B,)`` values -> ``(B, dim)`` sin/cos features at geometric frequencies (1 to 1000 cycles per unit)."""
    half = dim // 2
    freqs = torch.exp(torch.linspace(0.0, math.log(1000.0), half, dtype=u.dtype, device=u.device))
    a = u[:, None] * freqs[None, :]
    return torch.cat([torch.sin(a), torch.cos(a)], dim=-1)


class PoseDenoiser(nn.Module):
    """``D_theta(y, sigma, psi)``: denoised pose encodings of every scan of a set."""

    def __init__(self, config: DenoiserConfig | None = None):
        super().__init__()
        self.config = c = config or DenoiserConfig()
        d = c.d_model
        self.pose_in = nn.Linear(POSE_DIM, d)
        self.feat_in = nn.Sequential(nn.LayerNorm(c.feature_dim), nn.Linear(c.feature_dim, d), nn.SiLU(),
                                     nn.Linear(d, d))
        self.time_in = nn.Sequential(nn.Linear(c.time_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.ref_marker = nn.Parameter(torch.zeros(d))
        layer = nn.TransformerEncoderLayer(d, c.heads, c.ffn, dropout=0.0, activation="gelu", batch_first=True,
                                           norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, c.layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.out = nn.Linear(d, POSE_DIM)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(
        self,
        y: torch.Tensor,
        sigma: torch.Tensor,
        features: torch.Tensor,
        ref_mask: torch.Tensor,
        pad_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Denoise a batch of sets.

        Parameters
        ----------
        y:
            ``(B, N, 9)`` noisy pose encodings ``x_0 + sigma * eps`` (the reference token holds its clean
            value).
        sigma:
            ``(B,)`` noise levels (> 0).
        features:
            ``(B, N, feature_dim)`` per-scan features.
        ref_mask:
            ``(B, N)`` True on the reference scan of each set.
        pad_mask:
            ``(B, N)`` True on padding tokens (ignored by attention), or None.

        Returns
        -------
        torch.Tensor
            ``(B, N, 9)`` estimates of ``x_0`` (the reference token's input passed through).
        """
        sd = self.config.sigma_data
        s = sigma.to(y.dtype).reshape(-1, 1, 1)
        c_in = 1.0 / torch.sqrt(s * s + sd * sd)
        c_skip = sd * sd / (s * s + sd * sd)
        c_out = s * sd / torch.sqrt(s * s + sd * sd)
        ref = ref_mask[..., None].to(y.dtype)
        # the reference token is clean: its input is scaled as for sigma = 0
        y_in = y * (c_in * (1.0 - ref) + ref / sd)
        t_emb = self.time_in(sinusoidal(torch.log(sigma.to(y.dtype)) / 4.0, self.config.time_dim))
        h = self.pose_in(y_in) + self.feat_in(features) + t_emb[:, None, :] + ref * self.ref_marker
        h = self.encoder(h, src_key_padding_mask=pad_mask)
        F = self.out(self.norm(h))
        x0 = c_skip * y + c_out * F
        return torch.where(ref_mask[..., None], y, x0)

    def loss_weight(self, sigma: torch.Tensor) -> torch.Tensor:
        """EDM weight ``(sigma^2 + s_d^2) / (sigma s_d)^2`` making the x_0 error a unit-variance target."""
        sd = self.config.sigma_data
        return (sigma * sigma + sd * sd) / (sigma * sd) ** 2


def count_parameters(net: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)
