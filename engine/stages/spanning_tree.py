"""Stage 2: initial global poses from a verified maximum-weight spanning tree over the enabled edges.

Edges are weighted by their verification score, boosted by how many consistent triangles (3-cycles whose
composed transform is close to the identity) they close and lowered by the inconsistent ones: a confident
wrong edge rarely closes a consistent cycle, a true one usually does.

A plain maximum spanning tree trusts every bridge it takes, and indoors a confident wrong edge (two
similar corners of a room) often outweighs the true, weaker bridge between two groups of scans. So the
tree is grown in two phases:

1. Kruskal over the *strong* edges (those closing a consistent triangle): groups of scans whose poses
   are tied together by verified cycles;
2. the groups are then merged one at a time, choosing among *all* candidate edges between two groups
   the merge with the best **evidence**: every other pair of scans across the two groups that the merge
   would make overlap is checked (``pair_evidence``: +overlap if the implied alignment verifies, -overlap
   if it is contradicted, e.g. by free-space violations), plus the support of the other candidate edges
   that agree with the merge. The merge with the most evidence wins, even against heavier edges.

Edges that contradict the final tree by more than the tolerances are reported as ``inconsistent``; the
pipeline disables them (flag, with the reason) unless the user enabled them explicitly.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from engine.core.config import SpanningTreeConfig
from engine.core.errors import DisconnectedGraphError
from engine.core.geometry import invert, pose_errors, project_to_so3
from engine.core.graph import EdgeKey
from engine.core.progress import NullProgress, Progress
from engine.stages.base import StageResult, timed

log = logging.getLogger(__name__)

NAME = "spanning_tree"

#: evidence(a, b, target_from_source with target=a, source=b) -> signed evidence for that alignment
PairEvidence = Callable[[str, str, np.ndarray], float]


@dataclass
class TreeEdge:
    source: str
    target: str
    target_from_source: np.ndarray
    weight: float
    #: set by the user: always trusted first and never reported inconsistent
    forced: bool = False


@dataclass
class TreeInputs:
    names: list[str]
    edges: list[TreeEdge]
    reference: str
    reference_pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    #: cycle tolerances (rotation in degrees, translation in scan units)
    cycle_rotation_deg: float = 5.0
    cycle_translation: float = 0.1
    #: tolerances beyond which an edge contradicts the tree
    inconsistent_rotation_deg: float = 10.0
    inconsistent_translation: float = 0.5
    pair_evidence: PairEvidence | None = None


@dataclass
class TreeResult(StageResult):
    poses: dict[str, np.ndarray] = field(default_factory=dict)
    tree_edges: list[EdgeKey] = field(default_factory=list)
    #: per edge: (consistent triangles, inconsistent triangles)
    cycles: dict[EdgeKey, tuple[int, int]] = field(default_factory=dict)
    weights: dict[EdgeKey, float] = field(default_factory=dict)
    #: edges that contradict the tree, with the reason
    inconsistent: dict[EdgeKey, str] = field(default_factory=dict)
    #: one line per group merge decided by evidence
    merges: list[str] = field(default_factory=list)
    #: median rotation closure error of the consistent triangles (degrees): the edges' noise level
    triangle_closure_deg: float | None = None


def triangle_consistency(
    edges: list[TreeEdge], rot_tol_deg: float, trans_tol: float, closures: list[float] | None = None
) -> dict[EdgeKey, tuple[int, int]]:
    """For every edge, how many triangles through it compose to (nearly) the identity, and how many not.

    ``closures``, if given, receives the rotation closure error (degrees) of every consistent triangle."""
    T: dict[tuple[str, str], np.ndarray] = {}
    adj: dict[str, set[str]] = defaultdict(set)
    for e in edges:
        T[(e.target, e.source)] = e.target_from_source  # maps source into target
        T[(e.source, e.target)] = invert(e.target_from_source)
        adj[e.source].add(e.target)
        adj[e.target].add(e.source)
    out: dict[EdgeKey, list[int]] = {(e.source, e.target): [0, 0] for e in edges}
    for e in edges:
        a, b = e.source, e.target
        for c in sorted(adj[a] & adj[b]):
            # a -> b -> c -> a must be the identity: T(a<-c) T(c<-b) T(b<-a)
            loop = T[(a, c)] @ T[(c, b)] @ T[(b, a)]
            rot, tr = pose_errors(loop, np.eye(4))
            ok = rot <= rot_tol_deg and tr <= trans_tol
            out[(a, b)][0 if ok else 1] += 1
            if ok and closures is not None:
                closures.append(rot)
    return {k: (v[0], v[1]) for k, v in out.items()}


def tree_weight(base: float, consistent: int, inconsistent: int) -> float:
    """Edge weight for the tree: the base score, raised by consistent triangles, lowered by broken ones."""
    return float(base) * (1.0 + consistent) / (1.0 + inconsistent)


class _Groups:
    """Union of scan groups, each with the poses of its scans in the group's own frame."""

    def __init__(self, names: list[str]):
        self.group = {n: n for n in names}
        self.members: dict[str, list[str]] = {n: [n] for n in names}
        self.pose: dict[str, np.ndarray] = {n: np.eye(4) for n in names}

    def merge_transform(self, e: TreeEdge) -> tuple[str, str, np.ndarray]:
        """(keep, absorbed, M): M maps the absorbed group's frame into the kept group's frame. The larger
        group is kept, so its poses (and the proposals that involve it) stay valid."""
        ga, gb = self.group[e.source], self.group[e.target]
        # world_from_target = world_from_source @ inv(target_from_source):
        # M puts the target's group into the source's group frame
        M = self.pose[e.source] @ invert(e.target_from_source) @ invert(self.pose[e.target])
        if len(self.members[gb]) > len(self.members[ga]) or (
            len(self.members[gb]) == len(self.members[ga]) and gb < ga
        ):
            return gb, ga, invert(M)
        return ga, gb, M

    def merge(self, keep: str, absorbed: str, M: np.ndarray) -> None:
        # M is rigid by construction; re-project its rotation so that rounding does not compound over many
        # merges (``invert`` assumes an orthonormal rotation: unprojected, 200 scans ended 0.6 off SO(3))
        M = M.copy()
        M[:3, :3] = project_to_so3(M[:3, :3])
        for n in self.members[absorbed]:
            self.pose[n] = M @ self.pose[n]
            self.group[n] = keep
        self.members[keep].extend(self.members.pop(absorbed))

    def consistent(self, e: TreeEdge, rot_tol: float, trans_tol: float) -> bool:
        T = invert(self.pose[e.target]) @ self.pose[e.source]
        r, t = pose_errors(T, e.target_from_source)
        return r <= rot_tol and t <= trans_tol


