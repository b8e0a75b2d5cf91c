"""Rival placements: verified edges that the global stages overruled, agreeing with each other on another place
for a group of scans.

A wrong join need not be weak. On repeated structure (a symmetric room, corners alike at 90 degrees) a group of
scans can be held to the rest by several mutually consistent wrong edges: they close their own loops, keep full
weights, and the weak-join check (:mod:`engine.app.joins`) sees a well-connected graph. The right edges of that
group are then the ones the spanning tree or the averaging disabled as contradicting the result. One overruled
edge is noise; several that agree on one rigid correction are a second hypothesis with its own evidence.

1. each overruled edge (disabled by a global stage, not by the user) says where its source should sit given its
   target, and the reverse: two **hypotheses** ``(moving scan, fixed scan, world-frame correction C)``, with
   ``C = world_from_target @ target_from_source @ inv(world_from_source)`` for the moving source;
2. two hypotheses **agree** when their corrections differ by less than ``rival_angle_deg`` and move each of
   their moving scans' centroids to within ``rival_shift_voxels`` voxels of each other; a correction that moves
   its scan by less than that is no rival (the edge agrees with the result by now);
3. greedily, the largest coherent set of agreeing hypotheses (no scan both moving and fixed: :func:`_coherent`)
   with at least ``min_rival_edges`` distinct edges is a rival; its edges leave the pool, and the search
   repeats (a weaker rival for a group already named is counted with it, not listed again);
4. the **group** that would move is the moving scans' side of the smallest cut of used edges between them and
   the fixed scans; the cut is what holds the group where it is now;
5. a rival with fewer edges than the cut is outvoted (logged): more used edges agree on the placement than on
   the rival (on a symmetric room, two flipped matches against three right ones). One with at least as many
   is as well supported as the result, and is flagged.

Each rival becomes a :class:`~engine.app.joins.Join` with the verdict ``contested``, flagged like the weak joins
(log, ``summary.json``, report, GUI, exit code 3). Nothing is changed: the user decides which placement holds.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from engine.app.joins import Join
from engine.core.config import JoinCheckConfig
from engine.core.geometry import invert, rotation_angle
from engine.core.graph import EdgeKey

log = logging.getLogger(__name__)

#: hypotheses compared at once (rows of the agreement matrix)
_CHUNK = 256


@dataclass(frozen=True)
class Overruled:
    """A verified edge a global stage disabled: ``target_from_source`` maps source points into the target."""

    source: str
    target: str
    target_from_source: np.ndarray

    @property
    def key(self) -> EdgeKey:
        return (self.source, self.target)


def _shift(C: np.ndarray, c: np.ndarray) -> float:
    """How far the correction ``C`` moves the point ``c``."""
    return float(np.linalg.norm(C[:3, :3] @ c + C[:3, 3] - c))


def _hypotheses(edges: Sequence[Overruled], poses: Mapping[str, np.ndarray], centroids: Mapping[str, np.ndarray],
                min_angle_deg: float, min_shift: float) -> tuple[list[int], list[str], list[str], np.ndarray]:
    """Both readings of each edge that disagrees with the poses by more than the agreement tolerances:
    (edge index, moving scan, fixed scan) and the stacked 4x4 corrections."""
    idx: list[int] = []
    moving: list[str] = []
    fixed: list[str] = []
    corr: list[np.ndarray] = []
    for i, e in enumerate(edges):
        C = poses[e.target] @ e.target_from_source @ invert(poses[e.source])
        if np.degrees(rotation_angle(C[:3, :3])) < min_angle_deg and _shift(C, centroids[e.source]) < min_shift:
            continue
        for mov, fix, M in ((e.source, e.target, C), (e.target, e.source, invert(C))):
            idx.append(i)
            moving.append(mov)
            fixed.append(fix)
            corr.append(M)
    return idx, moving, fixed, np.array(corr).reshape(-1, 4, 4)


def _agreement(corr: np.ndarray, cents: np.ndarray, max_angle_deg: float, max_shift: float) -> list[np.ndarray]:
    """For each hypothesis, the hypotheses that agree with it (itself included): rotation, and the displacement
    of both moving centroids. Computed a block of rows at a time; kept as index lists (agreement is rare)."""
    n = len(corr)
    R, t = corr[:, :3, :3], corr[:, :3, 3]
    cos_limit = 2 * np.cos(np.radians(max_angle_deg)) + 1  # trace(R_i R_j^T) above this: within the angle
    moved = np.einsum("ikl,il->ik", R, cents) + t  # each hypothesis' own centroid under its own correction
    R9 = R.reshape(n, 9)
    out: list[np.ndarray] = []
    for lo in range(0, n, _CHUNK):
        hi = min(n, lo + _CHUNK)
        tr = R9[lo:hi] @ R9.T  # trace(R_i R_j^T) for the block's rows against every hypothesis
        for i, row in zip(range(lo, hi), tr, strict=True):
            j = np.flatnonzero(row > cos_limit)  # the rotations that agree: few; the centroids only for those
            # centroid of i under correction j against under its own; centroid of j under i against under its own
            d1 = np.linalg.norm(np.einsum("jkl,l->jk", R[j], cents[i]) + t[j] - moved[i], axis=1)
            d2 = np.linalg.norm(cents[j] @ R[i].T + t[i] - moved[j], axis=1)
            out.append(j[(d1 < max_shift) & (d2 < max_shift)])
    return out


def _coherent(seed: int, members: np.ndarray, moving: Sequence[str], fixed: Sequence[str]) -> np.ndarray:
    """The agreeing hypotheses that move scans on the seed's side: a correction about a world point is the same
    matrix whichever scans it moves, but moving a group by C is not moving the rest by C. Taken in order, each
    joins when its moving scan is not fixed and its fixed scan not moving so far."""
    mov, fix = {moving[seed]}, {fixed[seed]}
    keep = [seed]
    for k in members:
        if k == seed or moving[k] in fix or fixed[k] in mov:
            continue
        mov.add(moving[k])
        fix.add(fixed[k])
        keep.append(int(k))
    return np.array(sorted(keep))


def _cut(names: Sequence[str], used: Sequence[EdgeKey], moving: set[str], fixed: set[str]
         ) -> tuple[list[str], list[EdgeKey]]:
    """The moving scans' side of the smallest cut of used edges between them and the fixed scans, and the cut."""
    import networkx as nx

    G = nx.Graph()
    G.add_nodes_from(names)
    G.add_edges_from(used, capacity=1.0)
    src, snk = "\0moving", "\0fixed"
    for n in moving:
        G.add_edge(src, n, capacity=float("inf"))
    for n in fixed:
        G.add_edge(n, snk, capacity=float("inf"))
    _, (side, _) = nx.minimum_cut(G, src, snk)
    group = sorted(n for n in side if n != src)
    inside = set(group)
    cut = sorted((s, t) for s, t in used if (s in inside) != (t in inside))
    return group, cut


