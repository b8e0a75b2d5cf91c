"""Baselines run side by side with Wednesday in the benchmarks (not part of the product)."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from engine.app.pipeline import Pipeline


def open3d_multiway(pipeline: Pipeline, initial: dict[str, np.ndarray], reference: str) -> tuple[dict[str, np.ndarray], float]:
    """The standard Open3D multiway recipe on the pipeline's pairwise input.

    Pose graph over the enabled pairwise edges (information matrices from the fine working copies),
    edges of the initial spanning tree certain ("odometry"), all others uncertain ("loop closures"),
    ``global_optimization`` with Levenberg-Marquardt and the line process (edge pruning threshold 0.25,
    as in the Open3D multiway tutorial). Returns the poses and the wall time.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    names = pipeline.graph.included_names()
    idx = {n: i for i, n in enumerate(names)}
    tree = set(pipeline.results["spanning_tree"].tree_edges) if "spanning_tree" in pipeline.results else set()
    fine = pipeline.resolution.fine_voxel * 2.0
    clouds = {}
    for n in names:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pipeline.working[n].fine))
        pc.normals = o3d.utility.Vector3dVector(pipeline.working[n].fine_normals)
        clouds[n] = pc
    pg = reg.PoseGraph()
    for n in names:
        pg.nodes.append(reg.PoseGraphNode(initial[n]))
    for e in pipeline.graph.enabled_edges():
        info = reg.get_information_matrix_from_point_clouds(
            clouds[e.source], clouds[e.target], fine, e.target_from_source
        )
        pg.edges.append(
            reg.PoseGraphEdge(idx[e.source], idx[e.target], e.target_from_source, info, uncertain=e.key not in tree)
        )
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=fine, edge_prune_threshold=0.25, preference_loop_closure=1.0,
        reference_node=idx[reference],
    )
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(
            pg, reg.GlobalOptimizationLevenbergMarquardt(), reg.GlobalOptimizationConvergenceCriteria(), option
        )
    poses = {n: np.asarray(pg.nodes[idx[n]].pose).copy() for n in names}
    return poses, time.perf_counter() - t0


#: Version of the full recipe's pairwise cache (``open3d_full_recipe(cache=...)``): a cache written with
#: another version, for other scans or at another voxel is recomputed. 2: point counts and the RANSAC
#: pose's information matrix stored for the overlap filter.
FULL_RECIPE_CACHE_VERSION = 2


@dataclass
class FullRecipeResult:
    """What :func:`open3d_full_recipe` returns. Pairs are ``(target, source)`` scan names: the pair's
    transform maps the second scan into the first."""

    poses: dict[str, np.ndarray]
    #: wall time, pairwise registration (as measured when the pairs were computed) + pose graph
    seconds: float
    pairwise_seconds: float
    optimization_seconds: float
    #: the pairs in the pose graph (those the overlap filter kept)
    edges: list[tuple[str, str]]
    #: the pairs the overlap filter dropped
    dropped: list[tuple[str, str]]
    #: edges left after ``global_optimization`` pruned the loop closures of small line-process weight
    edges_after_pruning: int
    #: scans the start (odometry chain or spanning tree) did not reach: they start at the identity
    unreached: list[str]
    #: whether the pairwise part came from the cache
    cached: bool


@dataclass(frozen=True)
class FullRecipeVariant:
    """One setting of :func:`open3d_full_recipe` that the benchmarks run, with its label."""

    label: str
    odometry: str
    min_overlap: float | None
    overlap_info: str = "icp"

    def kwargs(self) -> dict[str, object]:
        return {"odometry": self.odometry, "min_overlap": self.min_overlap, "overlap_info": self.overlap_info}


#: The variants of the full recipe the benchmarks run; the first is the default (the documented recipe:
#: overlap filter on; a spanning-tree start, since the scans are unordered).
FULL_RECIPE_VARIANTS: tuple[FullRecipeVariant, ...] = (
    FullRecipeVariant("spanning-tree start, overlap >= 0.3", "spanning-tree", 0.3),
    FullRecipeVariant("spanning-tree start, overlap >= 0.3 of the RANSAC pose at 1.4 v", "spanning-tree", 0.3,
                      "ransac"),
    FullRecipeVariant("spanning-tree start, no overlap filter", "spanning-tree", None),
    FullRecipeVariant("name-order odometry, overlap >= 0.3", "name-order", 0.3),
    FullRecipeVariant("name-order odometry, no overlap filter", "name-order", None),
)


