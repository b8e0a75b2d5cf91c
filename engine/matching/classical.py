"""Classical pairwise matcher: FPFH features, robust global registration, point-to-plane ICP, verification.

Global registration draws its hypotheses from the feature correspondences with second-order spatial
compatibility (SC^2; Chen et al., CVPR 2022) instead of random sampling: two correspondences are compatible
when they preserve their distance; the SC^2 score of a pair is the number of correspondences compatible
with both. Seeds with the highest SC^2 support each give a hypothesis from their most compatible
neighbours (weighted Kabsch). It is deterministic, which RANSAC is not.

Indoors, the hypothesis with the most feature inliers is often a confident mistake (a wall on a wall).
So the best few *distinct* hypotheses are each refined by point-to-plane ICP and scored by
:mod:`engine.matching.verification` (overlap and free-space consistency), and the best-scoring one is kept; the
others are reported as alternatives.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.distance import cdist

from engine.core.config import ClassicalMatcherConfig, VerificationConfig
from engine.core.geometry import far_anchor, invert, pose_errors, transform_points, weighted_centroids
from engine.matching.decision import Candidate, judge
from engine.matching.level import kabsch_yaw, point_to_plane_icp_yaw
from engine.matching.preprocess import WorkingScan
from engine.matching.resolution import Resolution
from engine.matching.result import PairResult
from engine.matching.verification import verify

log = logging.getLogger(__name__)

METHOD = "classical-fpfh-sc2-icp"


def kabsch(A: np.ndarray, B: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rigid fit ``R A + t ~ B``, batched over leading axes (``(..., k, 3)``)."""
    w, ca, cb = weighted_centroids(A, B, w)
    H = np.einsum("...ki,...kj->...ij", (A - ca[..., None, :]) * w[..., None], B - cb[..., None, :])
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    Ut = np.swapaxes(U, -1, -2)
    d = np.sign(np.linalg.det(V @ Ut))
    d = np.where(d == 0, 1.0, d)
    D = np.ones(U.shape[:-2] + (3,))
    D[..., 2] = d
    R = V @ (D[..., :, None] * Ut)
    t = cb - np.einsum("...ij,...j->...i", R, ca)
    return R, t


@dataclass
class FeatureMatches:
    """Nearest neighbours in FPFH space, both ways, over all points of the two working copies."""

    source_to_target: np.ndarray  # (n_source,) index of each source point's feature NN in the target
    target_to_source: np.ndarray  # (n_target,)
    ranked_source: np.ndarray  # candidate correspondences for hypothesis generation, best first
    ranked_target: np.ndarray

    def support(self, source: WorkingScan, target: WorkingScan, T: np.ndarray, radius: float) -> int:
        """How many feature matches ``T`` explains, in the weaker direction: the number of points whose
        feature nearest neighbour lies within ``radius`` of them after the transform. Planar regions have
        near-identical features everywhere, so a wall-on-wall mistake explains few matches."""
        ps = transform_points(T, source.coarse)
        a = int((np.linalg.norm(ps - target.coarse[self.source_to_target], axis=1) < radius).sum())
        pt = transform_points(invert(T), target.coarse)
        b = int((np.linalg.norm(pt - source.coarse[self.target_to_source], axis=1) < radius).sum())
        return min(a, b)


def feature_matches(source: WorkingScan, target: WorkingScan, k_max: int) -> FeatureMatches:
    """Feature nearest neighbours both ways; candidates ranked mutual first, then by Lowe's ratio
    (distinctive matches first: planar regions have near-identical FPFH everywhere)."""
    d_st, i_st = target.tree("features").query(source.features, k=2)
    _, i_ts = source.tree("features").query(target.features, k=1)
    src = np.arange(len(source.features))
    mutual = i_ts[i_st[:, 0]] == src
    ratio = d_st[:, 0] / np.maximum(d_st[:, 1], 1e-12)
    order = np.lexsort((ratio, ~mutual))[:k_max]
    return FeatureMatches(i_st[:, 0], i_ts, src[order], i_st[order, 0])