def _pair(a: str, b: str) -> tuple[str, str]:
    return (a, b) if a < b else (b, a)


def _proposals(
    groups: _Groups, cands: list[TreeEdge], weights: dict[EdgeKey, float], inputs: TreeInputs
) -> list[tuple[float, float, TreeEdge, str, str, np.ndarray]]:
    """The distinct merges that the candidate edges between two groups propose, best first:
    (evidence, weight, edge, keep, absorbed, M)."""
    options: list[tuple[TreeEdge, str, str, np.ndarray]] = []
    for e in cands:
        keep, absorbed, M = groups.merge_transform(e)
        if any(_same(M, o[3], keep == o[2], inputs) for o in options):
            continue  # agrees with a heavier candidate: the same merge
        options.append((e, keep, absorbed, M))
        if len(options) >= 8:
            break
    if len(options) == 1 and inputs.pair_evidence is None:
        e, keep, absorbed, M = options[0]
        return [(sum(c.weight for c in cands), weights[_key(e)], e, keep, absorbed, M)]
    out = [
        (_merge_evidence(groups, keep, absorbed, M, cands, inputs), weights[_key(e)], e, keep, absorbed, M)
        for e, keep, absorbed, M in options
    ]
    out.sort(key=lambda p: (-p[0], -p[1]))
    return out