def overlap_ratio(info: np.ndarray, n_source: int, n_target: int) -> float:
    """The reconstruction system's overlap measure of a pair: the information matrix's last diagonal entry
    (the number of correspondences it was computed from) over the smaller cloud's point count."""
    return float(info[5, 5]) / max(min(n_source, n_target), 1)


def open3d_full_recipe(
    scans: dict[str, np.ndarray],
    voxel: float,
    cache: str | None = None,
    odometry: str = "spanning-tree",
    min_overlap: float | None = 0.3,
    overlap_info: str = "icp",
    max_correspondence_factor: float = 1.4,
    preference_loop_closure: float = 5.0,
    edge_prune_threshold: float = 0.25,
) -> FullRecipeResult:
    """The standard Open3D multiway recipe end to end, with its own pairwise registration.

    Pairwise, every pair of scans (as in Open3D's global-registration and multiway tutorials): voxel
    downsampling at ``voxel``, normals (radius 2 v, 30 neighbours), FPFH (radius 5 v, 100 neighbours);
    RANSAC on FPFH matches (mutual filter, 3 points, edge-length 0.9 and distance 1.5 v checkers, 100k
    iterations, confidence 0.999), then point-to-plane ICP coarse to fine (1.5 v, then 0.5 v) on the
    downsampled clouds, and the information matrix of the result at 0.5 v.

    Pose graph, as in the reconstruction system (``register_fragments.py``, ``optimize_posegraph.py``):

    * overlap filter: a pair is an edge only when :func:`overlap_ratio` of its information matrix is at
      least ``min_overlap`` (0.3 there; ``None`` keeps every pair). ``overlap_info="icp"`` measures it on
      the edge's own information matrix (after ICP, at 0.5 v); ``"ransac"`` on the information matrix of
      the RANSAC pose at 1.4 v, where ``register_fragments.py`` measures it (it has no ICP at that stage);
    * ``odometry="name-order"``: consecutive scans in name order are odometry edges, certain, never
      filtered (the reconstruction system's odometry comes from the fragments themselves), and chain the
      initial poses; all other pairs are uncertain loop closures. ``"spanning-tree"``, for unordered scans:
      every pair is an uncertain loop closure and the initial poses chain the maximum spanning tree of
      the kept pairs weighted by their overlap ratio (scans it does not reach start at the identity);
    * ``global_optimization``: Levenberg-Marquardt, ``max_correspondence_distance``
      ``max_correspondence_factor * voxel`` (1.4 v), ``edge_prune_threshold`` 0.25,
      ``preference_loop_closure`` 5.0 (the reconstruction system's values for fragment registration),
      reference node 0 (the first scan in name order).

    ``cache``: an .npz path for the pairwise part (it does not depend on the pose-graph settings); a cache
    of another :data:`FULL_RECIPE_CACHE_VERSION`, other scan names or another voxel is recomputed.
    """
    import open3d as o3d

    if odometry not in ("name-order", "spanning-tree"):
        raise ValueError(f"unknown odometry {odometry!r}")
    if overlap_info not in ("icp", "ransac"):
        raise ValueError(f"unknown overlap_info {overlap_info!r}")
    reg = o3d.pipelines.registration
    with open3d_all_threads():
        names, pairs, points, t_pairs, cached = _open3d_pairs(scans, voxel, cache)
    n = len(names)
    t1 = time.perf_counter()
    certain = {(i, i + 1) for i in range(n - 1)} if odometry == "name-order" else set()
    kept: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    dropped = []
    for (i, j), (T, info, info_ransac) in sorted(pairs.items()):
        measured = info if overlap_info == "icp" else info_ransac
        if min_overlap is not None and (i, j) not in certain and overlap_ratio(measured, points[j], points[i]) < min_overlap:
            dropped.append((names[i], names[j]))
            continue
        kept[(i, j)] = (T, info)
    if odometry == "name-order":
        init = [np.eye(4)]
        for i in range(n - 1):
            init.append(init[-1] @ kept[(i, i + 1)][0])  # T maps scan i+1 into scan i
        reached = list(range(n))
    else:
        init, reached = _spanning_tree_poses(n, kept, points)
    pg = reg.PoseGraph()
    for P in init:
        pg.nodes.append(reg.PoseGraphNode(P.copy()))
    for (i, j), (T, info) in kept.items():
        pg.edges.append(reg.PoseGraphEdge(j, i, T, info, uncertain=(i, j) not in certain))
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=max_correspondence_factor * voxel, edge_prune_threshold=edge_prune_threshold,
        preference_loop_closure=preference_loop_closure, reference_node=0,
    )
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error), open3d_all_threads():
        reg.global_optimization(pg, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    poses = {nm: np.asarray(pg.nodes[k].pose).copy() for k, nm in enumerate(names)}
    t_opt = time.perf_counter() - t1
    return FullRecipeResult(
        poses=poses, seconds=t_pairs + t_opt, pairwise_seconds=t_pairs, optimization_seconds=t_opt,
        edges=[(names[i], names[j]) for i, j in kept], dropped=dropped, edges_after_pruning=len(pg.edges),
        unreached=[names[k] for k in range(n) if k not in reached], cached=cached,
    )


@contextmanager
def open3d_all_threads() -> Iterator[None]:
    """Open3D on every core for a baseline's own run. The engine limits open3d to one thread per process
    (``engine.core.o3dutil``, for bit-identical poses), and the limit is process-wide: a baseline run in the
    same process after the engine would otherwise be held to one thread while Wednesday runs its worker
    processes on all cores. The engine's limit is set again afterwards."""
    import open3d as o3d

    from engine.core.o3dutil import threads

    o3d.utility.set_max_threads(os.cpu_count() or 1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(threads())


def open3d_features(points: np.ndarray, voxel: float, fpfh: bool = True) -> tuple[Any, Any]:
    """Open3D's per-scan preparation in its pipelines and tutorials: a voxel-downsampled cloud with normals
    (radius 2 v, 30 neighbours) and its FPFH features (radius 5 v, 100 neighbours; None when not ``fpfh``)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    feat = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)) if fpfh else None
    return pc, feat


def open3d_ransac(source: Any, target: Any, source_fpfh: Any, target_fpfh: Any, voxel: float) -> Any:
    """Open3D's global registration at its documented settings: FPFH matches with the mutual filter,
    RANSAC on 3 points within 1.5 v, edge-length (0.9) and distance checkers, 100,000 iterations / 0.999."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    return reg.registration_ransac_based_on_feature_matching(
        source, target, source_fpfh, target_fpfh, True, 1.5 * voxel,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )


def _open3d_pairs(
    scans: dict[str, np.ndarray], voxel: float, cache: str | None
) -> tuple[list[str], dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]], list[int], float, bool]:
    """The full recipe's pairwise part: scan names (sorted), ``{(i, j): (T, info, info_ransac)}`` for
    ``i < j`` (T maps scan j into scan i; info: of the ICP result at 0.5 v; info_ransac: of the RANSAC
    pose at 1.4 v), the downsampled clouds' point counts, the seconds it took, and whether it was cached."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    names = sorted(scans)
    n = len(names)
    if cache and os.path.isfile(cache):
        with np.load(cache) as z:
            ok = ("version" in z and int(z["version"]) == FULL_RECIPE_CACHE_VERSION and "names" in z
                  and list(z["names"]) == names and np.isclose(float(z["voxel"]), voxel, rtol=1e-9, atol=0.0))
            if ok:
                pairs = {(int(z["i"][k]), int(z["j"][k])): (z["T"][k], z["info"][k], z["info_ransac"][k])
                         for k in range(len(z["i"]))}
                return names, pairs, [int(c) for c in z["points"]], float(z["seconds"]), True
    t0 = time.perf_counter()
    pcs, feats = [], []
    for nm in names:
        pc, feat = open3d_features(scans[nm], voxel)
        pcs.append(pc)
        feats.append(feat)
    o3d.utility.random.seed(0)
    pairs = {}
    for i in range(n):
        for j in range(i + 1, n):
            # source j into target i
            res = open3d_ransac(pcs[j], pcs[i], feats[j], feats[i], voxel)
            info_ransac = reg.get_information_matrix_from_point_clouds(pcs[j], pcs[i], 1.4 * voxel, res.transformation)
            icp = reg.registration_icp(pcs[j], pcs[i], 1.5 * voxel, res.transformation,
                                       reg.TransformationEstimationPointToPlane())
            icp = reg.registration_icp(pcs[j], pcs[i], 0.5 * voxel, icp.transformation,
                                       reg.TransformationEstimationPointToPlane())
            info = reg.get_information_matrix_from_point_clouds(pcs[j], pcs[i], 0.5 * voxel, icp.transformation)
            pairs[(i, j)] = (np.asarray(icp.transformation).copy(), np.asarray(info).copy(),
                             np.asarray(info_ransac).copy())
    points = [len(pc.points) for pc in pcs]
    t_pairs = time.perf_counter() - t0
    if cache:
        keys = sorted(pairs)
        tmp = f"{cache}.tmp.npz"
        np.savez(tmp, version=FULL_RECIPE_CACHE_VERSION, names=np.array(names), voxel=voxel, points=points,
                 i=[k[0] for k in keys], j=[k[1] for k in keys], T=[pairs[k][0] for k in keys],
                 info=[pairs[k][1] for k in keys], info_ransac=[pairs[k][2] for k in keys], seconds=t_pairs)
        os.replace(tmp, cache)
    return names, pairs, points, t_pairs, False


def _spanning_tree_poses(
    n: int, pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], points: list[int]
) -> tuple[list[np.ndarray], list[int]]:
    """Poses (scan 0 = identity) chained along the maximum spanning tree of the pairs (Prim), weighted by
    each pair's :func:`overlap_ratio`, and the scans it reaches; the others keep the identity."""
    poses: list[np.ndarray | None] = [None] * n
    poses[0] = np.eye(4)
    while True:
        best = None
        for (i, j), (T, info) in sorted(pairs.items()):
            if (poses[i] is None) == (poses[j] is None):
                continue
            w = overlap_ratio(info, points[j], points[i])
            if best is None or w > best[0]:
                best = (w, i, j, T)
        if best is None:
            break
        _, i, j, T = best  # T maps scan j into scan i
        if poses[j] is None:
            poses[j] = poses[i] @ T
        else:
            poses[i] = poses[j] @ np.linalg.inv(T)
    reached = [k for k in range(n) if poses[k] is not None]
    return [np.eye(4) if P is None else P for P in poses], reached


