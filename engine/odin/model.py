"""The ODIN network: backbone, attention streams, correlation denoiser, point matching; its training
forward pass and inference with overlap reintegration.

Inference on one pair (:meth:`OdinNet.register`):

1. KPConv-FPN on both pyramids; geometric structure embeddings; shared geometric self-attention.
2. Iteration ``0..I``: anchors from the overlap mask (all anchors first), stream A and stream B, the
   masked correlation map, diffusion denoising, superpoint correspondences, Sinkhorn point matching,
   mutual top-k, local-to-global registration; the overlap under the best pose becomes the next
   iteration's anchors and prior.

Poses are ``target_from_source`` (``p_target = T p_source``) in the scan frames; the network itself works
in network units (:mod:`engine.odin.pyramid`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from engine.odin.attention import OdinAttention, geometric_embedding, overlap_prior
from engine.odin.config import InferenceConfig, LossConfig, ModelConfig
from engine.odin.diffusion import CorrelationDenoiser
from engine.odin.kpconv import KPConvFPN
from engine.odin.losses import circle_loss, denoise_loss, fine_labels, fine_loss
from engine.odin.matching import PointMatcher, local_to_global, mutual_topk, superpoint_correspondences
from engine.odin.overlap import OverlapEstimate, estimate_overlap
from engine.odin.pyramid import Pyramid, TorchPyramid, build_pyramid, superpoint_scale


# ----------------------------------------------------------------------------------------------- pairs
@dataclass
class PreparedPair:
    """Both clouds' pyramids (sharing the superpoint scale)."""

    source: Pyramid
    target: Pyramid
    scale: float


def prepare_pair(
    source_fine: np.ndarray, source_dense: np.ndarray, source_features: np.ndarray | None,
    target_fine: np.ndarray, target_dense: np.ndarray, target_features: np.ndarray | None,
    unit: float, config: ModelConfig,
) -> PreparedPair:
    """Pyramids of a pair (see :func:`engine.odin.pyramid.build_pyramid`)."""
    s = superpoint_scale(np.asarray(source_dense) / unit, np.asarray(target_dense) / unit, 1.0, config)
    ps = build_pyramid(source_fine, source_dense, source_features, unit, config, s)
    pt = build_pyramid(target_fine, target_dense, target_features, unit, config, s)
    return PreparedPair(ps, pt, s)