def sc2_hypotheses(
    S: np.ndarray, T: np.ndarray, thr: float, n_seeds: int = 100, k: int = 30, inlier_thr: float | None = None,
    levelled: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Hypotheses ``(h, 4, 4)`` (target_from_source) and their inlier counts, from correspondences S->T.
    ``levelled``: heading and translation only (:mod:`engine.matching.level`): two correspondences are also
    compatible only if their height difference is kept, and each hypothesis is a 4-DoF fit."""
    inlier_thr = inlier_thr or thr
    n = len(S)
    if n < 3:
        return np.zeros((0, 4, 4)), np.zeros(0, np.int64)
    C = np.abs(cdist(S, S) - cdist(T, T)) < thr
    if levelled:
        C &= np.abs((S[:, None, 2] - S[None, :, 2]) - (T[:, None, 2] - T[None, :, 2])) < thr
    C = C.astype(np.float32)
    fit = kabsch_yaw if levelled else kabsch
    np.fill_diagonal(C, 0.0)
    SC2 = C * (C @ C)
    score = SC2.sum(axis=1)
    seeds = np.argsort(-score, kind="stable")[: min(n_seeds, n)]
    k = min(k, n - 1)
    nb = np.argsort(-SC2[seeds], axis=1, kind="stable")[:, :k]
    nb = np.concatenate([seeds[:, None], nb], axis=1)
    w = np.concatenate([np.ones((len(seeds), 1)), SC2[seeds[:, None], nb[:, 1:]]], axis=1)
    w = np.maximum(w, 1e-6)
    R, t = fit(S[nb], T[nb], w)
    # refine each hypothesis once on its inliers among all correspondences
    res = np.linalg.norm(np.einsum("hij,kj->hki", R, S) + t[:, None, :] - T[None], axis=2)
    inl = res < inlier_thr
    ok = inl.sum(axis=1) >= 3
    if ok.any():
        wi = inl[ok].astype(np.float64) + 1e-9
        R2, t2 = fit(np.broadcast_to(S, (int(ok.sum()),) + S.shape), np.broadcast_to(T, (int(ok.sum()),) + T.shape), wi)
        R[ok], t[ok] = R2, t2
        res = np.linalg.norm(np.einsum("hij,kj->hki", R, S) + t[:, None, :] - T[None], axis=2)
    counts = (res < inlier_thr).sum(axis=1)
    Hs = np.tile(np.eye(4), (len(R), 1, 1))
    Hs[:, :3, :3] = R
    Hs[:, :3, 3] = t
    return Hs, counts


def _distinct(Hs: np.ndarray, counts: np.ndarray, limit: int, rot_deg: float, trans: float) -> list[int]:
    keep: list[int] = []
    for h in np.argsort(-counts, kind="stable"):
        if counts[h] < 3:
            break
        if all(
            (lambda e: e[0] > rot_deg or e[1] > trans)(pose_errors(Hs[h], Hs[j])) for j in keep
        ):
            keep.append(int(h))
            if len(keep) >= limit:
                break
    return keep


def _distinct_poses(poses: list[np.ndarray], keys: list[int], fine_voxel: float) -> list[int]:
    """``keys`` without those whose pose repeats an earlier one (within 0.1 deg and a tenth of the fine voxel):
    coarse ICP often takes several hypotheses to the same pose, and refining it twice gives the same result."""
    keep: list[int] = []
    kept: list[np.ndarray] = []
    for k, T in zip(keys, poses, strict=True):
        if all((lambda e: e[0] > 0.1 or e[1] > 0.1 * fine_voxel)(pose_errors(T, U)) for U in kept):
            keep.append(k)
            kept.append(T)
    return keep


def origin_shift(points: np.ndarray) -> np.ndarray:
    """The translation ICP subtracts from a cloud: its centroid when the cloud lies far from its frame's origin
    (:func:`engine.core.geometry.far_anchor`, radius the RMS distance from the centroid), else zero. ICP's rotation
    steps turn about the origin: far from it they are ill-conditioned (a step of a few degrees moves the
    points by metres beyond the linear model) and the registration fails."""
    if len(points) == 0:
        return np.zeros(3)
    c = points.mean(axis=0)
    return far_anchor(c, float(np.sqrt(((points - c) ** 2).sum(axis=1).mean())))


def _shifted_icp(source_pts: np.ndarray, target_pts: np.ndarray, init: np.ndarray, run: Any) -> np.ndarray:
    """``run(source, target, init)`` (an open3d ICP: target_from_source) on the clouds moved by
    :func:`origin_shift`, its result taken back to the clouds' own frames."""
    cs, ct = origin_shift(source_pts), origin_shift(target_pts)
    Ts, Tt = np.eye(4), np.eye(4)
    Ts[:3, 3], Tt[:3, 3] = cs, -ct  # source = Ts @ source', target' = Tt @ target
    init_shifted = Tt @ np.asarray(init, dtype=np.float64) @ Ts
    out = np.asarray(run(source_pts - cs, target_pts - ct, init_shifted), dtype=np.float64)
    return invert(Tt) @ out @ invert(Ts)


def point_to_plane_icp(source_pts: np.ndarray, target_pts: np.ndarray, target_normals: np.ndarray, init: np.ndarray,
                       max_dist: float, iterations: int, robust: bool = False) -> np.ndarray:
    """Point-to-plane ICP (open3d); ``robust`` adds a Tukey kernel at half the distance threshold. Clouds far
    from their origin are registered next to it (:func:`origin_shift`)."""
    from engine.core.o3dutil import open3d

    o3d = open3d()

    reg = o3d.pipelines.registration
    est = (
        reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=0.5 * max_dist))
        if robust
        else reg.TransformationEstimationPointToPlane()
    )

    def run(sp: np.ndarray, tp: np.ndarray, T0: np.ndarray) -> np.ndarray:
        s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sp))
        t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tp))
        t.normals = o3d.utility.Vector3dVector(target_normals)
        r = reg.registration_icp(
            s, t, max_dist, T0, est,
            reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iterations),
        )
        return np.asarray(r.transformation).copy()

    return _shifted_icp(source_pts, target_pts, init, run)