def ground_truth_started_edges(pipeline: Pipeline, gt: dict[str, np.ndarray], seed: int = 0) -> Pipeline:
    """A diagnostic, not a method: a branch of ``pipeline`` in which every candidate pair is registered
    as if the matcher's global registration were perfect. Each pair gets the matcher's own fine ICP (the
    same two passes, thresholds and working copies) started from the ground-truth relative pose, is
    verified and decided by the matcher's own rules (with the free-space check where the pairwise stage
    used it), and is enabled exactly when it is accepted, with fresh correspondences.

    Pairs that do not overlap stay rejected: their ground-truth pose is never an edge (it would hand the
    global stages the answer). Running the global stages on the result shows what they reach when only
    the local refinement, the verification and the data limit the edges."""
    from engine.core.geometry import invert
    from engine.matching.classical import edge_correspondences, feature_matches, polish, refine_fine
    from engine.matching.decision import Candidate, decide
    from engine.matching.verification import verify

    cfg = pipeline.config.pairwise.classical
    vcfg = pipeline.config.pairwise.verification
    v, fv = pipeline.resolution.voxel, pipeline.resolution.fine_voxel
    other = pipeline.branch(pipeline.config)
    use_fs = any(e.metrics.get("free_space_check") for e in other.graph.edges)
    for e in other.graph.edges:
        s, t = pipeline.working[e.source], pipeline.working[e.target]
        T = refine_fine(s, t, invert(gt[e.target]) @ gt[e.source], v, cfg)
        verdict = verify(s, t, T, v, fv, vcfg, level="fine")
        fm = feature_matches(s, t, cfg.max_correspondences // 4)
        cand = Candidate(T, verdict, fm.support(s, t, T, cfg.ransac_distance_factor * v), "fine")
        accepted, reason = decide(cand, vcfg, use_fs)
        if accepted:  # the matcher's last step for an accepted pair
            T = polish(s, t, T, v, cfg)
        e.target_from_source = T
        e.accepted = e.enabled = accepted
        e.reason = reason
        e.auto_disabled = False
        e.source_points, e.target_points = edge_correspondences(s, t, T, 2.0 * fv, cfg.max_correspondences, seed)
    return other


def dense_multiview_icp(
    clouds: dict[str, tuple[np.ndarray, np.ndarray]],
    initial: dict[str, np.ndarray],
    reference: str,
    max_distance: float,
    iterations: int = 40,
    tolerance: float = 1e-7,
    min_matches: int = 100,
) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """A diagnostic of what the scans themselves support: joint point-to-plane ICP of every pair of scans.

    ``clouds`` maps each scan to its points and unit normals (scan frame). Each Gauss-Newton iteration
    re-finds the nearest neighbours of every pair within ``max_distance`` under the current poses, weights
    the point-to-plane residuals with a Cauchy kernel (scale ``max_distance / 4``) and solves for a left
    increment of all poses at once, ``reference`` fixed. It stops when the largest increment (radians and
    scene units together) is below ``tolerance``.

    Started at the ground truth, it shows where the data's own optimum lies relative to the ground truth:
    a method that minimises any residual of the scans cannot be expected closer than that. Returns the
    poses and ``{"iterations", "last_step", "weighted_rms"}``."""
    import itertools

    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    from engine.core.geometry import invert, transform_points

    names = list(clouds)
    k_ref = names.index(reference)
    trees = {n: cKDTree(clouds[n][0]) for n in names}
    T = [np.asarray(initial[n], dtype=np.float64).copy() for n in names]
    c = max_distance / 4.0
    step, rms, done = np.inf, float("nan"), 0
    for it in range(1, iterations + 1):
        H = np.zeros((6 * len(names), 6 * len(names)))
        g = np.zeros(6 * len(names))
        wr2 = wsum = 0.0
        for i, j in itertools.combinations(range(len(names)), 2):
            pi, ni = clouds[names[i]]
            ps = transform_points(invert(T[i]) @ T[j], clouds[names[j]][0])
            d, idx = trees[names[i]].query(ps, distance_upper_bound=max_distance)
            m = np.isfinite(d)
            if m.sum() < min_matches:
                continue
            R, t = T[i][:3, :3], T[i][:3, 3]
            pw, qw, nw = ps[m] @ R.T + t, pi[idx[m]] @ R.T + t, ni[idx[m]] @ R.T
            r = np.einsum("ij,ij->i", pw - qw, nw)
            w = 1.0 / (1.0 + (r / c) ** 2)
            # the same left increment of both poses leaves r unchanged (the normal turns with scan i)
            Jj = np.hstack([np.cross(pw, nw), nw])
            J = {j: Jj, i: -Jj}
            for a, b in itertools.product((i, j), repeat=2):
                H[6 * a:6 * a + 6, 6 * b:6 * b + 6] += (J[a] * w[:, None]).T @ J[b]
            for a in (i, j):
                g[6 * a:6 * a + 6] += (J[a] * w[:, None]).T @ r
            wr2 += float((w * r * r).sum())
            wsum += float(w.sum())
        free = np.array([k // 6 != k_ref for k in range(len(g))])
        x = np.zeros_like(g)
        x[free] = -np.linalg.lstsq(H[np.ix_(free, free)], g[free], rcond=None)[0]
        for k in range(len(names)):
            dT = np.eye(4)
            dT[:3, :3] = Rotation.from_rotvec(x[6 * k:6 * k + 3]).as_matrix()
            dT[:3, 3] = x[6 * k + 3:6 * k + 6]
            T[k] = dT @ T[k]
        step = float(np.abs(x).max())
        rms = float(np.sqrt(wr2 / wsum)) if wsum else float("nan")
        done = it
        if step < tolerance:
            break
    return {n: T[k] for k, n in enumerate(names)}, {"iterations": done, "last_step": step, "weighted_rms": rms}
