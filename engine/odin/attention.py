"""Attention on superpoints: geometric structure embedding, geometric self-attention, cross-attention,
explicit one-way attention, the two attention streams of ODIN and their correlation map.

Geometric self-attention (GeoTransformer, Qin et al. 2023): scores
``e_ij = (x_i W^Q)(x_j W^K + r_ij W^R)^T / sqrt(d_t)``, where ``r_ij`` embeds the distance of superpoints
``i, j`` and the angles of the triplets ``(x, i, j)`` over the ``k`` nearest neighbours ``x`` of ``i``
(sinusoidal embeddings; the angular one max-pooled over ``x``). ``r_ij`` is linear in the sinusoidal
features, so ``(x_i W^Q)(r_ij W^R)^T`` is computed as ``((x_i W^Q) W^{R T}) r_ij^T`` without ever forming
the ``(N, N, d_t)`` tensor ``r_ij W^R``; unlike GeoTransformer the angular sinusoid is max-pooled before
the (per-layer) projection ``W^R``, which is what makes that possible.

Explicit one-way attention (PEAL, Yu et al. 2023): non-anchor superpoints attend to the anchor
superpoints of the same cloud; anchors are left unchanged. Keys carry the geometric embedding relative to
the anchors (as in PEAL), which is what encodes the geometric consistency with them.

Stream A is one-way attention followed by cross-attention, stream B cross-attention on the
self-attention features. Each stream gives a Gaussian correlation ``exp(-|f_i - f_j|^2)`` of its
normalised features; the correlation map is ``(1 - w) M_B + w M_A`` with a learned ``w`` starting at 0,
multiplied by the confidence attention mask (dual-normalised confidence of the map itself, times the
overlap prior of both superpoints).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from engine.core.errors import ConfigError
from engine.odin.config import ModelConfig


def sinusoidal(x: torch.Tensor, dim: int) -> torch.Tensor:
    """``(..., dim)`` sinusoidal embedding of the values ``x`` (transformer-style frequencies)."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=x.dtype) / max(half, 1))
    ang = x[..., None] * freq
    return torch.cat([torch.sin(ang), torch.cos(ang)], -1)


def geometric_embedding(
    points: torch.Tensor, sigma_d: float, sigma_a_deg: float, k: int, dim: int
) -> torch.Tensor:
    """``(N, N, 2 dim)`` geometric structure features of superpoints ``(N, 3)``: sinusoidal pairwise
    distance (in units of ``sigma_d``) and max-pooled sinusoidal triplet angles (in units of
    ``sigma_a_deg``). Invariant to rigid motions of ``points``."""
    n = len(points)
    anc = points[None, :, :] - points[:, None, :]  # (N, N, 3): p_j - p_i
    aa = (anc * anc).sum(-1)
    d = aa.sqrt()
    e_d = sinusoidal(d / sigma_d, dim)
    kk = min(k, n - 1)
    if kk <= 0:
        return torch.cat([e_d, torch.zeros_like(e_d)], -1)
    knn = torch.topk(d, kk + 1, dim=1, largest=False).indices[:, 1:]  # (N, k), without itself
    ref = points[knn] - points[:, None, :]  # (N, k, 3)
    aa = aa[:, :, None]
    dot = torch.einsum("nkc,nmc->nmk", ref, anc)
    rr = (ref * ref).sum(-1)[:, None, :]
    angle = torch.atan2((rr * aa - dot * dot).clamp(min=0.0).sqrt(), dot)  # (N, N, k) in [0, pi]
    angle = torch.where(aa < 1e-12, torch.zeros_like(angle), angle)  # j == i: no direction
    # sinusoids of the angle from a table at 0.25 degree steps (far cheaper than evaluating them)
    bins = 720
    table = sinusoidal(torch.linspace(0.0, math.pi, bins + 1) / math.radians(sigma_a_deg), dim)
    idx = (angle * (bins / math.pi)).round().long().clamp(0, bins)
    e_a = table[idx[:, :, 0]]
    for j in range(1, kk):  # max over the k triplets, without an (N, N, k, dim) temporary
        e_a = torch.maximum(e_a, table[idx[:, :, j]])
    return torch.cat([e_d, e_a], -1)


