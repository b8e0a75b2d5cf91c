"""Weak joins: where the alignment holds groups of scans together by a few edges, and whether anything but
those edges supports it.

The global stages average what the edges say. Where a group of scans hangs on the rest by a few edges -- a lone
bridge, or a handful of edges that agree only with each other, as mutually consistent wrong matches on repeated
structure do -- no loop and no robust kernel can tell a wrong join from a right one: the edges close their own
triangles and keep full weights. This check finds those joins and looks for evidence that does not come from
their own edges:

1. the joins (:func:`groups_and_joins`): the groups of at least two scans that at most ``max_cut_edges`` used
   edges (at a robust weight of at least :data:`HOLDING_WEIGHT`) hold to the rest (k-edge-connected components, ``k = max_cut_edges + 1``), and the bridges: a scan
   or a chain of scans hanging on one edge that no loop checks;
2. for each join, the other pairs of scans across it that overlap under the final poses
   (their boxes meet), nearest first, at most ``max_pairs``: each is verified on the working copies (points
   within one voxel with agreeing normals), and counts as **support** when enough of the smaller scan
   overlaps and the overlap constrains all six degrees of freedom (a shared floor or one wall fits a wrong
   placement as well as the right one: its point-to-plane information is rank-deficient), or as a
   **contradiction** when the free-space check (range images only) finds points of one in the other's free
   space, more than ``contradiction_factor`` times the pairwise limit (on a 30-setup synthetic survey, 1 of
   403 true pairs and 97 % of wrong placements exceeded twice the limit; 9 % and 99 % the limit itself);
3. the verdict: ``contradicted`` (at least as many contradictions as supporting pairs, and one or more),
   ``supported`` (at least ``min_support`` supporting pairs), else ``unverified``. The free-space test here
   looks at the bins around each point too (:func:`engine.matching.verification.free_space_counts`).

Unverified and contradicted joins are flagged: the log warns, ``summary.json`` and the report list them, the
GUI shows them, and ``wednesday align`` exits with code 3. Nothing is changed: the user decides (disable an
edge, leave a group out, add a scan that bridges it).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from engine.core.config import JoinCheckConfig
from engine.core.geometry import invert, transform_points
from engine.core.graph import EdgeKey

log = logging.getLogger(__name__)

Verdict = Literal["supported", "unverified", "contradicted", "contested"]

#: flagged joins are listed worst first: a placement evidence speaks against, a rival placement, no evidence
JOIN_ORDER = {"contradicted": 0, "contested": 1, "unverified": 2, "supported": 3}

#: an edge holds its scans together only at this robust weight or above (rotation averaging's IRLS weight; the
#: stage reports the edges below it as down-weighted)
HOLDING_WEIGHT = 0.5

#: exit code of ``wednesday align`` when a join is flagged (the alignment finished and was written)
FLAGGED_EXIT_CODE = 3


@dataclass
class PairCheck:
    """One pair of scans across a join, verified under the final poses."""

    a: str
    b: str
    overlap: float
    #: smallest / largest eigenvalue of the overlap's point-to-plane information (0: a degenerate overlap)
    conditioning: float
    violation: float | None
    role: Literal["support", "contradiction", "weak", "none"]


@dataclass
class Join:
    """Two groups of scans held together by a few used edges, with the independent evidence for the join."""

    group: list[str]  # the smaller group
    other: list[str]
    edges: list[EdgeKey]
    verdict: Verdict
    pairs_checked: int = 0
    support: list[PairCheck] = field(default_factory=list)
    contradictions: list[PairCheck] = field(default_factory=list)
    #: supporting pairs needed (``joins.min_support``)
    needed: int = 1
    #: ``contested`` joins (:mod:`engine.app.rivals`): the overruled verified edges that agree on another place
    #: for the group, and how far that place is (rotation, and the shift of the group's centroid)
    rival_edges: list[EdgeKey] = field(default_factory=list)
    rival_rotation_deg: float = 0.0
    rival_shift: float = 0.0
    #: further, weaker rival placements found for the same group
    other_rivals: int = 0

    @property
    def flagged(self) -> bool:
        return self.verdict != "supported"

    def describe(self) -> str:
        g = _names(self.group)
        edges = ", ".join(f"{s} -> {t}" for s, t in self.edges)
        what = ("a lone bridge" if len(self.edges) == 1 else f"{len(self.edges)} edges" if self.edges else
                "no used edge")
        head = (f"{len(self.group)} scan{'s' if len(self.group) != 1 else ''} ({g}) held to the other "
                f"{len(self.other)} by {what} ({edges})")
        if self.verdict == "contested":
            rivals = ", ".join(f"{s} -> {t}" for s, t in self.rival_edges[:6])
            more = f" and {len(self.rival_edges) - 6} more" if len(self.rival_edges) > 6 else ""
            return (f"{head}: contested: {len(self.rival_edges)} verified edges that the global stages overruled "
                    f"({rivals}{more}) agree with each other on another place for this group, "
                    f"{self.rival_rotation_deg:.1f} deg and {self.rival_shift:.3g} (scan units) away"
                    + (f" (and {self.other_rivals} weaker rival placement{'s' if self.other_rivals > 1 else ''})"
                       if self.other_rivals else "") + "; one of the placements is wrong")
        if self.verdict == "contradicted":
            c = self.contradictions[0]
            return (f"{head}: contradicted: {len(self.contradictions)} of {self.pairs_checked} overlapping pairs "
                    f"across it break the free-space check ({c.a} / {c.b}: {c.violation:.0%} of points in free "
                    "space)")
        if self.verdict == "unverified" and not self.support:
            return (f"{head}: unverified: none of the {self.pairs_checked} other overlapping pairs across it "
                    "confirms it; nothing but these edges supports this join")
        if self.verdict == "unverified":
            return (f"{head}: unverified: {len(self.support)} of the {self.pairs_checked} other overlapping pairs "
                    f"across it confirm it, {self.needed} needed")
        against = (f" ({len(self.contradictions)} break the free-space check)" if self.contradictions else "")
        return f"{head}: supported by {len(self.support)} of {self.pairs_checked} other overlapping pairs{against}"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["edges"] = [list(k) for k in self.edges]
        d["rival_edges"] = [list(k) for k in self.rival_edges]
        d["flagged"] = self.flagged
        d["text"] = self.describe()
        return d


def _names(names: Sequence[str], most: int = 4) -> str:
    return ", ".join(names[:most]) + (f" and {len(names) - most} more" if len(names) > most else "")


def holding_edges(graph: Any) -> list[EdgeKey]:
    """The edges of ``graph`` (a :class:`engine.core.graph.PoseGraph`) that hold its scans where they are: used
    by the global stages and not down-weighted below :data:`HOLDING_WEIGHT` by the averaging's robust kernel
    (an edge at weight 0 pulls nothing; counted as holding, one hid a pair of scans that hung on one wrong
    edge, 82° off on a 30-setup synthetic survey, behind a two-edge cut). Sorted."""
    return sorted(e.key for e in graph.edges if graph.is_used(e) and e.weight >= HOLDING_WEIGHT)


def groups_and_joins(names: Sequence[str], edges: Sequence[EdgeKey], max_cut_edges: int
                     ) -> list[tuple[list[str], list[str], list[EdgeKey]]]:
    """The joins to check, as (group, the other scans, the edges between them):

    * every group of at least two scans that at most ``max_cut_edges`` edges hold to the rest: the groups are
      the k-edge-connected components of the graph (``k = max_cut_edges + 1``), the largest excepted;
    * every bridge (an edge whose removal splits the graph) that no such group's join already is, with the
      smaller side as the group: a scan or a chain of scans that hangs on that one edge.

    A single scan held by two or three edges is no join: its edges close loops through the rest, which the
    spanning tree and the averaging check. Two scans alone are no join either: their one edge is the whole
    alignment, and its pairwise verification all the evidence there can be. The joins come largest group
    first."""
    import networkx as nx

    if len(names) <= 2:
        return []

    G = nx.Graph()
    G.add_nodes_from(names)
    G.add_edges_from(edges)
    everyone = set(names)
    comps = [sorted(c) for c in nx.k_edge_components(G, k=max_cut_edges + 1)]
    comps.sort(key=lambda c: (-len(c), c))
    joins: list[tuple[list[str], list[str], list[EdgeKey]]] = []
    seen: set[frozenset[EdgeKey]] = set()  # the cuts already listed
    for comp in comps[1:]:
        if len(comp) < 2:
            continue
        inside = set(comp)
        cut = sorted((s, t) for s, t in edges if (s in inside) != (t in inside))
        if 1 <= len(cut) <= max_cut_edges:
            joins.append((comp, sorted(everyone - inside), cut))
            seen.add(frozenset(cut))
    for u, v in sorted(tuple(sorted(b)) for b in nx.bridges(G)):
        H = G.copy()
        H.remove_edge(u, v)
        sides: list[list[str]] = [sorted(nx.node_connected_component(H, x)) for x in (u, v)]
        group = min(sides, key=lambda c: (len(c), c))
        key = next(k for k in edges if set(k) == {u, v})
        if frozenset([key]) in seen:
            continue
        joins.append((group, sorted(everyone - set(group)), [key]))
        seen.add(frozenset([key]))
    joins.sort(key=lambda j: (-len(j[0]), j[0]))
    return joins


def conditioning(points: np.ndarray, normals: np.ndarray) -> float:
    """How well point-to-plane residuals at ``points`` (with ``normals``) constrain a rigid motion: the smallest
    over the largest eigenvalue of the 6x6 information ``sum J^T J``, ``J = [(p - c) x n / L, n]``, with the
    points centred at their centroid ``c`` and scaled by their RMS radius ``L`` so that rotation and translation
    weigh alike. A plane (a floor, one wall) leaves three motions free and gives ~0; a room corner is well
    conditioned."""
    if len(points) < 6:
        return 0.0
    c = points.mean(axis=0)
    q = points - c
    L = float(np.sqrt((q**2).sum(axis=1).mean())) or 1.0
    J = np.hstack([np.cross(q / L, normals), normals])
    w = np.linalg.eigvalsh(J.T @ J)
    return float(max(w[0], 0.0) / w[-1]) if w[-1] > 0 else 0.0


def check_pair(a: Any, b: Any, a_from_b: np.ndarray, voxel: float, free_space: bool,
               config: JoinCheckConfig, margin_violation: float) -> PairCheck:
    """Verify scans ``a`` and ``b`` (working scans) placed by ``a_from_b`` (maps b into a)."""
    from engine.matching.verification import free_space_counts

    pb = transform_points(a_from_b, b.coarse)
    nb = b.coarse_normals @ a_from_b[:3, :3].T
    d, idx = a.tree("coarse").query(pb, distance_upper_bound=voxel)
    hit = np.isfinite(d)
    agree = np.zeros(len(pb), dtype=bool)
    if hit.any():
        cos = np.abs(np.einsum("ij,ij->i", nb[hit], a.coarse_normals[idx[hit]]))
        agree[np.flatnonzero(hit)[cos >= np.cos(np.radians(config.normal_angle_deg))]] = True
    overlap = float(agree.sum()) / max(1, min(len(a.coarse), len(b.coarse)))
    cond = conditioning(pb[agree], nb[agree]) if agree.sum() >= 6 else 0.0
    violation = None
    if free_space:
        # against the bins around each point too: on a correct 30-setup survey, ground seen at grazing
        # incidence put 16-18 % of a true pair's points "in free space" of their own bin alone
        v1, s1 = free_space_counts(a, pb, 1.5 * voxel, neighbourhood=True)
        v2, s2 = free_space_counts(b, transform_points(invert(a_from_b), a.coarse), 1.5 * voxel, neighbourhood=True)
        ratios = [v / (v + s) for v, s in ((v1, s1), (v2, s2)) if v + s > 0]
        violation = max(ratios) if ratios else None
    if violation is not None and violation > margin_violation:
        role: Literal["support", "contradiction", "weak", "none"] = "contradiction"
    elif overlap >= config.min_overlap and cond >= config.min_conditioning:
        role = "support"
    elif overlap >= config.min_overlap:
        role = "weak"
    else:
        role = "none"
    return PairCheck(a.name, b.name, overlap, cond, violation, role)


def join_verdict(supporting: int, contradicting: int, min_support: int) -> Verdict:
    """``contradicted`` when the pairs across a join that break the free-space check are at least as many as
    those that confirm it (a true pair breaks it now and then: 37 of 403 true pairs of a 30-setup synthetic
    survey did, 99 % of wrong placements did, so one stray pair must not outvote many that agree), else
    ``supported`` with at least ``min_support`` confirming pairs, else ``unverified``."""
    if contradicting and contradicting >= supporting:
        return "contradicted"
    return "supported" if supporting >= min_support else "unverified"


def check_joins(
    names: Sequence[str],
    edges: Sequence[EdgeKey],
    poses: Mapping[str, np.ndarray],
    working: Mapping[str, Any],
    voxel: float,
    config: JoinCheckConfig,
    *,
    free_space: bool = False,
    max_free_space_violation: float = 0.1,
    check: Callable[[], None] | None = None,
) -> list[Join]:
    """Every join between groups held together by at most ``config.max_cut_edges`` used ``edges``, with its
    verdict (see the module docstring). ``poses``: the final ``world_from_scan``; ``working``: the prepared scans
    by name (their ``coarse`` points and normals); ``check``: called between pairs (cancellation)."""
    todo = groups_and_joins(names, edges, config.max_cut_edges)
    if not todo:
        return []
    edge_pairs = {frozenset(k) for k in edges}
    world_boxes = {}
    for n in names:
        w = working[n]
        lo, hi = w.coarse.min(axis=0), w.coarse.max(axis=0)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        c = transform_points(poses[n], corners)
        world_boxes[n] = (c.min(axis=0), c.max(axis=0))
    joins: list[Join] = []
    for small, big, join_edges in todo:
        cands = []
        for a in big:
            for b in small:
                if frozenset((a, b)) in edge_pairs:
                    continue
                (alo, ahi), (blo, bhi) = world_boxes[a], world_boxes[b]
                if np.any(alo > bhi + voxel) or np.any(blo > ahi + voxel):
                    continue
                gap = float(np.linalg.norm((alo + ahi) / 2 - (blo + bhi) / 2))
                cands.append((gap, a, b))
        cands.sort()
        checks = []
        for _, a, b in cands[: config.max_pairs]:
            if check is not None:
                check()
            a_from_b = invert(poses[a]) @ poses[b]
            checks.append(check_pair(working[a], working[b], a_from_b, voxel, free_space, config,
                                     config.contradiction_factor * max_free_space_violation))
        support = [c for c in checks if c.role == "support"]
        contra = [c for c in checks if c.role == "contradiction"]
        verdict = join_verdict(len(support), len(contra), config.min_support)
        joins.append(Join(small, big, list(join_edges), verdict, len(checks), support, contra, config.min_support))
    return joins


def flagged_worst_first(joins: Sequence[Join]) -> list[Join]:
    """The flagged joins, by verdict (:data:`JOIN_ORDER`), then largest group first."""
    return sorted((j for j in joins if j.flagged), key=lambda j: (JOIN_ORDER[j.verdict], -len(j.group)))


def join_summary(joins: list[Join] | None) -> dict[str, Any]:
    """What ``summary.json`` and the report say of the join check: whether it ran, how many joins it checked,
    and the flagged ones (with their text), worst first."""
    if joins is None:
        return {"checked": False, "joins": 0, "flagged": [], "text": "joins not checked (the alignment did not "
                "finish, the check is off, or the working copies are not loaded)"}
    flagged = flagged_worst_first(joins)
    contested = sum(j.verdict == "contested" for j in flagged)
    weak = len(flagged) - contested
    said = ([f"{weak} not supported by independent evidence"] if weak else []) + (
        [f"{contested} contested by a rival placement that overruled verified edges agree on"] if contested else [])
    text = (f"{len(flagged)} of {len(joins)} joins between groups of scans are flagged: {'; '.join(said)}"
            if flagged else
            f"every join between groups of scans is supported by independent evidence ({len(joins)} checked)"
            if joins else "the scans form one well-connected group: no weak join")
    return {"checked": True, "joins": len(joins), "flagged": [j.to_dict() for j in flagged], "text": text}


__all__ = ["FLAGGED_EXIT_CODE", "JOIN_ORDER", "Join", "PairCheck", "check_joins", "check_pair", "conditioning",
           "flagged_worst_first", "groups_and_joins", "join_summary"]
