"""Stage 4: optimal robust re-estimation of each edge's translation, given the global rotations.

For an edge ``s -> t`` with correspondences ``x_s`` (source frame) and ``x_t`` (target frame), and world
rotations ``R_s``, ``R_t``, rigidity gives ``R_s x_s + t_s = R_t x_t + t_t``. So every correspondence implies a
world-frame displacement ``d_k = R_t x_t - R_s x_s`` of the unknown ``d = t_s - t_t`` (the positions of the
two scan origins). The re-estimated ``d`` maximises the number of correspondences with ``||d - d_k|| <= eps``
(maximum consensus), i.e. it lies in the deepest point of the arrangement of radius-``eps`` spheres around
the ``d_k``. It is found globally optimally by a grid branch-and-bound:

1. hash every sphere into the cells of a sparse uniform grid of cell size ``eps`` that it intersects (at most
   27 per sphere); a cell's count of intersecting spheres is an upper bound on the inliers of any point in it;
2. best first, zoom into the cell with the highest bound by splitting it into 8, re-testing only the spheres
   that touched the parent (box-sphere distance tests), and evaluating the exact count at each cell centre
   (a lower bound);
3. stop when no cell's bound exceeds the best count found, or when the best cell lies inside every sphere
   it touches; the count is then optimal;
4. least squares on the inliers (their mean ``d_k``).

Sampling bias (``bias_correction``, on by default): the stored correspondences are nearest-neighbour pairs
under the edge's own transform ``target_from_source = (R_ts, t_ts)``, and on unevenly sampled surfaces their
mean residual ``b = mean_k (x_t - R_ts x_s - t_ts)`` over the inliers is not zero (the pairwise
point-to-plane ICP does not make it zero, nor should it). Where the global rotations agree with the edge,
the mean of the inliers' ``d_k`` is ``R_t (t_ts + b)``, so the estimate carries ``R_t b`` as an error. The
correction subtracts it: the result is then exactly the edge's own translation when the rotations agree,
and otherwise that translation moved to keep the inliers' centroid matched under the new rotations. The
inliers themselves are still chosen by maximum consensus, with no reference to the edge's transform.

Only the first step looks at all correspondences, so the cost is linear in their number in practice.
:func:`exhaustive_ransac` (one hypothesis per correspondence) is the reference it is compared with.
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass, field

import numpy as np

from engine.core.config import TranslationReestimationConfig
from engine.core.graph import EdgeKey
from engine.core.progress import NullProgress, Progress
from engine.stages.base import StageResult, timed

log = logging.getLogger(__name__)

NAME = "translation_reestimation"

_OFFSETS = np.array(list(itertools.product((-1, 0, 1), repeat=3)), dtype=np.int64)  # (27, 3)
_CHILD = np.array(list(itertools.product((0, 1), repeat=3)), dtype=np.float64)  # (8, 3)


@dataclass
class ConsensusResult:
    """Result of one maximum-consensus translation problem."""

    translation: np.ndarray  # least-squares fit on the inliers
    optimum: np.ndarray  # a point attaining the maximum count
    inliers: np.ndarray  # boolean mask over the correspondences (at the optimum)
    count: int
    nodes_explored: int = 0
    #: no cell could hold more inliers than ``count`` (False when a work limit stopped the search)
    certified: bool = True
    #: the largest count any unexplored cell could still hold (== count when certified)
    upper_bound: int = 0


def _box_distance(centres: np.ndarray, lo: np.ndarray, size: float) -> np.ndarray:
    """Distance from each centre to an axis-aligned cube ``[lo, lo + size]`` (0 inside)."""
    d = np.maximum(lo - centres, 0.0) + np.maximum(centres - (lo + size), 0.0)
    return np.sqrt((d * d).sum(axis=-1))


def _far_distance(centres: np.ndarray, lo: np.ndarray, size: float) -> np.ndarray:
    """Distance from each centre to the farthest corner of the cube."""
    d = np.maximum(np.abs(centres - lo), np.abs(centres - (lo + size)))
    return np.sqrt((d * d).sum(axis=-1))


#: closed balls, with a relative tolerance so that exactly touching balls count as intersecting
_TOL = 1.0 + 1e-12


def _count_within(c: np.ndarray, point: np.ndarray, eps: float) -> int:
    diff = c - point
    return int(((diff * diff).sum(axis=1) <= eps * eps * _TOL).sum())


def _neighbour_counts(c: np.ndarray, r: float) -> np.ndarray:
    """For every centre, how many centres (itself included) lie within ``r``."""
    if len(c) <= 1500:
        d2 = ((c[:, None, :] - c[None, :, :]) ** 2).sum(axis=2)
        return (d2 <= r * r * _TOL).sum(axis=1)
    from scipy.spatial import cKDTree

    return np.asarray(cKDTree(c).query_ball_point(c, r * (1 + 1e-12), return_length=True))


def _mean_shift(c: np.ndarray, start: np.ndarray, eps: float, iters: int = 10) -> tuple[np.ndarray, int]:
    """Local ascent from ``start`` (mean of the centres within eps); returns the best point seen and its count."""
    p = start
    best_p, best_n = start, _count_within(c, start, eps)
    for _ in range(iters):
        diff = c - p
        m = (diff * diff).sum(axis=1) <= eps * eps
        if not m.any():
            break
        q = c[m].mean(axis=0)
        n = _count_within(c, q, eps)
        if n > best_n:
            best_p, best_n = q, n
        if np.allclose(q, p, atol=eps * 1e-6):
            break
        p = q
    return best_p, best_n


def _classify(c: np.ndarray, lo: np.ndarray, size: float, e2: float) -> tuple[np.ndarray, np.ndarray]:
    """For sphere centres ``c`` and cubes ``[lo, lo+size]`` (row-aligned): (intersects, contains cube)."""
    near = np.maximum(lo - c, 0.0) + np.maximum(c - (lo + size), 0.0)
    far = np.maximum(np.abs(c - lo), np.abs(c - (lo + size)))
    return (near * near).sum(axis=1) <= e2, (far * far).sum(axis=1) <= e2


def max_consensus_translation(
    centres: np.ndarray, eps: float, max_depth: int = 20, max_pairs: int = 2_000_000
) -> ConsensusResult:
    """Globally optimal maximum-consensus point of radius-``eps`` balls around ``centres`` ``(K, 3)``.

    Returns a point attaining the maximum number of centres within ``eps`` (closed balls), the mask of
    those inliers and the least-squares translation refit on them.

    Every cell keeps the number of spheres that contain it entirely (``full``) and a list of the spheres
    whose boundary crosses it (``partial``): ``full + len(partial)`` bounds the count of any point in the
    cell from above, ``full`` plus the partial spheres containing the centre is an exact count (a lower
    bound). Splitting a cell only re-tests its partial spheres, which become fewer as cells shrink. The
    search is level synchronous and vectorised over (cell, partial sphere) pairs; a cell survives while its
    upper bound beats the best count found, and a cell without partial spheres is solved exactly.

    Work is bounded: cells stop splitting at ``eps / 2**max_depth`` and a level keeps at most ``max_pairs``
    (cell, sphere) pairs (the cells with the highest bounds). Degenerate inputs (balls that nearly touch
    along a line or a lattice) hit these limits; the result then says ``certified=False`` and gives the
    remaining ``upper_bound``. The best cells left are polished (local ascent, centroid of the balls
    crossing them), which finds optima at single points such as exactly touching balls.
    """
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    K = len(c)
    if K == 0:
        z = np.zeros(3)
        return ConsensusResult(z, z, np.zeros(0, bool), 0)
    eps = float(eps)
    e2 = eps * eps
    size = eps
    # lower bound seed: local ascent from the coordinate-wise median; all inliers ends the search
    best_p, best_n = _mean_shift(c, np.median(c, axis=0), eps)
    if best_n == K:
        return _finish(c, best_p, e2, 0, True, K)
    # exact pruning: a point in ball k sees only centres within 2 eps of centre k, so u_k bounds every
    # count that includes k; balls with u_k <= best_n cannot be part of a better solution
    u = _neighbour_counts(c, 2.0 * eps)
    if int(u.max()) <= best_n:
        return _finish(c, best_p, e2, 0, True, best_n)
    full_c = c
    c = c[u > best_n]
    K = len(c)
    # 1. sparse grid of cell size eps, hashed: each sphere touches at most the 27 cells around its own
    base = np.floor(c / size).astype(np.int64)
    lo_idx = base.min(axis=0) - 1
    dims = base.max(axis=0) - lo_idx + 2
    cells = (base[:, None, :] + _OFFSETS[None, :, :]).reshape(-1, 3)
    sph = np.repeat(np.arange(K), 27)
    hit, inside = _classify(c[sph], cells * size, size, e2)
    cells, sph, inside = cells[hit], sph[hit], inside[hit]
    if float(dims[0]) * float(dims[1]) * float(dims[2]) < 2.0**62:
        rel = cells - lo_idx
        flat = (rel[:, 0] * dims[1] + rel[:, 1]) * dims[2] + rel[:, 2]
        ukeys, first, cell_of = np.unique(flat, return_index=True, return_inverse=True)
        uniq = cells[first]
    else:
        uniq, cell_of = np.unique(cells, axis=0, return_inverse=True)
    cell_of = cell_of.reshape(-1)
    ncell = len(uniq)
    full = np.bincount(cell_of, weights=inside, minlength=ncell).astype(np.int64)
    part = ~inside
    cell_of, sph = cell_of[part], sph[part]
    upper = full + np.bincount(cell_of, minlength=ncell)
    cell_lo = uniq * size
    # better lower bounds from the densest cells
    for ci in np.argsort(-upper, kind="stable")[:4]:
        if upper[ci] <= best_n:
            break
        p, n = _mean_shift(c, cell_lo[ci] + 0.5 * size, eps)
        if n > best_n:
            best_n, best_p = n, p
    explored = 0
    dropped_upper = 0
    keep = np.zeros(len(upper), bool)
    # 2.-3. zoom level by level into the cells whose bound beats the best count
    for depth in range(max_depth + 1):
        # cells without partial spheres are solved exactly
        exact = upper == full
        if exact.any():
            i = int(np.argmax(np.where(exact, full, -1)))
            if full[i] > best_n:
                best_n, best_p = int(full[i]), cell_lo[i] + 0.5 * size
        keep = (upper > best_n) & ~exact
        if not keep.any() or depth == max_depth:
            break
        if depth >= 2:  # cheap lower bounds from the most promising cells keep the frontier small
            best_p, best_n = _polish(c, eps, np.nonzero(keep)[0], upper, cell_lo, size, cell_of, sph, best_p, best_n, 4)
            keep &= upper > best_n
            if not keep.any():
                break
        # bounded work: at most max_pairs (cell, sphere) pairs go to the next level
        n_pairs = np.bincount(cell_of, minlength=len(upper))
        if 8 * int(n_pairs[keep].sum()) > max_pairs:
            idx = np.nonzero(keep)[0]
            idx = idx[np.argsort(-upper[idx], kind="stable")]
            budget = np.cumsum(8 * n_pairs[idx]) <= max_pairs
            budget[0] = True
            if not budget.all():
                dropped_upper = max(dropped_upper, int(upper[idx[~budget]].max()))
            keep = np.zeros_like(keep)
            keep[idx[budget]] = True
        explored += int(keep.sum())
        new_id = np.cumsum(keep) - 1
        pk = keep[cell_of]
        cell_of, sph = new_id[cell_of[pk]], sph[pk]
        cell_lo, full = cell_lo[keep], full[keep]
        # split into 8 children; only the parents' partial spheres are re-tested
        half = 0.5 * size
        nchild = 8 * len(cell_lo)
        child_lo = (cell_lo[:, None, :] + _CHILD[None, :, :] * half).reshape(-1, 3)
        child_full = np.repeat(full, 8)
        child_of = (cell_of[:, None] * 8 + np.arange(8)[None, :]).reshape(-1)
        s_rep = np.repeat(sph, 8)
        hit, inside = _classify(c[s_rep], child_lo[child_of], half, e2)
        child_full += np.bincount(child_of[hit & inside], minlength=nchild)
        part = hit & ~inside
        child_of, s_rep = child_of[part], s_rep[part]
        child_upper = child_full + np.bincount(child_of, minlength=nchild)
        # exact counts at the child centres (lower bounds)
        dc = c[s_rep] - (child_lo[child_of] + 0.5 * half)
        at_ctr = child_full + np.bincount(
            child_of, weights=(dc * dc).sum(axis=1) <= e2 * _TOL, minlength=nchild
        ).astype(np.int64)
        j = int(np.argmax(at_ctr))
        if at_ctr[j] > best_n:
            best_n, best_p = int(at_ctr[j]), child_lo[j] + 0.5 * half
        cell_of, sph, cell_lo, full, upper, size = child_of, s_rep, child_lo, child_full, child_upper, half
    remaining = np.nonzero(keep & (upper > best_n))[0]
    if len(remaining):
        best_p, best_n = _polish(c, eps, remaining, upper, cell_lo, size, cell_of, sph, best_p, best_n, 16)
        remaining = remaining[upper[remaining] > best_n]
    ub = int(max(best_n, upper[remaining].max())) if len(remaining) else best_n
    ub = max(ub, dropped_upper)
    return _finish(full_c, best_p, e2, explored, ub == best_n, ub)


def _polish(
    c: np.ndarray, eps: float, cells: np.ndarray, upper: np.ndarray, cell_lo: np.ndarray, size: float,
    cell_of: np.ndarray, sph: np.ndarray, best_p: np.ndarray, best_n: int, n_cells: int,
) -> tuple[np.ndarray, int]:
    """Exact counts at promising points of the best cells: the centre (and a local ascent from it), the
    centroid of the balls crossing the cell, and the cell's nearest points to those balls (a cell inside ball
    A that touches ball B holds a point of both exactly there)."""
    top = cells[np.argsort(-upper[cells], kind="stable")][:n_cells]
    for ci in top:
        if upper[ci] <= best_n:
            continue
        ids = sph[cell_of == ci]
        lo_c = cell_lo[ci]
        cands = [lo_c + 0.5 * size]
        if len(ids):
            cands.append(c[ids].mean(axis=0))
            cands.extend(np.clip(c[ids[:8]], lo_c, lo_c + size))
        for q in cands:
            n_q = _count_within(c, q, eps)
            if n_q > best_n:
                best_n, best_p = n_q, q
        p, n = _mean_shift(c, cands[0], eps)
        if n > best_n:
            best_n, best_p = n, p
    return best_p, best_n


def _finish(
    c: np.ndarray, best_p: np.ndarray, e2: float, explored: int, certified: bool, upper_bound: int
) -> ConsensusResult:
    diff = c - best_p
    inl = (diff * diff).sum(axis=1) <= e2 * _TOL
    # 4. least squares on the inliers
    t = c[inl].mean(axis=0) if inl.any() else best_p
    return ConsensusResult(
        t, np.asarray(best_p, dtype=np.float64), inl, int(inl.sum()), explored, certified,
        max(upper_bound, int(inl.sum())),
    )


def exhaustive_ransac(centres: np.ndarray, eps: float, chunk: int = 2048) -> ConsensusResult:
    """Reference estimator: every correspondence's implied translation is a hypothesis; keep the one with
    the most inliers (ties: the first), then least squares on its inliers. ``O(K^2)``."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    K = len(c)
    if K == 0:
        z = np.zeros(3)
        return ConsensusResult(z, z, np.zeros(0, bool), 0)
    e2 = eps * eps
    sq = (c * c).sum(axis=1)
    best_n, best_i = -1, 0
    for s in range(0, K, chunk):
        blk = c[s : s + chunk]
        d2 = (blk * blk).sum(axis=1)[:, None] + sq[None, :] - 2.0 * blk @ c.T
        n = (d2 <= e2 + 1e-12 * max(1.0, e2)).sum(axis=1)
        i = int(np.argmax(n))
        if n[i] > best_n:
            best_n, best_i = int(n[i]), s + i
    p = c[best_i]
    diff = c - p
    inl = (diff * diff).sum(axis=1) <= e2 * _TOL
    return ConsensusResult(c[inl].mean(axis=0), p.copy(), inl, int(inl.sum()), K, False, int(inl.sum()))