def refine_fine(source: WorkingScan, target: WorkingScan, T: np.ndarray, voxel: float,
                config: ClassicalMatcherConfig, levelled: bool = False,
                proceed: Callable[[np.ndarray], bool] | None = None) -> np.ndarray:
    """The matcher's fine refinement of ``T`` (target_from_source) on the fine working copies: point-to-plane
    ICP at ``icp_fine_distance_factor`` voxels, then with a Tukey kernel at ``icp_final_distance_factor``
    (``levelled``: over heading and translation only). ``proceed``: asked with the first pass's pose whether
    the second pass is worth running (when not, that pose is the result)."""
    if levelled:
        tree = target.tree("fine")
        T = point_to_plane_icp_yaw(source.fine, target.fine, target.fine_normals, T,
                                   config.icp_fine_distance_factor * voxel, config.icp_iterations, tree=tree)
        if proceed is not None and not proceed(T):
            return T
        return point_to_plane_icp_yaw(source.fine, target.fine, target.fine_normals, T,
                                      config.icp_final_distance_factor * voxel, config.icp_iterations, robust=True,
                                      tree=tree)
    T = point_to_plane_icp(source.fine, target.fine, target.fine_normals, T,
                           config.icp_fine_distance_factor * voxel, config.icp_iterations)
    if proceed is not None and not proceed(T):
        return T
    return point_to_plane_icp(source.fine, target.fine, target.fine_normals, T,
                              config.icp_final_distance_factor * voxel, config.icp_iterations, robust=True)


