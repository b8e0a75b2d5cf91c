"""ODIN pairwise matcher: the learned network of :mod:`engine.odin` plus the same verification as the
classical matcher, returning a :class:`~engine.matching.result.PairResult` in the same edge form.

For a pair of prepared scans:

1. the network (shipped weights by default) gives pose hypotheses from every overlap-reintegration
   iteration (local-to-global registration on its dense correspondences), the dense correspondences
   with their Sinkhorn confidences and the estimated overlap;
2. the best few distinct hypotheses are refined by point-to-plane ICP on the dense clouds (optional) and
   scored by :func:`engine.matching.verification.verify` (overlap and free-space consistency), like the classical
   matcher; the "feature support" of a hypothesis is the number of the network's correspondences it
   explains;
3. the best hypothesis with the free-space check is the result; the best by overlap alone, if different,
   is ``alternatives[0]`` with ``"selection": "overlap"`` (the pairwise stage falls back to it when the
   free-space model does not fit the data).

The edge's correspondences are the network's dense correspondences that the final pose explains (within
twice the fine voxel, the classical matcher's inlier distance); their confidences are summarised in the
metrics (``correspondence_confidence_mean`` / ``_median`` / ``_min`` / ``_max``). Should fewer than three
survive, nearest-neighbour pairs under the final pose are stored instead (``correspondences_source``).

Configuration: ``pairwise_config.odin`` when the pairwise config has such a section (any attribute named
like a field of :class:`engine.odin.config.InferenceConfig`, plus ``weights``: a weights file, None for
the shipped ``assets/odin/odin.pt``); otherwise the defaults.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from engine.core.config import VerificationConfig
from engine.core.geometry import make_transform, pose_errors, transform_points
from engine.matching.classical import edge_correspondences, point_to_plane_icp
from engine.matching.decision import Candidate, judge
from engine.matching.level import kabsch_yaw, nearest_yaw, point_to_plane_icp_yaw
from engine.matching.preprocess import WorkingScan
from engine.matching.resolution import Resolution
from engine.matching.result import PairResult
from engine.matching.verification import verify

log = logging.getLogger(__name__)

METHOD = "odin"

_MODELS: dict[str, Any] = {}
_LOCK = threading.Lock()


def get_model(weights: str | Path | None = None) -> Any:
    """The network for ``weights`` (None: shipped), loaded once per process."""
    from engine.odin.weights import DEFAULT_WEIGHTS, load_model

    key = str(Path(weights).resolve()) if weights else str(DEFAULT_WEIGHTS)
    with _LOCK:
        net = _MODELS.get(key)
        if net is None:
            net = load_model(key)
            _MODELS[key] = net
    return net


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run with ``n`` torch threads (0: unchanged), restoring the previous setting."""
    import torch

    if n <= 0:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _fpfh(ws: WorkingScan, voxel: float) -> np.ndarray:
    """The scan's FPFH, computed here when the prepared scan carries none (``with_features=False``)."""
    f = ws.features
    if f is not None and len(f) == len(ws.coarse) and np.any(f):
        return f
    from engine.core.o3dutil import open3d

    o3d = open3d()

    from engine.core.config import ClassicalMatcherConfig

    c = ClassicalMatcherConfig()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ws.coarse))
    pc.normals = o3d.utility.Vector3dVector(ws.coarse_normals)
    feat = o3d.pipelines.registration.compute_fpfh_feature(  # type: ignore[call-arg]
        pc, o3d.geometry.KDTreeSearchParamHybrid(radius=c.feature_radius_factor * voxel, max_nn=100)
    )
    return np.asarray(feat.data).T.astype(np.float32)


def _distinct(hyps: list[tuple[np.ndarray, int, int]], limit: int, rot_deg: float, trans: float
              ) -> list[tuple[np.ndarray, int, int]]:
    keep: list[tuple[np.ndarray, int, int]] = []
    for h in sorted(hyps, key=lambda x: -x[1]):
        if all((lambda e: e[0] > rot_deg or e[1] > trans)(pose_errors(h[0], k[0])) for k in keep):
            keep.append(h)
            if len(keep) >= limit:
                break
    return keep


def _levelled(H: np.ndarray, cs: np.ndarray, ct: np.ndarray, radius: float) -> np.ndarray:
    """The 4-DoF pose nearest a network hypothesis: heading and translation by least squares on the
    correspondences ``cs -> ct`` that ``H`` explains within ``radius`` (its own rotation's heading and
    translation when fewer than three do)."""
    inl = np.linalg.norm(transform_points(H, cs) - ct, axis=1) < radius if len(cs) else np.zeros(0, bool)
    if int(inl.sum()) >= 3:
        R, t = kabsch_yaw(cs[inl], ct[inl])
    else:
        R, t = nearest_yaw(H[:3, :3]), H[:3, 3]
    return make_transform(R, t)


