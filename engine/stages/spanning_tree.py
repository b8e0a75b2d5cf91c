"""Stage 2: initial global poses from a maximum-weight spanning tree over the enabled edges.

Edges are weighted by their verification score (or inlier count / overlap), boosted by how many
consistent triangles (3-cycles whose composed transform is close to the identity) they close, and
penalised by the inconsistent ones: a confident wrong edge rarely closes a consistent cycle, a true one
usually does. Poses are chained from the reference scan along the tree (Prim's algorithm from the
reference, so ties are broken deterministically).
"""

from __future__ import annotations

import heapq
import logging
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from engine.config import SpanningTreeConfig
from engine.errors import DisconnectedGraphError
from engine.geometry import invert, pose_errors
from engine.graph import EdgeKey
from engine.progress import NullProgress, Progress
from engine.stages.base import StageResult, timed

log = logging.getLogger(__name__)

NAME = "spanning_tree"


@dataclass
class TreeEdge:
    source: str
    target: str
    target_from_source: np.ndarray
    weight: float


@dataclass
class TreeInputs:
    names: list[str]
    edges: list[TreeEdge]
    reference: str
    reference_pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    #: cycle tolerances (rotation in degrees, translation in scan units)
    cycle_rotation_deg: float = 5.0
    cycle_translation: float = 0.1


@dataclass
class TreeResult(StageResult):
    poses: dict[str, np.ndarray] = field(default_factory=dict)
    tree_edges: list[EdgeKey] = field(default_factory=list)
    #: per edge: (consistent triangles, inconsistent triangles)
    cycles: dict[EdgeKey, tuple[int, int]] = field(default_factory=dict)
    weights: dict[EdgeKey, float] = field(default_factory=dict)


def triangle_consistency(
    edges: list[TreeEdge], rot_tol_deg: float, trans_tol: float
) -> dict[EdgeKey, tuple[int, int]]:
    """For every edge, how many triangles through it compose to (nearly) the identity, and how many not."""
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
            out[(a, b)][0 if (rot <= rot_tol_deg and tr <= trans_tol) else 1] += 1
    return {k: (v[0], v[1]) for k, v in out.items()}


def tree_weight(base: float, consistent: int, inconsistent: int) -> float:
    """Edge weight for the tree: the base score, raised by consistent triangles, lowered by broken ones."""
    return float(base) * (1.0 + consistent) / (1.0 + inconsistent)


def run(inputs: TreeInputs, config: SpanningTreeConfig, progress: Progress | None = None) -> TreeResult:
    """Chain poses from the reference along the maximum-weight spanning tree."""
    progress = progress or NullProgress()
    with timed() as t:
        progress.start(NAME, len(inputs.names))
        cycles = triangle_consistency(inputs.edges, inputs.cycle_rotation_deg, inputs.cycle_translation)
        adj: dict[str, list[tuple[float, int, TreeEdge]]] = defaultdict(list)
        weights: dict[EdgeKey, float] = {}
        for i, e in enumerate(inputs.edges):
            c, b = cycles[(e.source, e.target)]
            w = tree_weight(e.weight, c, b)
            weights[(e.source, e.target)] = w
            adj[e.source].append((w, i, e))
            adj[e.target].append((w, i, e))
        poses = {inputs.reference: inputs.reference_pose.copy()}
        tree: list[EdgeKey] = []
        heap: list[tuple[float, int, str]] = []

        def push(node: str) -> None:
            for w, i, _e in adj[node]:
                heapq.heappush(heap, (-w, i, node))

        push(inputs.reference)
        progress.advance()
        while heap:
            progress.check()
            _, i, frm = heapq.heappop(heap)
            e = inputs.edges[i]
            to = e.target if frm == e.source else e.source
            if to in poses:
                continue
            # p_world = world_from_frm @ frm_from_to @ p_to
            frm_from_to = invert(e.target_from_source) if frm == e.source else e.target_from_source
            poses[to] = poses[frm] @ frm_from_to
            tree.append((e.source, e.target))
            push(to)
            progress.advance()
        progress.finish()
        missing = [n for n in inputs.names if n not in poses]
        if missing:
            reached = [n for n in inputs.names if n in poses]
            raise DisconnectedGraphError([reached, *([m] for m in missing)], context="spanning tree")
    res = TreeResult(stage=NAME, seconds=t["seconds"], poses=poses, tree_edges=tree, cycles=cycles, weights=weights)
    n_cons = sum(1 for c, _ in cycles.values() if c > 0)
    res.summary = {
        "tree_edges": len(tree),
        "edges": len(inputs.edges),
        "edges_in_consistent_triangle": n_cons,
        "edges_in_inconsistent_triangle_only": sum(1 for c, b in cycles.values() if c == 0 and b > 0),
    }
    log.info(
        "spanning tree: %d tree edges over %d scans; %d of %d edges close a consistent triangle (%.3f s)",
        len(tree), len(inputs.names), n_cons, len(inputs.edges), res.seconds,
    )
    return res