def polish(source: WorkingScan, target: WorkingScan, T: np.ndarray, voxel: float,
           config: ClassicalMatcherConfig) -> np.ndarray:
    """The last refinement of an accepted pair (``config.polish``): generalized ICP (plane-to-plane, each point
    with the covariance of its neighbourhood on both clouds) on the fine working copies at
    ``icp_final_distance_factor`` voxels, from the point-to-plane result ``T``. Point-to-plane uses the
    target's normals only and is biased where the two scans sample a surface differently; on the synthetic
    benchmark sets with exact ground truth this pass brings the edges closer to it (see the README).

    The pair was verified at the point-to-plane pose, and the edge's verification metrics describe that pose;
    the polish's move is recorded (``polish_rotation_deg``, ``polish_translation``). Measured on the benchmark
    sets: pairs accepted with the free-space check moved at most 2.65 deg (median 0.32 deg on 3DMatch); the
    larger moves (3.4-18.6 deg) were all on wrong pairs, 90-180 deg from the ground truth, which the global
    stages disabled. The same verification run again at the polished poses keeps the verdict of 145 of the
    148 polished poses on 3DMatch and of all 29 on the bunny; the 3 that would fail had scores of at most
    0.016 at the point-to-plane pose, and no pose that failed passes after the polish."""
    if config.polish == "none":
        return np.asarray(T, dtype=np.float64)
    from engine.core.o3dutil import open3d

    o3d = open3d()

    reg = o3d.pipelines.registration

    def run(sp: np.ndarray, tp: np.ndarray, T0: np.ndarray) -> np.ndarray:
        s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sp))
        t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tp))
        r = reg.registration_generalized_icp(
            s, t, config.icp_final_distance_factor * voxel, T0, reg.TransformationEstimationForGeneralizedICP(),
            reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=config.icp_iterations),
        )
        return np.asarray(r.transformation, dtype=np.float64).copy()

    out = _shifted_icp(source.fine, target.fine, T, run)
    if not np.isfinite(out).all():
        return np.asarray(T, dtype=np.float64)
    return out


def polish_levelled(source: WorkingScan, target: WorkingScan, T: np.ndarray, voxel: float,
                    config: ClassicalMatcherConfig) -> np.ndarray:
    """:func:`polish` for levelled scans: the symmetric (plane-to-plane) objective over heading and translation
    at ``icp_final_distance_factor`` voxels, with a Tukey kernel, so the polish never tilts a scan."""
    return point_to_plane_icp_yaw(source.fine, target.fine, target.fine_normals, T,
                                  config.icp_final_distance_factor * voxel, config.icp_iterations, robust=True,
                                  tree=target.tree("fine"), source_normals=source.fine_normals)