class MultiHeadAttention(nn.Module):
    """Multi-head attention with an optional relative (geometric) embedding on the keys."""

    def __init__(self, d: int, heads: int, rpe_dim: int = 0):
        super().__init__()
        if d % heads:
            raise ConfigError(f"d_model {d} is not divisible by {heads} heads")
        self.d, self.h, self.dh = d, heads, d // heads
        self.q = nn.Linear(d, d)
        self.k = nn.Linear(d, d)
        self.v = nn.Linear(d, d)
        self.r = nn.Linear(rpe_dim, d) if rpe_dim else None

    def forward(
        self, xq: torch.Tensor, xkv: torch.Tensor, rpe: torch.Tensor | None = None,
        key_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        nq, nk = len(xq), len(xkv)
        q = self.q(xq).view(nq, self.h, self.dh)
        k = self.k(xkv).view(nk, self.h, self.dh)
        v = self.v(xkv).view(nk, self.h, self.dh)
        scores = torch.einsum("nhc,mhc->hnm", q, k)
        if rpe is not None and self.r is not None:
            w = self.r.weight.view(self.h, self.dh, -1)  # (h, dh, E)
            qw = torch.einsum("nhc,hce->nhe", q, w)
            scores = scores + torch.einsum("nhe,nme->hnm", qw, rpe)
            scores = scores + torch.einsum("nhc,hc->hn", q, self.r.bias.view(self.h, self.dh))[:, :, None]
        scores = scores / math.sqrt(self.dh)
        if key_mask is not None:
            scores = scores.masked_fill(~key_mask[None, None, :], float("-inf"))
        attn = torch.softmax(scores, dim=-1)
        return torch.einsum("hnm,mhc->nhc", attn, v).reshape(nq, self.d)


class TransformerLayer(nn.Module):
    """Attention + output projection + residual + LayerNorm, then a feed-forward block."""

    def __init__(self, d: int, heads: int, ffn_mult: int, rpe_dim: int = 0):
        super().__init__()
        self.attn = MultiHeadAttention(d, heads, rpe_dim)
        self.out = nn.Linear(d, d)
        self.norm1 = nn.LayerNorm(d)
        self.ffn = nn.Sequential(nn.Linear(d, ffn_mult * d), nn.ReLU(), nn.Linear(ffn_mult * d, d))
        self.norm2 = nn.LayerNorm(d)

    def forward(self, xq: torch.Tensor, xkv: torch.Tensor, rpe: torch.Tensor | None = None,
                key_mask: torch.Tensor | None = None) -> torch.Tensor:
        h = self.norm1(xq + self.out(self.attn(xq, xkv, rpe, key_mask)))
        return self.norm2(h + self.ffn(h))


class AttentionStack(nn.Module):
    """A sequence of ``"self"``, ``"cross"`` and ``"oneway"`` layers on the superpoints of both clouds."""

    def __init__(self, blocks: tuple[str, ...], config: ModelConfig):
        super().__init__()
        bad = [b for b in blocks if b not in ("self", "cross", "oneway")]
        if bad:
            raise ConfigError(f"unknown attention blocks {bad}")
        self.blocks = tuple(blocks)
        rpe = 2 * config.embed_dim
        d, h, m = config.d_model, config.heads, config.ffn_mult
        self.layers = nn.ModuleList(
            TransformerLayer(d, h, m, rpe if b in ("self", "oneway") else 0) for b in self.blocks
        )

    def forward(
        self, xp: torch.Tensor, xq: torch.Tensor, rpe_p: torch.Tensor, rpe_q: torch.Tensor,
        anchor_p: torch.Tensor | None = None, anchor_q: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        for b, layer in zip(self.blocks, self.layers, strict=True):
            if b == "self":
                xp, xq = layer(xp, xp, rpe_p), layer(xq, xq, rpe_q)
            elif b == "cross":
                xp = layer(xp, xq)
                xq = layer(xq, xp)
            else:
                assert isinstance(layer, TransformerLayer)
                xp = one_way(layer, xp, rpe_p, anchor_p)
                xq = one_way(layer, xq, rpe_q, anchor_q)
        return xp, xq


def one_way(layer: TransformerLayer, x: torch.Tensor, rpe: torch.Tensor, anchor: torch.Tensor | None) -> torch.Tensor:
    """Explicit one-way attention: non-anchors attend to the anchors; anchors unchanged. With no anchor
    or no non-anchor (e.g. the first iteration, all anchors) the features pass through."""
    if anchor is None or bool(anchor.all()) or not bool(anchor.any()):
        return x
    upd = layer(x, x, rpe, key_mask=anchor)
    return torch.where(anchor[:, None], x, upd)


def gaussian_correlation(fp: torch.Tensor, fq: torch.Tensor) -> torch.Tensor:
    """``exp(-|f_i - f_j|^2)`` of L2-normalised features, in ``[e^-4, 1]``."""
    fp = nn.functional.normalize(fp, dim=-1)
    fq = nn.functional.normalize(fq, dim=-1)
    return torch.exp(2.0 * (fp @ fq.T) - 2.0)


def dual_normalise(m: torch.Tensor) -> torch.Tensor:
    """Row-times-column normalisation (high where a pair is the best match both ways)."""
    return (m / m.sum(1, keepdim=True).clamp(min=1e-12)) * (m / m.sum(0, keepdim=True).clamp(min=1e-12))


def overlap_prior(o_p: torch.Tensor, o_q: torch.Tensor, floor: float = 0.1) -> torch.Tensor:
    """``(Np, Nq)`` prior from per-superpoint overlap scores in ``[0, 1]`` (all ones: no prior)."""
    a = floor + (1.0 - floor) * o_p.clamp(0, 1)
    b = floor + (1.0 - floor) * o_q.clamp(0, 1)
    return a[:, None] * b[None, :]


class OdinAttention(nn.Module):
    """Shared geometric self-attention, then stream A (one-way + cross) and stream B (cross)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.shared = AttentionStack(config.shared_blocks, config)
        self.stream_a = AttentionStack(config.stream_a_blocks, config)
        self.stream_b = AttentionStack(config.stream_b_blocks, config)
        self.out_a = nn.Linear(config.d_model, config.d_model)
        self.out_b = nn.Linear(config.d_model, config.d_model)
        #: weight of stream A (one-way) in the correlation map; starts at zero
        self.stream_weight = nn.Parameter(torch.zeros(()))

    def shared_features(self, xp: torch.Tensor, xq: torch.Tensor, rpe_p: torch.Tensor, rpe_q: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.shared(xp, xq, rpe_p, rpe_q)

    def streams(
        self, xp: torch.Tensor, xq: torch.Tensor, rpe_p: torch.Tensor, rpe_q: torch.Tensor,
        anchor_p: torch.Tensor, anchor_q: torch.Tensor,
    ) -> tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
        """Features of stream A and stream B, each ``(fp, fq)``."""
        ap, aq = self.stream_a(xp, xq, rpe_p, rpe_q, anchor_p, anchor_q)
        bp, bq = self.stream_b(xp, xq, rpe_p, rpe_q)
        return (self.out_a(ap), self.out_a(aq)), (self.out_b(bp), self.out_b(bq))

    def correlation(
        self, stream_a: tuple[torch.Tensor, torch.Tensor], stream_b: tuple[torch.Tensor, torch.Tensor],
        prior: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The masked correlation map ``(Np, Nq)`` in ``[0, 1]``."""
        w = self.stream_weight
        m = (1.0 - w) * gaussian_correlation(*stream_b) + w * gaussian_correlation(*stream_a)
        conf = dual_normalise(m.detach().clamp(min=1e-6))
        conf = torch.sqrt(conf / conf.max().clamp(min=1e-12))
        mask = conf if prior is None else conf * prior
        return m * mask