def register_pair(
    source: WorkingScan,
    target: WorkingScan,
    resolution: Resolution,
    pairwise_config: Any,
    seed: int = 0,
    levelled: bool = False,
) -> PairResult:
    """Register ``source`` into ``target`` with ODIN; the verified best hypothesis as a PairResult.

    Parameters
    ----------
    source, target:
        Prepared scans (:func:`engine.matching.preprocess.prepare_scan`).
    resolution:
        The working resolution (the network works in units of ``resolution.voxel``).
    pairwise_config:
        :class:`engine.core.config.PairwiseConfig` (its ``verification`` section and, if present, ``odin``).
    seed:
        Seed of the diffusion noise: the result is a deterministic function of the inputs and the seed.
    levelled:
        Both scans are levelled (:mod:`engine.matching.level`): each hypothesis is re-estimated in heading
        and translation only from the network's correspondences it explains, and refined by the 4-DoF ICP,
        so the result never tilts a scan.

    Raises
    ------
    engine.odin.weights.WeightsError
        if the weights cannot be loaded.
    """
    from engine.odin.config import InferenceConfig
    from engine.odin.model import prepare_pair

    t0 = time.perf_counter()
    odin_section = getattr(pairwise_config, "odin", None)
    cfg = InferenceConfig.from_any(odin_section)
    verification: VerificationConfig = getattr(pairwise_config, "verification", None) or VerificationConfig()
    v, fv = resolution.voxel, resolution.fine_voxel
    if len(source.coarse) < 10 or len(target.coarse) < 10:
        return PairResult(
            source.name, target.name, METHOD, np.eye(4), False,
            f"too few points to register ({len(source.coarse)} / {len(target.coarse)} at voxel {v:.4g})",
            seconds=time.perf_counter() - t0,
        )
    net = get_model(getattr(odin_section, "weights", None) if odin_section is not None else None)
    pair = prepare_pair(source.fine, source.coarse, _fpfh(source, v), target.fine, target.coarse,
                        _fpfh(target, v), v, net.config)
    with torch_threads(cfg.threads):
        iterations = net.register(pair, cfg, seed=seed)
    t_net = time.perf_counter() - t0
    final = iterations[-1]
    hyps = [(H, int(c), it) for it, r in enumerate(iterations) for H, c in zip(r.hypotheses, r.inliers, strict=True)]
    cand = _distinct(hyps, cfg.hypotheses, rot_deg=10.0, trans=3.0 * v)
    base = {
        "odin_network_seconds": t_net,
        "odin_iterations": len(iterations),
        "odin_denoise": cfg.denoise,
        "superpoint_correspondences": final.superpoint_correspondences,
        "correspondences_total": int(len(final.confidence)),
        "odin_overlap_estimate": float(final.overlap.overlap) if final.overlap else 0.0,
        "hypotheses": len(cand),
    }
    if not cand:
        return PairResult(
            source.name, target.name, METHOD, np.eye(4), False, "no consistent correspondences",
            metrics=base, seconds=time.perf_counter() - t0,
        )
    # all iterations' correspondences, for the support count
    cs = np.concatenate([r.source_points for r in iterations])
    ct = np.concatenate([r.target_points for r in iterations])
    radius = cfg.acceptance_radius * v

    def support(T: np.ndarray) -> int:
        return int((np.linalg.norm(transform_points(T, cs) - ct, axis=1) < radius).sum()) if len(cs) else 0

    cands: list[Candidate] = []
    for H, _, it in cand:
        T = _levelled(H, cs, ct, radius) if levelled else H
        if cfg.icp and levelled:
            T = point_to_plane_icp_yaw(source.coarse, target.coarse, target.coarse_normals, T,
                                       cfg.icp_distance_factor * v, cfg.icp_iterations, robust=True,
                                       tree=target.tree("coarse"))
        elif cfg.icp:
            T = point_to_plane_icp(source.coarse, target.coarse, target.coarse_normals, H,
                                   cfg.icp_distance_factor * v, cfg.icp_iterations, robust=True)
        vd = verify(source, target, T, v, fv, verification, level="fine")
        cands.append(Candidate(T, vd, support(T), iteration=it))
    min_score = float(getattr(odin_section, "min_score", 0.0) or 0.0) if odin_section is not None else 0.0
    j = judge(cands, cands, verification, min_score, support_name="correspondence support")
    primary = j.primary
    # the edge's correspondences: the network's, explained by the final pose
    thr = 2.0 * fv
    res = np.linalg.norm(transform_points(primary.T, final.source_points) - final.target_points, axis=1)
    ok = np.nonzero(res < thr)[0]
    if len(ok) > cfg.max_correspondences:
        ok = ok[np.argsort(-final.confidence[ok], kind="stable")[: cfg.max_correspondences]]
    conf = final.confidence[ok]
    if len(ok) >= 3:
        src_pts, tgt_pts = final.source_points[ok].copy(), final.target_points[ok].copy()
        corr_source = "odin"
    else:
        src_pts, tgt_pts = edge_correspondences(source, target, primary.T, thr, cfg.max_correspondences, seed)
        corr_source = "nearest-neighbour"
    metrics: dict[str, Any] = {
        **primary.verdict.as_metrics(),
        **base,
        "feature_support": primary.support,
        "inlier_count": int(len(src_pts)),
        "inlier_threshold": thr,
        "correspondences_source": corr_source,
        "correspondence_confidence_mean": float(conf.mean()) if len(conf) else None,
        "correspondence_confidence_median": float(np.median(conf)) if len(conf) else None,
        "correspondence_confidence_min": float(conf.min()) if len(conf) else None,
        "correspondence_confidence_max": float(conf.max()) if len(conf) else None,
        "odin_selected_iteration": primary.iteration,
        "levelled": levelled,
        **j.metrics,
    }
    log.debug("odin %s -> %s: %s (%s), %.2f s", source.name, target.name, j.accepted, j.reason, time.perf_counter() - t0)
    return PairResult(
        source=source.name, target=target.name, method=METHOD, target_from_source=primary.T,
        accepted=j.accepted, reason=j.reason, source_points=src_pts, target_points=tgt_pts, metrics=metrics,
        alternatives=j.alternatives, seconds=time.perf_counter() - t0,
    )


__all__ = ["METHOD", "get_model", "register_pair"]
