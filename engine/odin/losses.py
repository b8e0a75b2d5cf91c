"""Ground truth and losses of ODIN training.

Ground truth from a known pose (GeoTransformer):

* the patch-overlap matrix ``O`` ``(Np, Nq)``: for superpoints ``i, j``, the mean of the fraction of patch
  ``i``'s dense points with a neighbour of patch ``j`` within ``positive_radius`` and the same the other
  way; its normalised version ``O / max O`` is the clean sample of the correlation diffusion;
* dense point matches inside a pair of patches: all pairs within ``positive_radius``.

Losses:

* the overlap-aware circle loss (GeoTransformer's weighted circle loss) on superpoint features: positives
  are pairs with ``O > positive_overlap``, weighted by ``sqrt(O)``, negatives pairs with ``O = 0``;
* the point-matching loss: negative log-likelihood of the ground-truth assignments (dustbins for
  unmatched points) under the Sinkhorn log-assignment matrices;
* the denoising loss: binary cross-entropy of the denoiser's ``h_0`` logits against ``O / max O``, with
  the positives up-weighted (the matrix is sparse).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from engine.core.geometry import transform_points
from engine.odin.config import LossConfig


def patch_overlap_matrix(
    source_dense: np.ndarray, target_dense: np.ndarray, source_p2n: np.ndarray, target_p2n: np.ndarray,
    n_source: int, n_target: int, target_from_source: np.ndarray, radius: float,
) -> np.ndarray:
    """``(n_source, n_target)`` patch-overlap ratios under ``target_from_source`` (same units as the
    points)."""
    ps = transform_points(target_from_source, np.asarray(source_dense, np.float64))
    rec = cKDTree(ps).sparse_distance_matrix(
        cKDTree(np.asarray(target_dense, np.float64)), radius, output_type="ndarray"
    )
    out = np.zeros((n_source, n_target))
    if len(rec) == 0:
        return out
    a = rec["i"].astype(np.int64)
    b = rec["j"].astype(np.int64)
    cnt_s = np.bincount(source_p2n, minlength=n_source).astype(np.float64)
    cnt_t = np.bincount(target_p2n, minlength=n_target).astype(np.float64)
    ks = np.unique(a * n_target + target_p2n[b])
    cell = source_p2n[ks // n_target] * n_target + ks % n_target
    hits_s = np.bincount(cell, minlength=n_source * n_target).reshape(n_source, n_target)
    o_s = hits_s / np.maximum(cnt_s[:, None], 1)
    kt = np.unique(b * n_source + source_p2n[a])
    cell = (kt % n_source) * n_target + target_p2n[kt // n_source]
    hits_t = np.bincount(cell, minlength=n_source * n_target).reshape(n_source, n_target)
    o_t = hits_t / np.maximum(cnt_t[None, :], 1)
    return 0.5 * (o_s + o_t)


def circle_loss(fp: torch.Tensor, fq: torch.Tensor, overlaps: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """Overlap-aware circle loss on superpoint features ``fp (Np, d)``, ``fq (Nq, d)`` (normalised here)."""
    fp = torch.nn.functional.normalize(fp, dim=-1)
    fq = torch.nn.functional.normalize(fq, dim=-1)
    dist = torch.sqrt((2.0 - 2.0 * fp @ fq.T).clamp(min=1e-8))
    pos = overlaps > cfg.positive_overlap
    neg = overlaps == 0
    scales = torch.sqrt(overlaps * pos)
    with torch.no_grad():
        pw = torch.relu(dist - 1e5 * (~pos).float() - cfg.positive_optimal) * scales
        nw = torch.relu(cfg.negative_optimal - (dist + 1e5 * (~neg).float()))
    s = cfg.log_scale
    lp_r = torch.logsumexp(s * (dist - cfg.positive_margin) * pw, dim=-1)
    lp_c = torch.logsumexp(s * (dist - cfg.positive_margin) * pw, dim=-2)
    ln_r = torch.logsumexp(s * (cfg.negative_margin - dist) * nw, dim=-1)
    ln_c = torch.logsumexp(s * (cfg.negative_margin - dist) * nw, dim=-2)
    row = (pos.sum(-1) > 0) & (neg.sum(-1) > 0)
    col = (pos.sum(-2) > 0) & (neg.sum(-2) > 0)
    lr = torch.nn.functional.softplus(lp_r + ln_r) / s
    lc = torch.nn.functional.softplus(lp_c + ln_c) / s
    parts = []
    if bool(row.any()):
        parts.append(lr[row].mean())
    if bool(col.any()):
        parts.append(lc[col].mean())
    if not parts:
        return fp.sum() * 0.0
    return torch.stack(parts).mean()


def fine_labels(
    src_pts: torch.Tensor, tgt_pts: torch.Tensor, mp: torch.Tensor, mq: torch.Tensor, radius: float
) -> torch.Tensor:
    """Ground-truth assignment ``(B, n + 1, m + 1)`` of patch points already in the same frame."""
    d = torch.cdist(src_pts, tgt_pts)
    gt = (d < radius) & mp[:, :, None] & mq[:, None, :]
    b, n, m = gt.shape
    lab = torch.zeros((b, n + 1, m + 1), dtype=torch.bool)
    lab[:, :n, :m] = gt
    lab[:, :n, m] = mp & ~gt.any(2)
    lab[:, n, :m] = mq & ~gt.any(1)
    return lab


def fine_loss(log_z: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of the labelled assignments."""
    if not bool(labels.any()):
        return log_z.sum() * 0.0
    return -log_z[labels].mean()


def denoise_loss(logits: torch.Tensor, target: torch.Tensor, max_pos_weight: float) -> torch.Tensor:
    """Binary cross-entropy against the normalised overlap matrix, positives up-weighted."""
    pos = target > 0
    n_pos = int(pos.sum())
    pw = min(max_pos_weight, (target.numel() - n_pos) / max(n_pos, 1)) if n_pos else 1.0
    w = torch.where(pos, torch.full_like(target, pw), torch.ones_like(target))
    return torch.nn.functional.binary_cross_entropy_with_logits(logits, target, weight=w, reduction="sum") / w.sum()
