"""Diffusion denoising of the superpoint correlation matrix.

The correlation map of :mod:`engine.odin.attention` is taken as a noisy observation of the true
correlation, whose ground truth is the normalised patch-overlap matrix (:mod:`engine.odin.losses`).
Samples live in ``[-1, 1]`` (``x = 2 h - 1``); the forward process is
``x_k = sqrt(abar_k) x_0 + sqrt(1 - abar_k) eps`` with a cosine schedule of ``K`` steps.

The denoiser ``g(x_k, k | C, F^P, F^Q)`` predicts ``x_0`` (as logits of ``h_0``) and updates the superpoint
features it is conditioned on:

* feature update: each superpoint aggregates the other cloud's features weighted by a softmax of the
  current sample ``x_k`` along its row (column), and adds an MLP of ``[F, aggregate, time]`` to its
  features (the updated features are trained with the overlap-aware circle loss);
* a small UNet (three levels, 2D convolutions over the ``Np x Nq`` matrix, whose rows and columns are in
  Morton order so neighbouring entries are neighbouring superpoint pairs, a neighbourhood-consensus
  prior) on the channels ``[x_k, 2 C - 1, correlation of the updated features]``, conditioned on the
  updated features through per-row and per-column projections added to the first feature map, and on the
  time step through FiLM.

Inference starts from the observed correlation noised to step ``k_s`` (``denoise_start * K``) with seeded
noise and runs a few deterministic DDIM steps down to 0.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from engine.odin.attention import gaussian_correlation


def cosine_schedule(steps: int, s: float = 0.008) -> torch.Tensor:
    """``abar_k`` for ``k = 0..steps`` (``abar_0 = 1``), the cosine schedule of Nichol & Dhariwal."""
    k = torch.arange(steps + 1, dtype=torch.float64)
    f = torch.cos(((k / steps) + s) / (1 + s) * math.pi / 2) ** 2
    abar = (f / f[0]).clamp(min=1e-5, max=1.0)
    return abar.float()


def time_embedding(k: torch.Tensor, dim: int, steps: int) -> torch.Tensor:
    from engine.odin.attention import sinusoidal

    return sinusoidal(k.float() / steps * 1000.0, dim)


class _ConvBlock(nn.Module):
    def __init__(self, cin: int, cout: int, tdim: int, stride: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, stride=stride, padding=1)
        self.norm = nn.GroupNorm(min(4, cout), cout)
        self.film = nn.Linear(tdim, 2 * cout)

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        h = self.norm(self.conv(x))
        g, b = self.film(t).chunk(2, dim=-1)
        return nn.functional.silu(h * (1 + g[:, :, None, None]) + b[:, :, None, None])


class CorrelationDenoiser(nn.Module):
    """The denoiser ``g``: returns ``(logits of h_0 (Np, Nq), updated fp, updated fq)``."""

    abar: torch.Tensor

    def __init__(self, d_feat: int, channels: tuple[int, int, int] = (8, 16, 32), steps: int = 50, tdim: int = 32):
        super().__init__()
        c0, c1, c2 = channels
        self.steps, self.tdim = steps, tdim
        self.register_buffer("abar", cosine_schedule(steps))
        self.t_mlp = nn.Sequential(nn.Linear(tdim, tdim), nn.SiLU(), nn.Linear(tdim, tdim))
        self.val = nn.Linear(d_feat, d_feat)
        self.upd = nn.Sequential(nn.Linear(2 * d_feat + tdim, d_feat), nn.ReLU(), nn.Linear(d_feat, d_feat))
        self.attn_scale = nn.Parameter(torch.tensor(4.0))
        self.row = nn.Linear(d_feat, c0)
        self.col = nn.Linear(d_feat, c0)
        self.inp = nn.Conv2d(3, c0, 3, padding=1)
        self.e0 = _ConvBlock(c0, c0, tdim)
        self.e1 = _ConvBlock(c0, c1, tdim, stride=2)
        self.e2 = _ConvBlock(c1, c2, tdim, stride=2)
        self.mid = _ConvBlock(c2, c2, tdim)
        self.d1 = _ConvBlock(c2 + c1, c1, tdim)
        self.d0 = _ConvBlock(c1 + c0, c0, tdim)
        self.out = nn.Conv2d(c0, 1, 1)
        last = self.upd[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def update_features(self, x: torch.Tensor, fp: torch.Tensor, fq: torch.Tensor, t: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        a = self.attn_scale * x
        agg_p = torch.softmax(a, dim=1) @ self.val(fq)
        agg_q = torch.softmax(a, dim=0).T @ self.val(fp)
        tp = t.expand(len(fp), -1)
        tq = t.expand(len(fq), -1)
        fp2 = fp + self.upd(torch.cat([fp, agg_p, tp], 1))
        fq2 = fq + self.upd(torch.cat([fq, agg_q, tq], 1))
        return fp2, fq2

    def forward(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor, fp: torch.Tensor, fq: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One denoising evaluation at step ``k`` (a 0-d integer tensor) of the sample ``x`` ``(Np, Nq)``."""
        t = self.t_mlp(time_embedding(k.reshape(1), self.tdim, self.steps))  # (1, tdim)
        fp2, fq2 = self.update_features(x, fp, fq, t)
        sim = gaussian_correlation(fp2, fq2)
        np_, nq = x.shape
        img = torch.stack([x, 2.0 * cond - 1.0, 2.0 * sim - 1.0])[None]  # (1, 3, Np, Nq)
        ph, pw = (-np_) % 4, (-nq) % 4
        img = nn.functional.pad(img, (0, pw, 0, ph))
        cond_map = self.row(fp2).T[:, :, None] + self.col(fq2).T[:, None, :]  # (c0, Np, Nq)
        cond_map = nn.functional.pad(cond_map, (0, pw, 0, ph))[None]
        h0 = self.e0(self.inp(img) + cond_map, t)
        h1 = self.e1(h0, t)
        h2 = self.mid(self.e2(h1, t), t)
        u1 = nn.functional.interpolate(h2, size=h1.shape[-2:], mode="nearest")
        u1 = self.d1(torch.cat([u1, h1], 1), t)
        u0 = nn.functional.interpolate(u1, size=h0.shape[-2:], mode="nearest")
        u0 = self.d0(torch.cat([u0, h0], 1), t)
        logits = self.out(u0)[0, 0, :np_, :nq]
        return logits, fp2, fq2

    # ------------------------------------------------------------------ diffusion
    def q_sample(self, x0: torch.Tensor, k: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Forward process ``x_k`` from ``x_0``."""
        a = self.abar[k]
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    @torch.no_grad()
    def sample(
        self, cond: torch.Tensor, fp: torch.Tensor, fq: torch.Tensor, steps: int, start: float,
        generator: torch.Generator,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Denoise the observed correlation ``cond`` (in ``[0, 1]``): noise it to step ``start * K`` and run
        ``steps`` DDIM steps (eta 0). Returns ``(h_0 in [0, 1], fp, fq)`` of the last step."""
        K = self.steps
        ks = max(1, min(K, int(round(start * K))))
        x0_obs = 2.0 * (cond / cond.max().clamp(min=1e-12)) - 1.0
        noise = torch.randn(cond.shape, generator=generator)
        x = self.q_sample(x0_obs, torch.tensor(ks), noise)
        grid = torch.linspace(ks, 0, max(steps, 1) + 1).round().long()
        h0, fp2, fq2 = (cond, fp, fq)
        for a, b in zip(grid[:-1].tolist(), grid[1:].tolist(), strict=True):
            logits, fp2, fq2 = self.forward(x, torch.tensor(a), cond, fp, fq)
            h0 = torch.sigmoid(logits)
            x0 = 2.0 * h0 - 1.0
            ab_a, ab_b = self.abar[a], self.abar[b]
            eps = (x - ab_a.sqrt() * x0) / (1 - ab_a).sqrt().clamp(min=1e-6)
            x = ab_b.sqrt() * x0 + (1 - ab_b).sqrt() * eps
        return h0, fp2, fq2