def _merge_evidence(
    groups: _Groups, keep: str, absorbed: str, M: np.ndarray, candidates: list[TreeEdge],
    inputs: TreeInputs,
) -> float:
    """Signed evidence for placing group ``absorbed`` into ``keep``'s frame with ``M``."""
    pose = {n: groups.pose[n] for n in groups.members[keep]}
    pose.update({n: M @ groups.pose[n] for n in groups.members[absorbed]})
    ev = 0.0
    for e in candidates:  # candidate edges agreeing with the merge support it, the others count against
        T = invert(pose[e.target]) @ pose[e.source]
        r, t = pose_errors(T, e.target_from_source)
        ok = r <= inputs.inconsistent_rotation_deg and t <= inputs.inconsistent_translation
        ev += e.weight if ok else 0.0
    if inputs.pair_evidence is not None:
        for a in groups.members[keep]:
            for b in groups.members[absorbed]:
                ev += inputs.pair_evidence(a, b, invert(pose[a]) @ pose[b])
    return ev


def run(inputs: TreeInputs, config: SpanningTreeConfig, progress: Progress | None = None) -> TreeResult:
    """Grow the verified spanning tree and chain the poses from the reference scan."""
    progress = progress or NullProgress()
    with timed() as t:
        progress.start(NAME, len(inputs.names))
        closures: list[float] = []
        cycles = triangle_consistency(inputs.edges, inputs.cycle_rotation_deg, inputs.cycle_translation, closures)
        weights: dict[EdgeKey, float] = {}
        for e in inputs.edges:
            c, b = cycles[(e.source, e.target)]
            weights[(e.source, e.target)] = tree_weight(e.weight, c, b) + (1e6 if e.forced else 0.0)
        order = sorted(range(len(inputs.edges)), key=lambda i: (-weights[_key(inputs.edges[i])], i))
        groups = _Groups(inputs.names)
        tree: list[EdgeKey] = []
        merges: list[str] = []
        strong = [
            i for i in order
            if inputs.edges[i].forced or (cycles[_key(inputs.edges[i])][0] > cycles[_key(inputs.edges[i])][1])
        ]
        # 1. Kruskal over the strong (cycle-verified or user-forced) edges
        for i in strong:
            e = inputs.edges[i]
            if groups.group[e.source] == groups.group[e.target]:
                continue
            keep, absorbed, M = groups.merge_transform(e)
            groups.merge(keep, absorbed, M)
            tree.append(_key(e))
            progress.advance()
        # 2. merge the groups one at a time: every candidate edge between two groups proposes a merge
        #    (candidates that agree are one proposal); the proposal with the most evidence is taken
        rank = {i: r for r, i in enumerate(order)}
        between: dict[tuple[str, str], list[int]] = defaultdict(list)
        for i in order:
            e = inputs.edges[i]
            ga, gb = groups.group[e.source], groups.group[e.target]
            if ga != gb:
                between[_pair(ga, gb)].append(i)
        props: dict[tuple[str, str], list[tuple[float, float, TreeEdge, str, str, np.ndarray]]] = {
            pk: _proposals(groups, [inputs.edges[i] for i in lst], weights, inputs) for pk, lst in between.items()
        }
        while len(groups.members) > 1 and props:
            progress.check()
            pk = max(props, key=lambda k: props[k][0][:2])
            ev, _w, e, keep, absorbed, M = props[pk][0]
            rivals = props[pk][1:]
            merges.append(
                f"{e.source} -> {e.target}: joins {len(groups.members[absorbed])} scans to "
                f"{len(groups.members[keep])} (evidence {ev:.3f}"
                + ("; rejected " + ", ".join(f"{p[2].source} -> {p[2].target} ({p[0]:.3f})" for p in rivals)
                   if rivals else "")
                + ")"
            )
            groups.merge(keep, absorbed, M)
            tree.append(_key(e))
            progress.advance()
            # re-key the absorbed group's pairs; re-evaluate the pairs whose candidates (or, with pair
            # evidence, whose members) changed
            del between[pk], props[pk]
            changed: set[tuple[str, str]] = set()
            for k in [k for k in between if absorbed in k]:
                other = k[0] if k[1] == absorbed else k[1]
                nk = _pair(keep, other)
                between[nk] = sorted(between[nk] + between.pop(k), key=rank.__getitem__)
                props.pop(k, None)
                changed.add(nk)
            if inputs.pair_evidence is not None:
                changed |= {k for k in between if keep in k}
            for k in changed:
                props[k] = _proposals(groups, [inputs.edges[i] for i in between[k]], weights, inputs)
        progress.finish()
        if len(groups.members) > 1:
            comps = sorted((sorted(m) for m in groups.members.values()), key=len, reverse=True)
            raise DisconnectedGraphError(comps, context="spanning tree")
        # chain from the reference: world_from_scan = reference_pose @ inv(P_ref) @ P_scan
        G = inputs.reference_pose @ invert(groups.pose[inputs.reference])
        poses = {n: G @ groups.pose[n] for n in inputs.names}
        inconsistent: dict[EdgeKey, str] = {}
        noise = float(np.median(closures)) if closures else 0.0
        hops = _tree_distance(inputs.names, tree, inputs.reference)
        tree_set = set(tree)
        for e in inputs.edges:
            if e.forced or _key(e) in tree_set:
                continue
            T = invert(poses[e.target]) @ poses[e.source]
            r, tr = pose_errors(T, e.target_from_source)
            # a loop of L tree edges drifts like sqrt(L) times the edge noise: tolerate that much
            L = hops(e.source, e.target)
            rot_tol = max(inputs.inconsistent_rotation_deg, 4.0 * noise * np.sqrt(L))
            trans_tol = inputs.inconsistent_translation * rot_tol / inputs.inconsistent_rotation_deg
            if r > rot_tol or tr > trans_tol:
                inconsistent[_key(e)] = (
                    f"contradicts the verified spanning tree by {r:.1f} deg / {tr:.3g} "
                    f"(tolerance {rot_tol:.1f} deg / {trans_tol:.3g} over a {L}-edge loop)"
                )
    res = TreeResult(
        stage=NAME, seconds=t["seconds"], poses=poses, tree_edges=tree, cycles=cycles, weights=weights,
        inconsistent=inconsistent, merges=merges,
        triangle_closure_deg=float(np.median(closures)) if closures else None,
    )
    n_cons = sum(1 for c, _ in cycles.values() if c > 0)
    res.summary = {
        "tree_edges": len(tree),
        "edges": len(inputs.edges),
        "edges_in_consistent_triangle": n_cons,
        "groups_merged_by_evidence": len(merges),
        "inconsistent_edges": len(inconsistent),
        "median_triangle_closure_deg": res.triangle_closure_deg,
    }
    for m in merges:
        log.info("spanning tree merge: %s", m)
    log.info(
        "spanning tree: %d tree edges over %d scans; %d of %d edges close a consistent triangle; "
        "%d edges contradict the tree (%.3f s)",
        len(tree), len(inputs.names), n_cons, len(inputs.edges), len(inconsistent), res.seconds,
    )
    return res