def network_transform(T: np.ndarray, src: Pyramid, tgt: Pyramid) -> np.ndarray:
    """A scan-frame ``target_from_source`` expressed between the two clouds' network coordinates."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = (R @ src.centre + t - tgt.centre) / src.unit
    return out


def metric_transform(Tn: np.ndarray, src: Pyramid, tgt: Pyramid) -> np.ndarray:
    """Inverse of :func:`network_transform`."""
    R, tn = Tn[:3, :3], Tn[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = tn * src.unit + tgt.centre - R @ src.centre
    return out


# --------------------------------------------------------------------------------------------- outputs
@dataclass
class IterationResult:
    """What one pass (one overlap iteration) produced; poses in the scan frames."""

    hypotheses: np.ndarray  # (H, 4, 4) best first
    inliers: np.ndarray  # (H,) inlier correspondences of each hypothesis
    source_points: np.ndarray  # (C, 3) dense correspondences, scan frames
    target_points: np.ndarray
    confidence: np.ndarray  # (C,)
    superpoint_correspondences: int
    overlap: OverlapEstimate | None = None  # under hypotheses[0]
    anchors: tuple[int, int] = (0, 0)  # anchors used by this iteration (source, target)


@dataclass
class Encoded:
    sp_p: torch.Tensor
    sp_q: torch.Tensor
    dense_p: torch.Tensor
    dense_q: torch.Tensor
    rpe_p: torch.Tensor
    rpe_q: torch.Tensor
    x_p: torch.Tensor
    x_q: torch.Tensor
    tp: TorchPyramid = field(repr=False)
    tq: TorchPyramid = field(repr=False)


class OdinNet(nn.Module):
    """The whole network (a few MB of weights)."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config or ModelConfig()
        c = self.config
        self.backbone = KPConvFPN(c)
        self.attention = OdinAttention(c)
        self.denoiser = CorrelationDenoiser(c.d_model, c.denoiser_channels, c.diffusion_steps)
        self.matcher = PointMatcher(c.dense_dim)

    # ----------------------------------------------------------------------- shared parts
    def encode(self, pair: PreparedPair) -> Encoded:
        c = self.config
        tp, tq = pair.source.tensors(), pair.target.tensors()
        sp_p, dense_p = self.backbone(tp, pair.scale)
        sp_q, dense_q = self.backbone(tq, pair.scale)
        sigma_d = c.sigma_d * c.level_factors[3] * pair.scale
        with torch.no_grad():
            rpe_p = geometric_embedding(tp.points[3], sigma_d, c.sigma_a_deg, c.angle_k, c.embed_dim)
            rpe_q = geometric_embedding(tq.points[3], sigma_d, c.sigma_a_deg, c.angle_k, c.embed_dim)
        x_p, x_q = self.attention.shared_features(sp_p, sp_q, rpe_p, rpe_q)
        return Encoded(sp_p, sp_q, dense_p, dense_q, rpe_p, rpe_q, x_p, x_q, tp, tq)

    def correlate(
        self, enc: Encoded, anchor_p: torch.Tensor, anchor_q: torch.Tensor, prior: torch.Tensor | None
    ) -> tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor], torch.Tensor,
               tuple[torch.Tensor, torch.Tensor]]:
        """Stream features, the masked correlation (normalised to max 1) and the mixed features the
        denoiser is conditioned on."""
        sa, sb = self.attention.streams(enc.x_p, enc.x_q, enc.rpe_p, enc.rpe_q, anchor_p, anchor_q)
        corr = self.attention.correlation(sa, sb, prior)
        corr = corr / corr.detach().max().clamp(min=1e-12)
        w = self.attention.stream_weight
        nrm = nn.functional.normalize
        fp = nrm((1 - w) * nrm(sb[0], dim=-1) + w * nrm(sa[0], dim=-1), dim=-1)
        fq = nrm((1 - w) * nrm(sb[1], dim=-1) + w * nrm(sa[1], dim=-1), dim=-1)
        return sa, sb, corr, (fp, fq)

    def patch_features(self, enc: Encoded, i: torch.Tensor, j: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Dense features, points and masks of the patches of superpoint pairs ``(i, j)``."""
        pi, pj = enc.tp.patches[i], enc.tq.patches[j]
        n_p, n_q = len(enc.dense_p), len(enc.dense_q)
        mp, mq = pi < n_p, pj < n_q
        wp, wq = max(int(mp.sum(1).max()), 1) if len(i) else 1, max(int(mq.sum(1).max()), 1) if len(j) else 1
        pi, pj, mp, mq = pi[:, :wp], pj[:, :wq], mp[:, :wp], mq[:, :wq]
        fpad = torch.cat([enc.dense_p, enc.dense_p.new_zeros((1, enc.dense_p.shape[1]))], 0)
        fqad = torch.cat([enc.dense_q, enc.dense_q.new_zeros((1, enc.dense_q.shape[1]))], 0)
        ppad = torch.cat([enc.tp.points[1], enc.tp.points[1].new_zeros((1, 3))], 0)
        qpad = torch.cat([enc.tq.points[1], enc.tq.points[1].new_zeros((1, 3))], 0)
        return fpad[pi], fqad[pj], ppad[pi], qpad[pj], mp, mq

    # ----------------------------------------------------------------------- training
    def training_losses(
        self, pair: PreparedPair, overlaps: np.ndarray, T_net: np.ndarray, loss_cfg: LossConfig,
        rng: np.random.Generator, prior_pose: np.ndarray | None = None, sinkhorn_iterations: int = 50,
        overlap_radius: float = 1.0, anchor_threshold: float = 0.3,
    ) -> dict[str, torch.Tensor]:
        """Losses of one training pair.

        Parameters
        ----------
        overlaps:
            Ground-truth patch-overlap matrix ``(Np, Nq)``.
        T_net:
            Ground-truth pose in network coordinates.
        prior_pose:
            A (perturbed) pose in network coordinates whose overlap gives the anchors and prior, as in a
            reintegration iteration; None: first iteration (all anchors).
        """
        enc = self.encode(pair)
        n_p, n_q = len(enc.sp_p), len(enc.sp_q)
        if prior_pose is None:
            anchor_p = torch.ones(n_p, dtype=torch.bool)
            anchor_q = torch.ones(n_q, dtype=torch.bool)
            prior = None
        else:
            est = estimate_overlap(
                pair.source.dense, pair.target.dense, pair.source.point_to_node, pair.target.point_to_node,
                n_p, n_q, prior_pose, overlap_radius,
            )
            a_p, a_q = est.anchors(anchor_threshold)
            anchor_p, anchor_q = torch.from_numpy(a_p), torch.from_numpy(a_q)
            prior = overlap_prior(torch.from_numpy(est.source_scores).float(), torch.from_numpy(est.target_scores).float())
        ov = torch.from_numpy(overlaps).float()
        sa, sb, corr, (fp, fq) = self.correlate(enc, anchor_p, anchor_q, prior)
        losses: dict[str, torch.Tensor] = {}
        losses["circle_a"] = circle_loss(sa[0], sa[1], ov, loss_cfg)
        losses["circle_b"] = circle_loss(sb[0], sb[1], ov, loss_cfg)
        # diffusion: one random step, from the ground truth or (half the time) from the observation
        target = ov / ov.max().clamp(min=1e-12)
        x0 = 2.0 * target - 1.0
        if rng.random() < 0.5:
            x0 = 2.0 * corr.detach() - 1.0
        k = torch.tensor(int(rng.integers(1, self.denoiser.steps + 1)))
        gen = torch.Generator().manual_seed(int(rng.integers(2**31)))
        noise = torch.randn(x0.shape, generator=gen)
        xk = self.denoiser.q_sample(x0, k, noise)
        logits, fp2, fq2 = self.denoiser(xk, k, corr, fp, fq)
        losses["circle_d"] = circle_loss(fp2, fq2, ov, loss_cfg)
        losses["denoise"] = denoise_loss(logits, target, loss_cfg.max_pos_weight)
        # point matching on sampled ground-truth superpoint correspondences
        cand = np.argwhere(overlaps > loss_cfg.positive_overlap)
        if len(cand):
            if len(cand) > loss_cfg.fine_correspondences:
                cand = cand[rng.choice(len(cand), loss_cfg.fine_correspondences, replace=False)]
            i, j = torch.from_numpy(cand[:, 0]), torch.from_numpy(cand[:, 1])
            f_i, f_j, p_i, p_j, mp, mq = self.patch_features(enc, i, j)
            log_z = self.matcher(f_i, f_j, mp, mq, sinkhorn_iterations)
            Tt = torch.from_numpy(T_net).float()
            p_i_t = p_i @ Tt[:3, :3].T + Tt[:3, 3]
            labels = fine_labels(p_i_t, p_j, mp, mq, loss_cfg.positive_radius)
            losses["fine"] = fine_loss(log_z, labels)
        else:
            losses["fine"] = enc.dense_p.sum() * 0.0
        losses["loss"] = (
            loss_cfg.weight_circle * (losses["circle_a"] + losses["circle_b"] + losses["circle_d"]) / 3.0
            + loss_cfg.weight_fine * losses["fine"]
            + loss_cfg.weight_denoise * losses["denoise"]
        )
        return losses

    # ----------------------------------------------------------------------- inference
    @torch.no_grad()
    def register(self, pair: PreparedPair, config: InferenceConfig | None = None, seed: int = 0
                 ) -> list[IterationResult]:
        """Register the pair; one result per overlap iteration (``I + 1`` of them), the last one final."""
        cfg = config or InferenceConfig()
        gen = torch.Generator().manual_seed(int(seed) % (2**63))
        enc = self.encode(pair)
        src, tgt = pair.source, pair.target
        n_p, n_q = len(enc.sp_p), len(enc.sp_q)
        anchor_p = torch.ones(n_p, dtype=torch.bool)
        anchor_q = torch.ones(n_q, dtype=torch.bool)
        prior: torch.Tensor | None = None
        unit = src.unit
        out: list[IterationResult] = []
        from scipy.spatial import cKDTree

        trees = (cKDTree(src.to_metric(src.dense)), cKDTree(tgt.to_metric(tgt.dense)))
        for _ in range(cfg.overlap_iterations + 1):
            _, _, corr, (fp, fq) = self.correlate(enc, anchor_p, anchor_q, prior)
            if cfg.denoise:
                scores, _, _ = self.denoiser.sample(corr, fp, fq, cfg.denoise_steps, cfg.denoise_start, gen)
                if prior is not None:
                    scores = scores * prior
            else:
                scores = corr
            i, j, _ = superpoint_correspondences(scores, cfg.superpoint_correspondences)
            f_i, f_j, p_i, p_j, mp, mq = self.patch_features(enc, i, j)
            log_z = self.matcher(f_i, f_j, mp, mq, cfg.sinkhorn_iterations, exp_domain=True)
            sel, z = mutual_topk(log_z, mp, mq, cfg.mutual_topk, cfg.confidence_threshold)
            b_idx, r_idx, c_idx = torch.nonzero(sel, as_tuple=True)
            conf = z[b_idx, r_idx, c_idx]
            ps_net = p_i[b_idx, r_idx].double().numpy()
            pt_net = p_j[b_idx, c_idx].double().numpy()
            ps_m, pt_m = src.to_metric(ps_net), tgt.to_metric(pt_net)
            # local-to-global registration in the scan frames (float64)
            B, k = sel.shape[0], sel.shape[1] * sel.shape[2]
            S = torch.from_numpy(src.to_metric(p_i.double().numpy().reshape(-1, 3))).reshape(B, -1, 3)
            Tq = torch.from_numpy(tgt.to_metric(p_j.double().numpy().reshape(-1, 3))).reshape(B, -1, 3)
            n, m = sel.shape[1], sel.shape[2]
            S = S[:, :, None, :].expand(B, n, m, 3).reshape(B, k, 3)
            Tq = Tq[:, None, :, :].expand(B, n, m, 3).reshape(B, k, 3)
            W = (z * sel).double().reshape(B, k)
            H, cnt = local_to_global(
                S, Tq, W, torch.from_numpy(ps_m), torch.from_numpy(pt_m), conf.double(),
                cfg.acceptance_radius * unit, cfg.refine_iterations, keep=cfg.hypotheses,
            )
            Hn, cn = H.numpy(), cnt.numpy()
            est = None
            if len(Hn):
                est = estimate_overlap(
                    src.to_metric(src.dense), tgt.to_metric(tgt.dense), src.point_to_node, tgt.point_to_node,
                    n_p, n_q, Hn[0], cfg.overlap_radius * unit, target_tree=trees[1], source_tree=trees[0],
                )
            out.append(IterationResult(
                Hn, cn, ps_m, pt_m, conf.double().numpy(), int(len(i)), est,
                (int(anchor_p.sum()), int(anchor_q.sum())),
            ))
            if est is None:
                break
            a_p, a_q = est.anchors(cfg.anchor_threshold)
            if not a_p.any() or not a_q.any():
                a_p, a_q = np.ones(n_p, bool), np.ones(n_q, bool)
            anchor_p, anchor_q = torch.from_numpy(a_p), torch.from_numpy(a_q)
            prior = overlap_prior(torch.from_numpy(est.source_scores).float(),
                                  torch.from_numpy(est.target_scores).float())
        return out


def count_parameters(net: nn.Module) -> int:
    return int(sum(p.numel() for p in net.parameters()))
