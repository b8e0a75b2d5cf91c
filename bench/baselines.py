"""Baselines run side by side with Wednesday in the benchmarks (not part of the product)."""

from __future__ import annotations

import time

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


def open3d_full_recipe(scans: dict[str, np.ndarray], voxel: float, cache: str | None = None,
                       odometry: str = "name-order") -> tuple[dict[str, np.ndarray], float]:
    """The standard Open3D multiway recipe end to end, with its own pairwise registration.

    As in the Open3D multiway / reconstruction-system tutorials: voxel downsampling, normals (radius 2v),
    FPFH (radius 5v); for every pair RANSAC on FPFH matches (mutual filter, edge-length and distance
    checkers, 100k iterations, confidence 0.999) then point-to-plane ICP (coarse to fine: 1.5v then 0.5v),
    information matrix from the clouds; consecutive scans (in name order) are
    odometry edges that chain the initial poses, all other pairs are uncertain loop closures; then
    ``global_optimization`` (Levenberg-Marquardt, line process, edge prune threshold 0.25). Returns the poses
    and the wall time (pairwise included). ``cache``: an .npz path to reuse the pairwise part.

    ``odometry="spanning-tree"`` is a variant for unordered scans: no pair is certain, and the initial
    poses chain the maximum spanning tree of the pairs weighted by their correspondence counts (the
    information matrices' first entry), so one wrong consecutive pair cannot break the whole result.
    """
    import os

    import open3d as o3d

    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    names = sorted(scans)
    n = len(names)
    pair_T: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    if cache and os.path.isfile(cache):
        z = np.load(cache)
        for k in range(len(z["i"])):
            pair_T[(int(z["i"][k]), int(z["j"][k]))] = (z["T"][k], z["info"][k])
        t_pairs = float(z["seconds"])
    else:
        pcs, feats = [], []
        for nm in names:
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scans[nm])).voxel_down_sample(voxel)
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
            pcs.append(pc)
            feats.append(reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)))
        o3d.utility.random.seed(0)
        for i in range(n):
            for j in range(i + 1, n):
                # source j into target i
                res = reg.registration_ransac_based_on_feature_matching(
                    pcs[j], pcs[i], feats[j], feats[i], True, 1.5 * voxel,
                    reg.TransformationEstimationPointToPoint(False), 3,
                    [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
                    reg.RANSACConvergenceCriteria(100000, 0.999),
                )
                icp = reg.registration_icp(pcs[j], pcs[i], 1.5 * voxel, res.transformation,
                                           reg.TransformationEstimationPointToPlane())
                icp = reg.registration_icp(pcs[j], pcs[i], 0.5 * voxel, icp.transformation,
                                           reg.TransformationEstimationPointToPlane())
                info = reg.get_information_matrix_from_point_clouds(pcs[j], pcs[i], 0.5 * voxel, icp.transformation)
                pair_T[(i, j)] = (np.asarray(icp.transformation).copy(), np.asarray(info).copy())
        t_pairs = time.perf_counter() - t0
        if cache:
            keys = sorted(pair_T)
            np.savez(cache, i=[k[0] for k in keys], j=[k[1] for k in keys], T=[pair_T[k][0] for k in keys],
                     info=[pair_T[k][1] for k in keys], seconds=t_pairs)
    t1 = time.perf_counter()
    pg = reg.PoseGraph()
    if odometry == "name-order":
        certain = {(i, i + 1) for i in range(n - 1)}
        init = [np.eye(4)]
        for i in range(n - 1):
            init.append(init[-1] @ pair_T[(i, i + 1)][0])  # T maps scan i+1 into scan i
    elif odometry == "spanning-tree":
        certain = set()
        init = _spanning_tree_poses(n, pair_T)
    else:
        raise ValueError(f"unknown odometry {odometry!r}")
    for P in init:
        pg.nodes.append(reg.PoseGraphNode(P.copy()))
    for (i, j), (T, info) in sorted(pair_T.items()):
        pg.edges.append(reg.PoseGraphEdge(j, i, T, info, uncertain=(i, j) not in certain))
    option = reg.GlobalOptimizationOption(max_correspondence_distance=0.5 * voxel, edge_prune_threshold=0.25,
                                          preference_loop_closure=1.0, reference_node=0)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(pg, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    poses = {nm: np.asarray(pg.nodes[k].pose).copy() for k, nm in enumerate(names)}
    return poses, t_pairs + (time.perf_counter() - t1)



def _spanning_tree_poses(n: int, pair_T: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
    """Poses (scan 0 = identity) chained along the maximum spanning tree of the pairs (Prim), weighted by
    each pair's correspondence count; scans the tree does not reach keep the identity."""
    poses: list[np.ndarray | None] = [None] * n
    poses[0] = np.eye(4)
    while True:
        best = None
        for (i, j), (T, info) in pair_T.items():
            if (poses[i] is None) == (poses[j] is None):
                continue
            w = float(info[0, 0])
            if best is None or w > best[0]:
                best = (w, i, j, T)
        if best is None:
            break
        _, i, j, T = best  # T maps scan j into scan i
        if poses[j] is None:
            poses[j] = poses[i] @ T
        else:
            poses[i] = poses[j] @ np.linalg.inv(T)
    return [np.eye(4) if P is None else P for P in poses]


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