def _tree_distance(names: list[str], tree: list[EdgeKey], root: str) -> Callable[[str, str], int]:
    """Number of tree edges between two scans (depths from the root and a walk up to the common ancestor)."""
    adj: dict[str, list[str]] = defaultdict(list)
    for a, b in tree:
        adj[a].append(b)
        adj[b].append(a)
    parent: dict[str, str | None] = {root: None}
    depth = {root: 0}
    stack = [root]
    while stack:
        x = stack.pop()
        for y in adj[x]:
            if y not in depth:
                parent[y], depth[y] = x, depth[x] + 1
                stack.append(y)

    def dist(a: str, b: str) -> int:
        if a not in depth or b not in depth:
            return len(names)
        n = 0
        while a != b:
            if depth[a] >= depth[b]:
                a = parent[a]  # type: ignore[assignment]
            else:
                b = parent[b]  # type: ignore[assignment]
            n += 1
        return n

    return dist


def _same(M: np.ndarray, other: np.ndarray, flipped: bool, inputs: TreeInputs) -> bool:
    """Whether two group merges place the groups the same way, up to the drift a loop accumulates (the
    contradiction tolerances): such merges are one hypothesis, and averaging resolves their difference."""
    if flipped:
        other = invert(other)
    r, t = pose_errors(M, other)
    return r <= inputs.inconsistent_rotation_deg and t <= inputs.inconsistent_translation


def _key(e: TreeEdge) -> EdgeKey:
    return (e.source, e.target)


__all__ = ["TreeEdge", "TreeInputs", "TreeResult", "run", "triangle_consistency", "tree_weight"]