def edge_correspondences(
    source: WorkingScan, target: WorkingScan, T: np.ndarray, max_dist: float, limit: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour point pairs on the fine clouds under ``T`` (source frame, target frame)."""
    ps = transform_points(T, source.fine)
    d, j = target.tree("fine").query(ps, distance_upper_bound=max_dist)
    ok = np.nonzero(d < max_dist)[0]
    if len(ok) > limit:
        ok = np.sort(np.random.default_rng(seed).choice(ok, size=limit, replace=False))
    return source.fine[ok].copy(), target.fine[j[ok]].copy()


class _Clock:
    """Adds the seconds since the last lap to ``timings[step]`` (nothing when ``timings`` is None)."""

    def __init__(self, timings: dict[str, float] | None):
        self.timings = timings
        self.t = time.perf_counter()

    def lap(self, step: str) -> None:
        if self.timings is not None:
            now = time.perf_counter()
            self.timings[step] = self.timings.get(step, 0.0) + now - self.t
            self.t = now


def register_pair(
    source: WorkingScan,
    target: WorkingScan,
    resolution: Resolution,
    config: ClassicalMatcherConfig,
    verification: VerificationConfig,
    seed: int = 0,
    timings: dict[str, float] | None = None,
    levelled: bool = False,
) -> PairResult:
    """Register ``source`` into ``target``; returns the verified best hypothesis as a PairResult.

    ``levelled``: both scans are levelled (:mod:`engine.matching.level`): the hypotheses, both ICPs and the
    result are rotations about z and translations (4 DoF); the generalized-ICP polish, which would tilt, is
    not run.

    Two choices are kept: the best hypothesis scored *with* the free-space check (the result) and, if it
    differs, the best scored by overlap alone (``alternatives[0]`` with ``"selection": "overlap"``), so the
    pairwise stage can fall back when the free-space model does not fit the data.

    ``timings``: filled with the seconds of each step (``features``, ``hypotheses``, ``coarse_icp``,
    ``coarse_verify``, ``fine_icp``, ``fine_verify``, ``decision``, ``polish``, ``correspondences``), for
    profiling; the result does not depend on it.
    """
    t0 = time.perf_counter()
    clock = _Clock(timings)
    v, fv = resolution.voxel, resolution.fine_voxel
    if len(source.coarse) < 10 or len(target.coarse) < 10:
        return PairResult(
            source.name, target.name, METHOD, np.eye(4), False,
            f"too few points to register ({len(source.coarse)} / {len(target.coarse)} at voxel {v:.4g})",
            seconds=time.perf_counter() - t0,
        )
    fm = feature_matches(source, target, config.max_correspondences // 4)
    S, T = source.coarse[fm.ranked_source], target.coarse[fm.ranked_target]
    clock.lap("features")
    radius = config.ransac_distance_factor * v
    Hs, counts = sc2_hypotheses(S, T, thr=2.0 * v, inlier_thr=radius, levelled=levelled)
    cand = _distinct(Hs, counts, config.hypotheses, rot_deg=10.0, trans=3.0 * v)
    clock.lap("hypotheses")
    coarse: list[Candidate] = []
    for h in cand:
        if levelled:
            Tc = point_to_plane_icp_yaw(source.coarse, target.coarse, target.coarse_normals, Hs[h],
                                        config.icp_distance_factor * v, max(5, config.icp_iterations // 3),
                                        tree=target.tree("coarse"))
        else:
            Tc = point_to_plane_icp(source.coarse, target.coarse, target.coarse_normals, Hs[h],
                                    config.icp_distance_factor * v, max(5, config.icp_iterations // 3))
        clock.lap("coarse_icp")
        vd = verify(source, target, Tc, v, fv, verification, level="coarse")
        coarse.append(Candidate(Tc, vd, fm.support(source, target, Tc, radius), "coarse"))
        clock.lap("coarse_verify")
    base_metrics = {"feature_correspondences": len(S), "hypotheses": len(cand), "levelled": levelled}
    if not coarse:
        return PairResult(
            source.name, target.name, METHOD, np.eye(4), False, "no consistent feature correspondences",
            metrics=base_metrics, seconds=time.perf_counter() - t0,
        )

    def rejected(c: Candidate, reason: str) -> PairResult:
        """A pair refused before the fine stage, with its best coarse candidate's pose and metrics."""
        return PairResult(source.name, target.name, METHOD, c.T, False, reason,
                          metrics={**c.verdict.as_metrics(), **base_metrics, "feature_support": c.support},
                          seconds=time.perf_counter() - t0)

    best_ov = max(coarse, key=lambda c: c.verdict.overlap)
    if best_ov.verdict.overlap < 0.5 * verification.min_overlap:
        # not even the lenient coarse overlap is there: no fine stage
        return rejected(best_ov, f"coarse overlap {best_ov.verdict.overlap:.3f} too low")
    # fine ICP + fine verification: the best two with the free-space check and the best by overlap alone, among
    # the hypotheses whose feature support can still reach the acceptance floor (the fine refinement moves a
    # pose by about a voxel: it does not multiply its support), each pose refined once
    floor = config.fine_support_fraction * verification.min_inliers
    hopeful = [i for i, c in enumerate(coarse) if c.support >= floor]
    if not hopeful:
        best = max(coarse, key=lambda c: (c.support, c.verdict.overlap))
        return rejected(best, f"feature support {best.support} < {config.fine_support_fraction:g} x "
                        f"{verification.min_inliers} for every hypothesis (coarse)")
    by_vis = sorted(hopeful, key=lambda i: -coarse[i].score(True))[:2]
    by_ov = sorted(hopeful, key=lambda i: -coarse[i].score(False))[:1]
    finals: dict[int, Candidate] = {}
    chosen = list(dict.fromkeys(by_vis + by_ov))
    for i in _distinct_poses([coarse[k].T for k in chosen], chosen, fv):
        Tf = refine_fine(source, target, coarse[i].T, v, config, levelled,
                         proceed=lambda T: fm.support(source, target, T, radius) >= floor)
        clock.lap("fine_icp")
        vd = verify(source, target, Tf, v, fv, verification, level="fine")
        finals[i] = Candidate(Tf, vd, fm.support(source, target, Tf, radius), "fine")
        clock.lap("fine_verify")
    others = list(finals.values()) + [c for i, c in enumerate(coarse) if i not in finals]
    j = judge(list(finals.values()), others, verification)
    clock.lap("decision")
    primary = j.primary
    T_final = primary.T
    polish_metrics: dict[str, float] = {}
    if config.polish != "none" and levelled:  # the levelled polish: symmetric point-to-plane, 4 DoF
        for alt in [None, *j.alternatives]:
            if alt is None and (j.accepted or j.metrics.get("accepted_without_free_space")):
                T_final = polish_levelled(source, target, primary.T, v, config)
                rot, trans = pose_errors(T_final, primary.T)
                polish_metrics = {"polish_rotation_deg": rot, "polish_translation": trans}
            elif alt is not None and alt.get("selection") == "overlap" and alt.get("accepted"):
                alt["target_from_source"] = polish_levelled(source, target, np.asarray(alt["target_from_source"]),
                                                            v, config).tolist()
    if config.polish != "none" and not levelled:  # every pose that can become an edge, with or without free space
        if j.accepted or j.metrics.get("accepted_without_free_space"):
            T_final = polish(source, target, primary.T, v, config)
            rot, trans = pose_errors(T_final, primary.T)
            polish_metrics = {"polish_rotation_deg": rot, "polish_translation": trans}
        for alt in j.alternatives:
            if alt.get("selection") == "overlap" and alt.get("accepted"):
                alt["target_from_source"] = polish(source, target, np.asarray(alt["target_from_source"]), v,
                                                   config).tolist()
    clock.lap("polish")
    src_pts, tgt_pts = edge_correspondences(source, target, T_final, 2.0 * fv, config.max_correspondences, seed)
    clock.lap("correspondences")
    metrics = {
        **primary.verdict.as_metrics(),
        **base_metrics,
        "feature_support": primary.support,
        "inlier_count": len(src_pts),
        "inlier_threshold": 2.0 * fv,
        **j.metrics,
        **polish_metrics,
    }
    return PairResult(
        source=source.name,
        target=target.name,
        method=METHOD,
        target_from_source=T_final,
        accepted=j.accepted,
        reason=j.reason,
        source_points=src_pts,
        target_points=tgt_pts,
        metrics=metrics,
        alternatives=j.alternatives,
        seconds=time.perf_counter() - t0,
    )


__all__ = ["METHOD", "register_pair", "kabsch", "sc2_hypotheses", "feature_matches", "point_to_plane_icp",
           "refine_fine", "polish", "edge_correspondences"]
