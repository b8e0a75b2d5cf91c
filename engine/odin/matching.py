"""Point matching and pose estimation (GeoTransformer's point matching module and local-to-global
registration).

* Superpoint correspondences: the top entries of the dual-normalised (denoised) correlation matrix.
* For each superpoint correspondence ``(x_i, y_i)`` the cost matrix ``F^P_{x_i} F^Q_{y_i}^T / sqrt(d)`` of
  the two patches' dense features, augmented by a row and a column holding a learnable dustbin score,
  goes through log-domain Sinkhorn; the assignment probabilities are the confidences of the candidate
  point matches.
* Mutual top-k selection in each patch pair; the union over patch pairs gives the dense correspondences.
* Local-to-global registration: one weighted-SVD hypothesis per patch pair, each scored by its inliers
  among all dense correspondences; the best few are refined on their inliers.
"""

from __future__ import annotations

import torch
from torch import nn

from engine.odin.attention import dual_normalise

_NEG = -1e4


def superpoint_correspondences(scores: torch.Tensor, k: int, dual: bool = True
                               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Indices ``(i, j)`` and scores of the ``k`` best superpoint pairs of ``scores`` ``(Np, Nq)``."""
    s = dual_normalise(scores.clamp(min=1e-12)) if dual else scores
    k = min(k, s.numel())
    val, idx = torch.topk(s.reshape(-1), k)
    keep = val > 0
    idx, val = idx[keep], val[keep]
    return idx // s.shape[1], idx % s.shape[1], val


def log_optimal_transport(
    scores: torch.Tensor, alpha: torch.Tensor, row_mask: torch.Tensor, col_mask: torch.Tensor, iterations: int,
    exp_domain: bool = False,
) -> torch.Tensor:
    """Log-domain Sinkhorn with a dustbin row and column (SuperGlue / GeoTransformer).

    Parameters
    ----------
    scores:
        ``(B, n, m)`` similarity scores.
    alpha:
        0-d dustbin score (learnable).
    row_mask, col_mask:
        ``(B, n)``, ``(B, m)`` True for real (not padded) points.
    exp_domain:
        Iterate on ``exp(z - max)`` with matrix-vector products instead of log-sum-exps (inference: the
        same fixed point, several times faster on a CPU; not for training).

    Returns
    -------
    torch.Tensor
        ``(B, n + 1, m + 1)`` log assignment matrix (padded entries very negative).
    """
    b, n, m = scores.shape
    valid = row_mask[:, :, None] & col_mask[:, None, :]
    s = scores.masked_fill(~valid, _NEG)
    bins_c = alpha.expand(b, n, 1).masked_fill(~row_mask[:, :, None], _NEG)
    bins_r = alpha.expand(b, 1, m).masked_fill(~col_mask[:, None, :], _NEG)
    corner = alpha.expand(b, 1, 1)
    z = torch.cat([torch.cat([s, bins_c], 2), torch.cat([bins_r, corner], 2)], 1)
    nr = row_mask.sum(1).float()
    nc = col_mask.sum(1).float()
    norm = -torch.log(nr + nc).clamp(min=-1e4)  # (B,)
    log_mu = torch.cat([norm[:, None].expand(b, n), (torch.log(nc.clamp(min=1)) + norm)[:, None]], 1)
    log_nu = torch.cat([norm[:, None].expand(b, m), (torch.log(nr.clamp(min=1)) + norm)[:, None]], 1)
    log_mu = log_mu.masked_fill(~torch.cat([row_mask, row_mask.new_ones((b, 1))], 1), _NEG)
    log_nu = log_nu.masked_fill(~torch.cat([col_mask, col_mask.new_ones((b, 1))], 1), _NEG)
    if exp_domain:
        zmax = z.amax(dim=(1, 2), keepdim=True)
        K = torch.exp(z - zmax)
        mu, nu = log_mu.exp(), log_nu.exp()
        ve = torch.ones_like(nu)
        ue = torch.ones_like(mu)
        for _ in range(iterations):
            ue = mu / (K @ ve[:, :, None])[:, :, 0].clamp(min=1e-30)
            ve = nu / (K.transpose(1, 2) @ ue[:, :, None])[:, :, 0].clamp(min=1e-30)
        P = ue[:, :, None] * K * ve[:, None, :]
        return torch.log(P.clamp(min=1e-30)) - norm[:, None, None]
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(iterations):
        u = log_mu - torch.logsumexp(z + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(z + u[:, :, None], dim=1)
    return z + u[:, :, None] + v[:, None, :] - norm[:, None, None]


class PointMatcher(nn.Module):
    """Sinkhorn point matching on patch pairs with a learnable dustbin."""

    def __init__(self, dim: int, dustbin: float = 1.0):
        super().__init__()
        self.dim = dim
        self.alpha = nn.Parameter(torch.tensor(float(dustbin)))

    def forward(self, fp: torch.Tensor, fq: torch.Tensor, mp: torch.Tensor, mq: torch.Tensor, iterations: int,
                exp_domain: bool = False) -> torch.Tensor:
        """Log assignments ``(B, n + 1, m + 1)`` of patch features ``fp (B, n, d)``, ``fq (B, m, d)``."""
        scores = torch.einsum("bnd,bmd->bnm", fp, fq) / self.dim**0.5
        return log_optimal_transport(scores, self.alpha, mp, mq, iterations, exp_domain)


def mutual_topk(log_z: torch.Tensor, mp: torch.Tensor, mq: torch.Tensor, k: int, threshold: float
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Mask ``(B, n, m)`` of the mutual top-k entries above ``threshold`` and their probabilities."""
    z = log_z[:, :-1, :-1].exp()
    valid = mp[:, :, None] & mq[:, None, :]
    z = z * valid
    n, m = z.shape[1], z.shape[2]
    kr, kc = min(k, m), min(k, n)
    rk = torch.topk(z, kr, dim=2).values[:, :, -1:]
    ck = torch.topk(z, kc, dim=1).values[:, -1:, :]
    sel = (z >= rk) & (z >= ck) & (z > threshold) & valid
    return sel, z


def weighted_svd(src: torch.Tensor, tgt: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Batched weighted rigid fit ``tgt ~ R src + t``; ``(..., k, 3)`` points, ``(..., k)`` weights;
    returns ``(..., 4, 4)``."""
    w = w / w.sum(-1, keepdim=True).clamp(min=1e-12)
    cs = (w[..., None] * src).sum(-2)
    ct = (w[..., None] * tgt).sum(-2)
    h = ((src - cs[..., None, :]) * w[..., None]).transpose(-1, -2) @ (tgt - ct[..., None, :])
    u, _, vt = torch.linalg.svd(h)
    v = vt.transpose(-1, -2)
    ut = u.transpose(-1, -2)
    d = torch.sign(torch.det(v @ ut))
    d = torch.where(d == 0, torch.ones_like(d), d)
    e = torch.ones(h.shape[:-2] + (3,), dtype=h.dtype)
    e[..., 2] = d
    r = v @ (e[..., :, None] * ut)
    t = ct - (r @ cs[..., None])[..., 0]
    out = torch.zeros(h.shape[:-2] + (4, 4), dtype=h.dtype)
    out[..., :3, :3] = r
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def apply(T: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """``(..., 4, 4)`` transforms on ``(..., n, 3)`` points."""
    return p @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def local_to_global(
    patch_src: torch.Tensor, patch_tgt: torch.Tensor, patch_w: torch.Tensor,
    src: torch.Tensor, tgt: torch.Tensor, w: torch.Tensor,
    radius: float, refine_iterations: int = 5, keep: int = 4, min_corr: int = 3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Local-to-global registration.

    Parameters
    ----------
    patch_src, patch_tgt, patch_w:
        ``(B, k, 3)``, ``(B, k, 3)``, ``(B, k)`` correspondences of each patch pair (weight 0 = absent).
    src, tgt, w:
        ``(C, 3)``, ``(C, 3)``, ``(C,)`` all dense correspondences and their confidences.
    radius:
        Inlier distance.
    keep:
        How many of the best hypotheses to refine and return.

    Returns
    -------
    tuple
        ``(H, 4, 4)`` refined hypotheses, best first, and their inlier counts ``(H,)`` over all
        correspondences.
    """
    if len(src) < 3:
        return torch.zeros((0, 4, 4), dtype=src.dtype), torch.zeros(0, dtype=torch.long)
    ok = (patch_w > 0).sum(1) >= min_corr
    hyps = []
    if bool(ok.any()):
        hyps.append(weighted_svd(patch_src[ok], patch_tgt[ok], patch_w[ok] + 1e-8))
    hyps.append(weighted_svd(src[None], tgt[None], w[None] + 1e-8))  # the global fit, one hypothesis more
    H = torch.cat(hyps, 0)
    res = (apply(H, src[None].expand(len(H), -1, -1)) - tgt[None]).norm(dim=-1)  # (H, C)
    score = ((res < radius).float() * w[None]).sum(1)
    order = torch.argsort(score, descending=True)[: max(keep * 4, keep)]
    H = H[order]
    for _ in range(refine_iterations):
        res = (apply(H, src[None].expand(len(H), -1, -1)) - tgt[None]).norm(dim=-1)
        inl = (res < radius).float()
        good = inl.sum(1) >= 3
        if not bool(good.any()):
            break
        Hn = weighted_svd(src[None].expand(len(H), -1, -1), tgt[None].expand(len(H), -1, -1), w[None] * inl + 1e-8)
        H = torch.where(good[:, None, None], Hn, H)
    res = (apply(H, src[None].expand(len(H), -1, -1)) - tgt[None]).norm(dim=-1)
    counts = (res < radius).sum(1)
    score = ((res < radius).float() * w[None]).sum(1)
    order = torch.argsort(score, descending=True)
    return H[order], counts[order]
