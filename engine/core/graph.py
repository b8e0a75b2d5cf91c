"""The pose graph: scans are nodes with a current ``world_from_scan``; pairwise results are edges.

Edges carry ``target_from_source`` (``p_target = target_from_source @ p_source``), the point
correspondences the pairwise stage used (``source_points[k]`` in the source frame matches
``target_points[k]`` in the target frame), metrics, an ``accepted`` decision from the pairwise stage, an
``enabled`` flag and a ``weight``. Edges are disabled by a flag and never deleted; the graph's
connectivity over the enabled edges is checked after every change.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from engine.core.errors import DisconnectedGraphError, EdgeError
from engine.core.geometry import invert, validate_transform

log = logging.getLogger(__name__)

EdgeKey = tuple[str, str]
DisconnectedPolicy = Literal["error", "largest_component"]


@dataclass
class Node:
    """A scan in the graph and its current global pose."""

    name: str
    world_from_scan: np.ndarray = field(default_factory=lambda: np.eye(4))
    #: False for scans left out because they are not connected to the main component
    included: bool = True
    num_points: int = 0
    #: content fingerprint of the scan (``engine.matching.cache.scan_fingerprint``; "" unknown): a results folder keeps
    #: it so that an export or report from it notices a scan file changed since the alignment
    fingerprint: str = ""


@dataclass
class Edge:
    """A pairwise registration result between two scans."""

    source: str
    target: str
    target_from_source: np.ndarray
    method: str = "unknown"
    source_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    target_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    metrics: dict[str, Any] = field(default_factory=dict)
    #: the pairwise stage's decision: True when the pair was judged overlapping and registered
    accepted: bool = True
    reason: str = ""
    enabled: bool = True
    #: trust weight in [0, 1] (set by rotation averaging's robust reweighting)
    weight: float = 1.0
    #: per-stage consistency of the edge with the global poses: {stage: {metric: value}}
    residuals: dict[str, dict[str, float]] = field(default_factory=dict)
    #: the user set ``enabled`` explicitly (automatic checks leave such edges alone)
    user_set: bool = False
    #: disabled by an automatic global check (re-decided whenever that check runs again)
    auto_disabled: bool = False
    disabled_reason: str = ""
    #: held out of the global stages as an independent check of their result (config ``check_links``); chosen
    #: again whenever the spanning tree runs, never a bridge the graph needs
    check_link: bool = False

    def __post_init__(self) -> None:
        if self.source == self.target:
            raise EdgeError(self.source, self.target, "an edge must join two different scans")
        self.target_from_source = validate_transform(
            self.target_from_source, name=f"edge {self.source} -> {self.target}"
        )
        self.source_points = np.asarray(self.source_points, dtype=np.float64).reshape(-1, 3)
        self.target_points = np.asarray(self.target_points, dtype=np.float64).reshape(-1, 3)
        if self.source_points.shape != self.target_points.shape:
            raise EdgeError(
                self.source,
                self.target,
                f"correspondence arrays differ in shape: {self.source_points.shape} vs {self.target_points.shape}",
            )
        if not (np.isfinite(self.source_points).all() and np.isfinite(self.target_points).all()):
            raise EdgeError(self.source, self.target, "correspondences contain NaN or inf")
        if not self.accepted and not self.user_set:
            self.enabled = False  # a rejected pair is off unless the user overrode the verification

    @property
    def key(self) -> EdgeKey:
        return (self.source, self.target)

    @property
    def num_correspondences(self) -> int:
        return int(self.source_points.shape[0])

    def copy_as(self, **changes: Any) -> Edge:
        """A copy of the edge (arrays and dicts copied) with ``changes`` applied."""
        import dataclasses

        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields.update(target_from_source=self.target_from_source.copy(), metrics=dict(self.metrics),
                      residuals={s: dict(r) for s, r in self.residuals.items()})
        fields.update(changes)
        return Edge(**fields)

    def other(self, name: str) -> str:
        return self.target if name == self.source else self.source

    def transform_from(self, name: str) -> np.ndarray:
        """The edge transform mapping scan ``name`` into the other scan of the edge."""
        if name == self.source:
            return self.target_from_source
        if name == self.target:
            return invert(self.target_from_source)
        raise EdgeError(self.source, self.target, f"scan {name!r} is not an end of this edge")


GraphListener = Callable[[str, dict[str, Any]], None]


class PoseGraph:
    """Nodes (scans) and edges (pairwise results) with connectivity checks.

    Events ``"node_pose"``, ``"edge_enabled"``, ``"edge_added"``, ``"edges_changed"`` are sent to
    listeners registered with :meth:`subscribe` (the session model and the GUI use them).
    """

    def __init__(self, names: Iterable[str] = (), disconnected: DisconnectedPolicy = "error",
                 excluded: Iterable[str] = ()):
        self.nodes: dict[str, Node] = {}
        self._edges: dict[EdgeKey, Edge] = {}
        self.disconnected: DisconnectedPolicy = disconnected
        #: scans the user left out (config ``excluded_scans``): never included, their edges unused, and
        #: connectivity is that of the other scans
        self.excluded: set[str] = set(excluded)
        self._listeners: list[GraphListener] = []
        #: per scan, the point of its frame where :meth:`edge_consistency` measures the translation (absent:
        #: the frame's origin); the pipeline sets the centre of a scan far from its origin (``Pipeline._anchors``)
        self.anchors: dict[str, np.ndarray] = {}
        for n in names:
            self.add_node(n)

    # ----------------------------------------------------------------- events
    def subscribe(self, fn: GraphListener) -> None:
        self._listeners.append(fn)

    def unsubscribe(self, fn: GraphListener) -> None:
        self._listeners = [f for f in self._listeners if f is not fn]

    def _emit(self, event: str, **info: Any) -> None:
        for fn in list(self._listeners):
            fn(event, info)

    # ------------------------------------------------------------------ nodes
    def add_node(self, name: str, world_from_scan: np.ndarray | None = None, num_points: int = 0) -> Node:
        if name in self.nodes:
            raise EdgeError(name, name, f"duplicate scan name {name!r}")
        pose = np.eye(4) if world_from_scan is None else validate_transform(world_from_scan, f"pose of {name!r}")
        node = Node(name=name, world_from_scan=pose, num_points=num_points, included=name not in self.excluded)
        self.nodes[name] = node
        return node

    @property
    def names(self) -> list[str]:
        return list(self.nodes)

    def pose(self, name: str) -> np.ndarray:
        return self.nodes[name].world_from_scan

    def set_poses(self, poses: dict[str, np.ndarray]) -> None:
        for name, T in poses.items():
            if name not in self.nodes:
                raise EdgeError(name, name, f"unknown scan {name!r}")
            self.nodes[name].world_from_scan = validate_transform(T, f"pose of {name!r}")
        self._emit("node_pose", names=list(poses))

    def set_solved_poses(self, poses: dict[str, np.ndarray], reference: str) -> None:
        """Set the poses a stage solved. The scans it did not solve (left out of the alignment) keep their
        pose relative to the ``reference`` scan: when the reference, or its pose, changes, every pose stays
        in the one frame."""
        from engine.core.geometry import invert

        carried: dict[str, np.ndarray] = {}
        if reference in poses and reference in self.nodes:
            before = self.nodes[reference].world_from_scan
            if not np.array_equal(poses[reference], before):  # else they keep their poses as they are
                change = np.asarray(poses[reference], dtype=np.float64) @ invert(before)
                carried = {n: change @ node.world_from_scan for n, node in self.nodes.items() if n not in poses}
        self.set_poses({**poses, **carried})

    def poses(self) -> dict[str, np.ndarray]:
        return {n: node.world_from_scan.copy() for n, node in self.nodes.items()}

    # ------------------------------------------------------------------ edges
    def add_edge(self, edge: Edge, replace: bool = False) -> Edge:
        for end in (edge.source, edge.target):
            if end not in self.nodes:
                raise EdgeError(edge.source, edge.target, f"unknown scan {end!r}")
        key = edge.key
        rev = (edge.target, edge.source)
        if rev in self._edges:
            raise EdgeError(edge.source, edge.target, "the reverse edge already exists")
        if key in self._edges and not replace:
            raise EdgeError(edge.source, edge.target, "edge already exists")
        self._edges[key] = edge
        self._emit("edge_added", key=key)
        return edge

    def edge(self, source: str, target: str) -> Edge:
        e = self._edges.get((source, target)) or self._edges.get((target, source))
        if e is None:
            raise EdgeError(source, target, "no such edge")
        return e

    def get(self, key: EdgeKey) -> Edge | None:
        """The edge stored under ``key`` in this orientation (``(source, target)``), or None."""
        return self._edges.get(key)

    def has_edge(self, a: str, b: str) -> bool:
        return (a, b) in self._edges or (b, a) in self._edges

    @property
    def edges(self) -> list[Edge]:
        """All edges, including rejected and disabled ones, in insertion order."""
        return list(self._edges.values())

    def enabled_edges(self) -> list[Edge]:
        """Edges used by the global stages: enabled, with both ends included."""
        return [
            e
            for e in self._edges.values()
            if e.enabled and not e.check_link and self.nodes[e.source].included and self.nodes[e.target].included
        ]

    def __iter__(self) -> Iterator[Edge]:
        return iter(self._edges.values())

    def set_enabled(self, source: str, target: str, enabled: bool) -> list[str]:
        """Enable or disable an edge, then recheck connectivity.

        With the ``"error"`` policy a change that disconnects the graph is undone and raises
        ``DisconnectedGraphError``. With ``"largest_component"`` it is kept and the scans outside the
        largest component are marked as not included; their names are returned.
        """
        return self.set_enabled_many([(source, target)], enabled)

    def set_enabled_many(self, keys: Iterable[EdgeKey], enabled: bool, user: bool = True) -> list[str]:
        """Enable or disable several edges at once (one connectivity check). ``user`` marks the decision as
        the user's, which automatic checks then respect."""
        edges = [self.edge(a, b) for a, b in keys]
        if enabled:
            for e in edges:
                if not e.accepted:
                    log.info("enabling edge %s -> %s that pairwise registration rejected (%s)",
                             e.source, e.target, e.reason)
        previous = [(e.enabled, e.user_set, e.auto_disabled, e.disabled_reason) for e in edges]
        for e in edges:
            e.enabled = enabled
            if user:
                e.user_set, e.auto_disabled = True, False
                e.disabled_reason = "" if enabled else "disabled by the user"
        try:
            left_out = self.check_connectivity(context="after changing edges", pending=True)
        except DisconnectedGraphError:
            for e, p in zip(edges, previous, strict=True):
                e.enabled, e.user_set, e.auto_disabled, e.disabled_reason = p
            raise
        self._emit("edge_enabled", keys=[e.key for e in edges], enabled=enabled)
        return left_out

    # ----------------------------------------------------------- connectivity
    def components(self, edges: Iterable[Edge] | None = None, pending: bool = False) -> list[list[str]]:
        """Connected components of the scans the user did not leave out, over the given edges (default:
        enabled edges; with ``pending``, also the edges the automatic checks turned off, which the spanning
        tree decides again when it runs), largest first."""
        from scipy.cluster.hierarchy import DisjointSet

        names = [n for n in self.nodes if n not in self.excluded]
        groups = DisjointSet(names)
        if edges is None:
            # pending: a check link, like an edge the automatic checks turned off, is decided again by the tree
            use = [e for e in self._edges.values()
                   if (e.enabled and (not e.check_link or pending)) or (pending and e.auto_disabled and not e.user_set)]
        else:
            use = list(edges)
        for e in use:
            if e.source in groups and e.target in groups:
                groups.merge(e.source, e.target)
        order = {n: i for i, n in enumerate(self.nodes)}
        comps = [sorted(g, key=order.__getitem__) for g in groups.subsets()]
        comps.sort(key=lambda c: (-len(c), order[c[0]]))
        return comps

    def is_connected(self) -> bool:
        return len(self.components()) <= 1

    def check_connectivity(self, context: str = "", pending: bool = False) -> list[str]:
        """Apply the disconnected-graph policy; return the names of scans left out (possibly none).

        ``pending``: after a user's change, before the spanning tree runs again: an edge the automatic checks
        turned off counts as on, as the spanning tree takes that decision again (an edit is refused only when
        no decision of the spanning tree could connect the graph)."""
        comps = self.components(pending=pending)
        for n, node in self.nodes.items():
            node.included = n not in self.excluded
        if len(comps) <= 1:
            return []
        if self.disconnected == "error":
            raise DisconnectedGraphError(comps, context=context)
        left = [n for c in comps[1:] for n in c]
        for n in left:
            self.nodes[n].included = False
        log.warning(
            "pose graph is disconnected into %d components; keeping the largest (%d scans), leaving out: %s",
            len(comps), len(comps[0]), ", ".join(left),
        )
        return left

    def set_excluded(self, names: Iterable[str], disconnected: DisconnectedPolicy | None = None) -> list[str]:
        """Leave ``names`` out (and bring every other scan back), under the ``disconnected`` policy (default:
        the current one), then recheck connectivity; returns the scans left out because they are not
        connected. On ``DisconnectedGraphError`` nothing changes."""
        before = (set(self.excluded), self.disconnected)
        self.excluded, self.disconnected = set(names), disconnected or self.disconnected
        try:
            return self.check_connectivity(context="after leaving out scans", pending=True)
        except DisconnectedGraphError:
            self.excluded, self.disconnected = before
            self.check_connectivity(pending=True)
            raise

    def is_used(self, e: Edge) -> bool:
        """Whether the global stages use the edge: enabled, not a check link, and both of its scans in the
        alignment."""
        return e.enabled and not e.check_link and self.nodes[e.source].included and self.nodes[e.target].included

    def choose_check_links(self, fraction: float, seed: int) -> list[EdgeKey]:
        """Hold ``fraction`` of the enabled edges out of the global stages as check links (seeded), never an
        edge the user set and never a bridge of what remains, so that the graph stays connected. Earlier check
        links are put back first. Returns the keys held out."""
        import networkx as nx

        for e in self._edges.values():
            e.check_link = False
            e.metrics.pop("check_link", None)
        pool = [e for e in self.enabled_edges() if not e.user_set]
        want = int(round(fraction * len(self.enabled_edges()))) if fraction > 0 else 0
        if want == 0:
            return []
        G = nx.Graph()
        G.add_nodes_from(self.included_names())
        G.add_edges_from(e.key for e in self.enabled_edges())
        order = np.random.default_rng(seed).permutation(len(pool))
        held: list[EdgeKey] = []
        for i in order:
            if len(held) >= want:
                break
            e = pool[int(i)]
            if G.number_of_edges(e.source, e.target) == 0:
                continue
            G.remove_edge(e.source, e.target)
            if nx.has_path(G, e.source, e.target):
                e.check_link = True
                e.metrics["check_link"] = True  # so that a project keeps it (metrics are stored with the edge)
                held.append(e.key)
            else:  # a bridge of what remains: the graph needs it
                G.add_edge(e.source, e.target)
        return held

    def included_names(self) -> list[str]:
        return [n for n, node in self.nodes.items() if node.included]

    # -------------------------------------------------------------- residuals
    def edge_consistency(self, edge: Edge) -> dict[str, float]:
        """How well an edge agrees with the current global poses.

        ``rotation_deg``: angle of ``inv(edge) @ relative(global)``; ``translation``: how far apart the edge
        and the global relative pose put the source's anchor (:attr:`anchors`; the frame's origin, so the
        distance between the two relative translations, for a scan that lies around it); ``rmse``: RMS distance of the edge's
        correspondences mapped with the global poses (in the target frame); ``inlier_rmse`` is the
        same over the correspondences that the edge itself fits (its own inliers).
        """
        from engine.core.geometry import pose_errors, transform_points

        T_glob = invert(self.pose(edge.target)) @ self.pose(edge.source)
        rot, trans = pose_errors(T_glob, edge.target_from_source)
        a = self.anchors.get(edge.source)
        if a is not None and a.any():
            trans = float(np.linalg.norm(T_glob[:3, :3] @ a + T_glob[:3, 3]
                                         - edge.target_from_source[:3, :3] @ a - edge.target_from_source[:3, 3]))
        out = {"rotation_deg": rot, "translation": trans}
        if edge.num_correspondences:
            d = np.linalg.norm(transform_points(T_glob, edge.source_points) - edge.target_points, axis=1)
            out["rmse"] = float(np.sqrt(np.mean(d**2)))
            own = np.linalg.norm(
                transform_points(edge.target_from_source, edge.source_points) - edge.target_points, axis=1
            )
            thr = edge.metrics.get("inlier_threshold")
            mask = own < thr if thr else np.ones(own.shape, bool)
            if mask.any():
                out["inlier_rmse"] = float(np.sqrt(np.mean(d[mask] ** 2)))
        return out

    def record_residuals(self, stage: str) -> None:
        """Store every edge's consistency with the current poses under ``stage``. An edge with a scan outside
        the alignment gets none, and loses what it had (the scan's pose is no longer solved)."""
        for e in self._edges.values():
            if not (self.nodes[e.source].included and self.nodes[e.target].included):
                e.residuals.clear()
                continue
            if e.accepted or e.enabled:  # enabled: also a rejected pair the user put into the graph
                e.residuals[stage] = self.edge_consistency(e)
        self._emit("edges_changed", stage=stage)

    # ------------------------------------------------------------------ misc
    def copy(self) -> PoseGraph:
        g = PoseGraph(disconnected=self.disconnected, excluded=self.excluded)
        g.anchors = {n: a.copy() for n, a in self.anchors.items()}
        for n, node in self.nodes.items():
            g.nodes[n] = Node(n, node.world_from_scan.copy(), node.included, node.num_points, node.fingerprint)
        for k, e in self._edges.items():
            g._edges[k] = e.copy_as()
        return g

    def validate(self) -> None:
        """Raise ``InvalidTransformError`` naming the first node whose pose is not a rigid transform."""
        for node in self.nodes.values():
            validate_transform(node.world_from_scan, f"pose of {node.name!r}")


def edge_rmse(edge: Any, stages: list[str]) -> tuple[float | None, str | None]:
    """An edge's RMSE under the global poses: from the last stage (in ``stages`` order) that recorded
    residuals (its own-inlier RMSE when available, else all correspondences), with that stage's name."""
    for s in reversed(stages):
        r = edge.residuals.get(s)
        if r:
            v = r.get("inlier_rmse", r.get("rmse"))
            if v is not None:
                return float(v), s
    return None, None