def implied_displacements(
    source_points: np.ndarray, target_points: np.ndarray, R_source: np.ndarray, R_target: np.ndarray
) -> np.ndarray:
    """``d_k = R_t x_t - R_s x_s``: the world displacement ``t_s - t_t`` implied by each correspondence."""
    return target_points @ R_target.T - source_points @ R_source.T


@dataclass
class TranslationInputs:
    #: edges as (source, target, source_points, target_points)
    edges: list[tuple[str, str, np.ndarray, np.ndarray]]
    rotations: dict[str, np.ndarray]
    eps: float
    #: each edge's own ``target_from_source`` (4x4), for the sampling-bias correction; None: no correction
    target_from_source: dict[EdgeKey, np.ndarray] | None = None


@dataclass
class TranslationResult(StageResult):
    #: re-estimated world displacement t_source - t_target per edge
    displacements: dict[EdgeKey, np.ndarray] = field(default_factory=dict)
    inliers: dict[EdgeKey, int] = field(default_factory=dict)
    correspondences: dict[EdgeKey, int] = field(default_factory=dict)
    #: edges where a work limit stopped the search before optimality was proven
    uncertified: list[EdgeKey] = field(default_factory=list)


def run(
    inputs: TranslationInputs,
    config: TranslationReestimationConfig,
    progress: Progress | None = None,
) -> TranslationResult:
    """Re-estimate every edge's translation with the global rotations fixed."""
    progress = progress or NullProgress()
    solver = max_consensus_translation if config.method == "bnb" else exhaustive_ransac
    out = TranslationResult(stage=NAME)
    with timed() as t:
        progress.start(NAME, len(inputs.edges))
        for s, tt, xs, xt in inputs.edges:
            progress.check()
            key = (s, tt)
            if len(xs) == 0:
                progress.advance()
                continue
            dk = implied_displacements(xs, xt, inputs.rotations[s], inputs.rotations[tt])
            res = (
                solver(dk, inputs.eps, max_depth=config.max_zoom_levels, max_pairs=config.max_work_pairs)
                if solver is max_consensus_translation
                else solver(dk, inputs.eps)
            )
            d = res.translation
            T = inputs.target_from_source.get(key) if inputs.target_from_source is not None else None
            if config.bias_correction and T is not None and res.count > 0:
                r = xt[res.inliers] - (xs[res.inliers] @ T[:3, :3].T + T[:3, 3])
                d = d - inputs.rotations[tt] @ r.mean(axis=0)
            out.displacements[key] = d
            out.inliers[key] = res.count
            if not res.certified and solver is max_consensus_translation:
                out.uncertified.append(key)
            out.correspondences[key] = len(dk)
            progress.advance()
        progress.finish()
    out.seconds = t["seconds"]
    ratios = [out.inliers[k] / max(out.correspondences[k], 1) for k in out.inliers]
    out.summary = {
        "edges": len(out.displacements),
        "method": config.method,
        "epsilon": inputs.eps,
        "median_inlier_ratio": float(np.median(ratios)) if ratios else 0.0,
        "total_inliers": int(sum(out.inliers.values())),
        "edges_not_certified_optimal": len(out.uncertified),
        "bias_corrected": bool(config.bias_correction and inputs.target_from_source is not None),
    }
    log.info(
        "translation re-estimation (%s): %d edges, median inlier ratio %.3f (%.3f s)",
        config.method, len(out.displacements), out.summary["median_inlier_ratio"], out.seconds,
    )
    return out
