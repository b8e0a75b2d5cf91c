"""Pose-graph problems without point clouds (:func:`make_pose_graph_problem`): ground-truth poses, noisy and
outlier edges and optional correspondences, to test the global stages."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from engine.core.geometry import (
    make_transform,
    quaternion_to_rotation,
    so3_exp,
    so3_log,
)
from engine.synthetic.dataset import scan_name

log = logging.getLogger(__name__)


# =====================================================================================================
# Pose-graph problems
# =====================================================================================================


@dataclass
class SyntheticEdge:
    """One measured relative pose of a :class:`PoseGraphProblem`.

    Attributes
    ----------
    source, target:
        Node names.
    target_from_source:
        The measurement: the true relative pose with noise, or a random wrong pose for outliers.
    is_outlier:
        True for a wrong registration.
    true_target_from_source:
        The ground-truth relative pose.
    source_points, target_points:
        ``(K, 3)`` matched points in the source / target frames (None without correspondences):
        ``target_points ~ T @ source_points`` with ``T`` the true relative pose for inlier edges and the
        wrong measured pose for outlier edges, plus noise, except for the outlier correspondences.
    correspondence_is_outlier:
        ``(K,)`` bool flags of the outlier correspondences (None without correspondences).
    """

    source: str
    target: str
    target_from_source: np.ndarray
    is_outlier: bool
    true_target_from_source: np.ndarray
    source_points: np.ndarray | None = None
    target_points: np.ndarray | None = None
    correspondence_is_outlier: np.ndarray | None = None


@dataclass
class PoseGraphProblem:
    """A pose graph with known ground truth. Unpacks as ``gt_world_from_scan, edges``."""

    gt_world_from_scan: dict[str, np.ndarray]
    edges: list[SyntheticEdge]
    positions: np.ndarray

    @property
    def names(self) -> list[str]:
        return list(self.gt_world_from_scan)

    def __iter__(self) -> Iterator[Any]:
        return iter((self.gt_world_from_scan, self.edges))

    def to_pose_graph(self) -> Any:
        """An :class:`engine.core.graph.PoseGraph` with identity poses and the edges (``method="synthetic"``)."""
        from engine.core.graph import Edge, PoseGraph

        g = PoseGraph(self.names)
        for e in self.edges:
            g.add_edge(
                Edge(
                    e.source,
                    e.target,
                    e.target_from_source,
                    method="synthetic",
                    source_points=e.source_points if e.source_points is not None else np.zeros((0, 3)),
                    target_points=e.target_points if e.target_points is not None else np.zeros((0, 3)),
                    metrics={"synthetic_outlier": bool(e.is_outlier)},
                )
            )
        return g


def _spanning_tree(pos: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random spanning tree preferring short edges: MST of a kNN graph with jittered lengths."""
    n = len(pos)
    k = min(n - 1, 10)
    tree = cKDTree(pos)
    d, j = tree.query(pos, k=k + 1)
    i = np.repeat(np.arange(n), k)
    jj = j[:, 1:].ravel()
    w = d[:, 1:].ravel() * rng.uniform(1.0, 2.0, i.size) + 1e-12
    G = coo_matrix((w, (i, jj)), shape=(n, n)).tocsr()
    G = G.maximum(G.T)
    T = minimum_spanning_tree(G).tocoo()
    edges = np.stack([T.row, T.col], 1)
    ncomp, labels = connected_components(T, directed=False)
    extra = []
    while ncomp > 1:  # join components (rare with k = 10): closest pair between component 0 and the rest
        a = np.nonzero(labels == labels[0])[0]
        b = np.nonzero(labels != labels[0])[0]
        dd, jb = cKDTree(pos[b]).query(pos[a], k=1)
        ia = int(np.argmin(dd))
        u, v = int(a[ia]), int(b[jb[ia]])
        extra.append((u, v))
        labels[labels == labels[v]] = labels[0]
        ncomp -= 1
    if extra:
        edges = np.concatenate([edges, np.asarray(extra)])
    return np.sort(edges, axis=1)