def find_rivals(
    names: Sequence[str],
    used: Sequence[EdgeKey],
    overruled: Sequence[Overruled],
    poses: Mapping[str, np.ndarray],
    centroids: Mapping[str, np.ndarray],
    voxel: float,
    config: JoinCheckConfig,
) -> list[Join]:
    """The rival placements (see the module docstring) as ``contested`` joins, most rival edges first.
    ``centroids``: each scan's point centroid in the world frame under ``poses``."""
    if config.min_rival_edges is None:
        return []
    included = set(names)
    edges = [e for e in overruled if e.source in included and e.target in included and e.source != e.target]
    tol = config.rival_shift_voxels * voxel
    idx, moving, fixed, corr = _hypotheses(edges, poses, centroids, config.rival_angle_deg, tol)
    if len(idx) < 2 * config.min_rival_edges:
        return []
    cents = np.array([centroids[m] for m in moving])
    agree = _agreement(corr, cents, config.rival_angle_deg, tol)
    edge_of = np.array(idx)
    alive = np.ones(len(idx), dtype=bool)
    # a seed whose agreeing hypotheses span fewer edges than a rival needs can never lead one
    seeds = [h for h in range(len(idx)) if len(set(edge_of[agree[h]].tolist())) >= config.min_rival_edges]
    rivals: list[Join] = []
    while True:
        best: tuple[int, int, np.ndarray] | None = None  # (distinct edges, seed, members)
        for h in seeds:
            if not alive[h]:
                continue
            members = _coherent(h, agree[h][alive[agree[h]]], moving, fixed)
            n = len(set(edge_of[members].tolist()))
            if best is None or n > best[0]:
                best = (n, int(h), members)
        if best is None or best[0] < config.min_rival_edges:
            break
        n, seed, members = best
        mov = {moving[k] for k in members}
        fix = {fixed[k] for k in members}
        group, cut = _cut(names, used, mov, fix)
        C = corr[seed]
        if len(group) > len(included) - len(group):  # name the smaller side as the group that moves
            group = sorted(included - set(group))
            C = invert(C)
        gc = np.mean([centroids[g] for g in group], axis=0)
        angle, shift = float(np.degrees(rotation_angle(C[:3, :3]))), _shift(C, gc)
        rival_keys = sorted({edges[edge_of[k]].key for k in members})
        dead = set(edge_of[members].tolist())
        alive &= ~np.isin(edge_of, list(dead))
        if len(rival_keys) < len(cut):  # more used edges agree on the placement than on the rival: outvoted
            log.info("rival placement of %d scan(s) (%s) outvoted: %d overruled edges agree on it, %d used edges "
                     "hold the group where it is", len(group), ", ".join(group[:4]), len(rival_keys), len(cut))
            continue
        same = next((r for r in rivals if r.group == group), None)
        if same is not None:  # a weaker rival for a group already named: counted, not listed again
            same.other_rivals += 1
            continue
        rivals.append(Join(group, sorted(included - set(group)), cut, "contested", rival_edges=rival_keys,
                           rival_rotation_deg=angle, rival_shift=shift))
    return rivals


__all__ = ["Overruled", "find_rivals"]