def make_pose_graph_problem(
    n_nodes: int,
    n_edges: int,
    rng: np.random.Generator | int | None,
    rot_noise_deg: float = 1.0,
    trans_noise: float = 0.02,
    outlier_fraction: float = 0.0,
    scene_size: float | Sequence[float] = 50.0,
    n_correspondences: int = 0,
    corr_noise: float = 0.01,
    corr_outlier_fraction: float = 0.0,
    *,
    upright: bool = False,
) -> PoseGraphProblem:
    """A pose-graph problem with known ground truth, for testing the global stages without point clouds.

    Nodes: positions uniform in a box of ``scene_size`` (a float ``s`` means ``s x s x 0.2 s``) and
    uniformly random rotations (yaw only with ``upright=True``). Edges: a random spanning tree over short
    edges (MST of the 10-nearest-neighbour graph with randomly jittered lengths) plus ``n_edges - (n_nodes -
    1)`` extra pairs sampled without replacement with probability ``exp(-(d / l)^2)`` (``l`` the typical
    distance to the ``2 n_edges / n_nodes``-th neighbour), so the graph is connected and prefers nearby
    nodes like a real scan graph. Each edge's direction is random.

    Measurements: inlier edges carry ``exp(w) R, t + e`` (``w ~ N(0, rot_noise_deg)`` per axis in
    radians, ``e ~ N(0, trans_noise)`` per axis) of the true ``target_from_source``. A fraction
    ``outlier_fraction`` of the edges (taken from the non-tree edges first, so the inlier edges keep the
    graph connected while possible) carries a random wrong pose (uniform rotation at least 30 degrees
    from the truth, translation displaced by 0.5-2 times the edge length).

    Correspondences (``n_correspondences > 0``): world points around the pair's midpoint (Gaussian, spread
    half the edge length, at least ``l / 4``) expressed in the source frame; ``target_points = T @
    source_points + N(0, corr_noise)`` with ``T`` the true relative pose for inlier edges and the stated
    wrong pose for outlier edges (as a wrong registration would produce); a fraction
    ``corr_outlier_fraction`` of them is replaced by random points in the box of the edge's target points.

    Returns
    -------
    PoseGraphProblem
        ``gt_world_from_scan`` (name -> 4x4), ``edges`` (list of :class:`SyntheticEdge`), ``positions``.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(rng)
    n = int(n_nodes)
    max_edges = n * (n - 1) // 2
    if n < 2:
        raise ValueError("a pose graph problem needs at least 2 nodes")
    if not n - 1 <= n_edges <= max_edges:
        raise ValueError(f"n_edges must be in [{n - 1}, {max_edges}] for {n} nodes, got {n_edges}")
    size = np.asarray(scene_size, dtype=np.float64)
    size = np.array([size, size, 0.2 * size]) if size.ndim == 0 else size.reshape(3)
    pos = rng.uniform(0.0, 1.0, (n, 3)) * size
    if upright:
        yaw = rng.uniform(0, 2 * np.pi, n)
        R = so3_exp(np.stack([np.zeros(n), np.zeros(n), yaw], 1))
    else:
        q = rng.normal(size=(n, 4))
        R = quaternion_to_rotation(q / np.linalg.norm(q, axis=1, keepdims=True))
    names = [scan_name(i, n) for i in range(n)]

    tree_edges = _spanning_tree(pos, rng)
    m_extra = n_edges - len(tree_edges)
    kd = cKDTree(pos)
    deg = max(1, int(math.ceil(2 * n_edges / n)))
    kq = min(n - 1, deg)
    dk, _ = kd.query(pos, k=kq + 1)
    ell = float(np.median(dk[:, -1])) + 1e-12
    extra = np.zeros((0, 2), dtype=np.int64)
    if m_extra > 0:
        if max_edges <= 2_000_000:
            ii, jj = np.triu_indices(n, 1)
        else:
            kc = min(n - 1, 4 * deg)
            _, jn = kd.query(pos, k=kc + 1)
            ii = np.repeat(np.arange(n), kc)
            jj = jn[:, 1:].ravel()
            pairs = np.unique(np.sort(np.stack([ii, jj], 1), axis=1), axis=0)
            ii, jj = pairs[:, 0], pairs[:, 1]
        key_all = ii.astype(np.int64) * n + jj
        key_tree = tree_edges[:, 0].astype(np.int64) * n + tree_edges[:, 1]
        cand = ~np.isin(key_all, key_tree)
        ii, jj = ii[cand], jj[cand]
        if ii.size < m_extra:
            raise ValueError(f"cannot place {n_edges} edges among the candidate pairs of {n} nodes")
        d = np.linalg.norm(pos[ii] - pos[jj], axis=1)
        # Gumbel top-k: sampling without replacement with probability ~ exp(-(d / ell)^2)
        key = -((d / ell) ** 2) + rng.gumbel(size=d.size)
        pick = np.argpartition(-key, m_extra - 1)[:m_extra]
        extra = np.stack([ii[pick], jj[pick]], 1)
    pairs = np.concatenate([tree_edges, extra]).astype(np.int64)
    is_tree = np.concatenate([np.ones(len(tree_edges), bool), np.zeros(len(extra), bool)])
    E = len(pairs)
    flip = rng.random(E) < 0.5
    src = np.where(flip, pairs[:, 1], pairs[:, 0])
    tgt = np.where(flip, pairs[:, 0], pairs[:, 1])

    Rs, Rt = R[src], R[tgt]
    R_true = np.einsum("eji,ejk->eik", Rt, Rs)
    t_true = np.einsum("eji,ej->ei", Rt, pos[src] - pos[tgt])
    R_meas = np.einsum("eij,ejk->eik", so3_exp(rng.normal(0.0, math.radians(rot_noise_deg), (E, 3))), R_true)
    t_meas = t_true + rng.normal(0.0, trans_noise, (E, 3))

    n_out = int(round(outlier_fraction * E))
    is_out = np.zeros(E, bool)
    if n_out > 0:
        order = np.concatenate(
            [rng.permutation(np.nonzero(~is_tree)[0]), rng.permutation(np.nonzero(is_tree)[0])]
        )
        out_idx = order[:n_out]
        is_out[out_idx] = True
        q = rng.normal(size=(n_out, 4))
        Rw = quaternion_to_rotation(q / np.linalg.norm(q, axis=1, keepdims=True))
        for _ in range(100):  # keep wrong rotations at least 30 degrees from the truth
            dR = np.einsum("eji,ejk->eik", R_true[out_idx], Rw)
            bad = np.linalg.norm(so3_log(dR), axis=1) < math.radians(30.0)
            if not bad.any():
                break
            q = rng.normal(size=(int(bad.sum()), 4))
            Rw[bad] = quaternion_to_rotation(q / np.linalg.norm(q, axis=1, keepdims=True))
        L = np.linalg.norm(t_true[out_idx], axis=1)
        dirs = rng.normal(size=(n_out, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        R_meas[out_idx] = Rw
        t_meas[out_idx] = (
            t_true[out_idx] + dirs * (np.maximum(L, ell) * rng.uniform(0.5, 2.0, n_out))[:, None]
        )

    src_pts = tgt_pts = corr_out = None
    K = int(n_correspondences)
    if K > 0:
        mid = 0.5 * (pos[src] + pos[tgt])
        spread = np.maximum(0.5 * np.linalg.norm(pos[src] - pos[tgt], axis=1), 0.25 * ell)
        X = mid[:, None, :] + spread[:, None, None] * rng.normal(size=(E, K, 3))
        src_pts = np.einsum("eji,ekj->eki", Rs, X - pos[src][:, None, :])
        R_use = np.where(is_out[:, None, None], R_meas, R_true)
        t_use = np.where(is_out[:, None], t_meas, t_true)
        tgt_pts = np.einsum("eij,ekj->eki", R_use, src_pts) + t_use[:, None, :]
        tgt_pts += rng.normal(0.0, corr_noise, tgt_pts.shape)
        corr_out = rng.random((E, K)) < corr_outlier_fraction
        if corr_out.any():
            lo, hi = tgt_pts.min(axis=1), tgt_pts.max(axis=1)
            rnd = lo[:, None, :] + rng.random((E, K, 3)) * (hi - lo)[:, None, :]
            tgt_pts = np.where(corr_out[..., None], rnd, tgt_pts)

    T_true = np.zeros((E, 4, 4))
    T_true[:, :3, :3], T_true[:, :3, 3], T_true[:, 3, 3] = R_true, t_true, 1.0
    T_meas = np.zeros((E, 4, 4))
    T_meas[:, :3, :3], T_meas[:, :3, 3], T_meas[:, 3, 3] = R_meas, t_meas, 1.0
    edges = [
        SyntheticEdge(
            names[src[e]],
            names[tgt[e]],
            T_meas[e],
            bool(is_out[e]),
            T_true[e],
            None if src_pts is None else src_pts[e],
            None if tgt_pts is None else tgt_pts[e],
            None if corr_out is None else corr_out[e],
        )
        for e in range(E)
    ]
    gt = {}
    for i, nm in enumerate(names):
        gt[nm] = make_transform(R[i], pos[i])
    log.debug(
        "pose graph problem: %d nodes, %d edges (%d outliers), %.2f s", n, E, n_out, time.perf_counter() - t0
    )
    return PoseGraphProblem(gt, edges, pos)
