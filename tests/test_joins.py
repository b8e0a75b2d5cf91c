"""The weak-join check (engine.app.joins) on synthetic scenes with ground truth: groups held together by few
edges are found; a join is supported only by other overlapping pairs whose overlap constrains all six motions;
a group placed by a mutually consistent wrong cluster of edges, or hung on a lone bridge, is flagged."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from scipy.spatial import cKDTree

from engine.app.joins import (
    HOLDING_WEIGHT,
    check_joins,
    conditioning,
    groups_and_joins,
    holding_edges,
    join_summary,
    join_verdict,
)
from engine.core.config import JoinCheckConfig
from engine.core.geometry import invert, make_transform, so3_exp, transform_points


@dataclass
class _Working:
    """The parts of a WorkingScan the check reads."""

    name: str
    coarse: np.ndarray
    coarse_normals: np.ndarray
    depth_map: Any = None
    _trees: dict = field(default_factory=dict)

    def tree(self, which: str) -> cKDTree:
        if which not in self._trees:
            self._trees[which] = cKDTree(getattr(self, which))
        return self._trees[which]


def _face(rng, origin, u, v, n, spacing):
    """Points on the rectangle origin + a u + b v (a, b in [0, 1]) with normal n, about ``spacing`` apart."""
    k = max(4, int(np.linalg.norm(u) * np.linalg.norm(v) / spacing**2))
    ab = rng.random((k, 2))
    pts = origin + ab[:, :1] * u + ab[:, 1:] * v
    return pts, np.repeat(np.asarray(n, float)[None], k, axis=0)


def _corridor(rng, length=16.0, spacing=0.05):
    """A floor and walls with boxes of random sizes along them: no two places look alike."""
    parts = [_face(rng, np.zeros(3), np.array([length, 0, 0]), np.array([0, 4.0, 0]), [0, 0, 1], spacing),
             _face(rng, np.zeros(3), np.array([length, 0, 0]), np.array([0, 0, 2.5]), [0, 1, 0], spacing),
             _face(rng, np.array([0, 4.0, 0]), np.array([length, 0, 0]), np.array([0, 0, 2.5]), [0, -1, 0], spacing)]
    for x in np.arange(0.3, length - 0.5, 0.9):
        w, d, h = rng.uniform(0.2, 0.6, 3)
        y = rng.uniform(0.2, 3.2)
        o = np.array([x, y, 0.0])
        parts += [_face(rng, o + [0, 0, h], [w, 0, 0], [0, d, 0], [0, 0, 1], spacing),
                  _face(rng, o, [w, 0, 0], [0, 0, h], [0, -1, 0], spacing),
                  _face(rng, o + [0, d, 0], [w, 0, 0], [0, 0, h], [0, 1, 0], spacing),
                  _face(rng, o, [0, d, 0], [0, 0, h], [-1, 0, 0], spacing),
                  _face(rng, o + [w, 0, 0], [0, d, 0], [0, 0, h], [1, 0, 0], spacing)]
    return np.vstack([p for p, _ in parts]), np.vstack([n for _, n in parts])


def _scans(width: float, step: float, n: int = 10, seed: int = 0):
    """``n`` scans of the corridor, scan i seeing x in [step i, step i + width], each in its own frame; returns
    the working stand-ins and the true world_from_scan."""
    rng = np.random.default_rng(seed)
    pts, nrm = _corridor(rng, length=step * (n - 1) + width)
    working, truth = {}, {}
    for i in range(n):
        name = f"s{i:02d}"
        keep = (pts[:, 0] >= step * i) & (pts[:, 0] <= step * i + width)
        T = make_transform(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 5)
        local = transform_points(invert(T), pts[keep]) + rng.normal(scale=0.003, size=(int(keep.sum()), 3))
        working[name] = _Working(name, local, nrm[keep] @ T[:3, :3])
        truth[name] = T
    return working, truth


def _two_cliques(names):
    a, b = names[:5], names[5:]
    edges = [(x, y) for g in (a, b) for k, x in enumerate(g) for y in g[k + 1:]]
    return a, b, edges


def test_conditioning_tells_a_plane_from_a_corner():
    rng = np.random.default_rng(1)
    plane, pn = _face(rng, np.zeros(3), np.array([3.0, 0, 0]), np.array([0, 3.0, 0]), [0, 0, 1], 0.05)
    assert conditioning(plane, pn) < 1e-9
    walls = [_face(rng, np.zeros(3), np.array([3.0, 0, 0]), np.array([0, 0, 3.0]), [0, 1, 0], 0.05),
             _face(rng, np.zeros(3), np.array([0, 3.0, 0]), np.array([0, 0, 3.0]), [1, 0, 0], 0.05)]
    corridor = np.vstack([plane, walls[0][0]]), np.vstack([pn, walls[0][1]])
    assert conditioning(*corridor) < 1e-9  # floor + one wall: sliding along the wall stays free
    corner = np.vstack([plane, walls[0][0], walls[1][0]]), np.vstack([pn, walls[0][1], walls[1][1]])
    assert conditioning(*corner) > 0.05


def test_groups_and_joins_find_the_few_edges_between_groups():
    names = [f"s{i:02d}" for i in range(10)]
    a, b, edges = _two_cliques(names)
    assert groups_and_joins(names, [*edges, ("s04", "s05")], max_cut_edges=3) == [(b, a, [("s04", "s05")])]
    three = [("s04", "s05"), ("s03", "s06"), ("s02", "s07")]
    assert groups_and_joins(names, [*edges, *three], max_cut_edges=3) == [(b, a, sorted(three))]
    # held by three edges: no weak join when only cuts of up to two edges count as weak
    assert groups_and_joins(names, [*edges, *three], max_cut_edges=2) == []
    # a scan hanging on one edge is a bridge; one held by two edges closes loops and is no join
    leaf = groups_and_joins([*names, "x"], [*edges, *three, ("x", "s00")], max_cut_edges=2)
    assert leaf == [(["x"], names, [("x", "s00")])]
    assert groups_and_joins([*names, "x"], [*edges, *three, ("x", "s00"), ("x", "s01")], max_cut_edges=2) == []
    assert groups_and_joins(["a", "b"], [("a", "b")], max_cut_edges=3) == []  # the pair is the whole alignment
    assert groups_and_joins(["a", "b", "c"], [("a", "b"), ("b", "c")], max_cut_edges=3) == [
        (["a"], ["b", "c"], [("a", "b")]), (["c"], ["a", "b"], [("b", "c")])]


def test_an_edge_the_averaging_down_weighted_holds_nothing():
    """Two scans that hang on the rest by one edge and one that rotation averaging down-weighted to 0 (as on
    a synthetic 6-DoF survey: a wrong edge at weight 1.00 held the pair 82° off, a second wrong edge at 0.00
    made the cut two edges, so no join was checked): the down-weighted edge does not count, the pair is a
    group hanging on a lone edge, and it is checked."""
    from engine.core.graph import Edge, PoseGraph

    names = [f"s{i:02d}" for i in range(10)]
    _, _, edges = _two_cliques(names)
    g = PoseGraph([*names, "x", "y"])
    for s, t in [*edges, ("s00", "s05"), ("s01", "s06"), ("s02", "s07"), ("s03", "s08"), ("x", "y"), ("x", "s00"),
                 ("y", "s06")]:
        g.add_edge(Edge(s, t, np.eye(4)))
    everyone = sorted([*names, "x", "y"])
    assert groups_and_joins(everyone, holding_edges(g), max_cut_edges=3) == []  # x and y close a loop
    g.edge("y", "s06").weight = 0.0
    assert groups_and_joins(everyone, holding_edges(g), max_cut_edges=3) == [
        (["x", "y"], names, [("x", "s00")]), (["y"], sorted([*names, "x"]), [("x", "y")])]  # and y hangs on x
    g.edge("y", "s06").weight = HOLDING_WEIGHT  # at the limit it holds again
    assert groups_and_joins(everyone, holding_edges(g), max_cut_edges=3) == []
    g.set_enabled("x", "s00", False)  # and a disabled edge never did
    assert ("s00", "x") not in holding_edges(g) and ("x", "s00") not in holding_edges(g)


def test_a_right_join_is_supported_by_other_overlapping_pairs():
    working, truth = _scans(width=4.5, step=1.5)  # each scan overlaps the next two
    names = sorted(working)
    _, _, edges = _two_cliques(names)
    joins = check_joins(names, [*edges, ("s04", "s05")], truth, working, 0.1, JoinCheckConfig())
    assert len(joins) == 1
    j = joins[0]
    assert j.verdict == "supported" and not j.flagged
    assert j.edges == [("s04", "s05")]
    supporters = {(c.a, c.b) for c in j.support}
    assert supporters & {("s03", "s05"), ("s04", "s06"), ("s05", "s03"), ("s06", "s04")}
    assert all(c.conditioning >= JoinCheckConfig().min_conditioning for c in j.support)


@pytest.mark.parametrize("wrong", ["turned", "slid"])
def test_a_group_placed_by_a_consistent_wrong_cluster_is_flagged(wrong):
    working, truth = _scans(width=4.5, step=1.5)
    names = sorted(working)
    a, b, edges = _two_cliques(names)
    # three edges that agree with each other put group b 120 degrees round the vertical and 4 m off, or slide
    # it 1.2 m along the corridor: then floor and walls still coincide (overlap), only the boxes do not
    centre = np.mean([truth[n][:3, 3] for n in b], axis=0)
    if wrong == "turned":
        M = make_transform(so3_exp(np.radians([0.0, 0.0, 120.0])), np.array([4.0, 0.0, 0.0]))
    else:
        M = make_transform(np.eye(3), np.array([1.2, 0.0, 0.0]))
    move = make_transform(np.eye(3), centre) @ M @ make_transform(np.eye(3), -centre)
    poses = {n: (move @ truth[n] if n in b else truth[n]) for n in names}
    cluster = [("s04", "s05"), ("s03", "s06"), ("s02", "s07")]
    joins = check_joins(names, [*edges, *cluster], poses, working, 0.1, JoinCheckConfig())
    assert len(joins) == 1
    j = joins[0]
    assert j.verdict == "unverified" and j.flagged
    assert j.group == b and sorted(j.edges) == sorted(cluster)
    assert j.support == [] and j.pairs_checked > 0
    if wrong == "slid":  # pairs across do overlap, but only on planes that leave the slide free
        from engine.app.joins import check_pair

        c = check_pair(working["s03"], working["s05"], invert(poses["s03"]) @ poses["s05"], 0.1, False,
                       JoinCheckConfig(), 0.15)
        assert c.overlap >= JoinCheckConfig().min_overlap / 2 and c.conditioning < 1e-3
    assert "unverified" in j.describe() and "3 edges" in j.describe()
    s = join_summary(joins)
    assert s["checked"] and len(s["flagged"]) == 1 and s["flagged"][0]["verdict"] == "unverified"


def test_a_lone_bridge_with_nothing_else_across_is_unverified():
    working, truth = _scans(width=3.0, step=1.5)  # each scan overlaps the next one only
    names = sorted(working)
    _, b, edges = _two_cliques(names)
    joins = check_joins(names, [*edges, ("s04", "s05")], truth, working, 0.1, JoinCheckConfig())
    assert [j.verdict for j in joins] == ["unverified"]
    assert "a lone bridge" in joins[0].describe()


def test_one_well_connected_group_has_no_join():
    working, truth = _scans(width=4.5, step=1.5, n=6)
    names = sorted(working)
    edges = [(x, y) for k, x in enumerate(names) for y in names[k + 1:]]
    assert check_joins(names, edges, truth, working, 0.1, JoinCheckConfig()) == []
    assert join_summary([])["text"].startswith("the scans form one well-connected group")
    assert join_summary(None)["checked"] is False


@pytest.mark.parametrize("max_pairs", [1, 60])
def test_pairs_checked_are_bounded(max_pairs):
    working, truth = _scans(width=4.5, step=1.5)
    names = sorted(working)
    _, _, edges = _two_cliques(names)
    j = check_joins(names, [*edges, ("s04", "s05")], truth, working, 0.1, JoinCheckConfig(max_pairs=max_pairs))[0]
    assert 1 <= j.pairs_checked <= max_pairs


def test_stray_contradictions_do_not_outvote_agreeing_pairs():
    assert join_verdict(12, 1, 1) == "supported"  # one true pair over the free-space limit among twelve that agree
    assert join_verdict(2, 2, 1) == "contradicted"  # as many against as for: flagged
    assert join_verdict(0, 1, 1) == "contradicted"
    assert join_verdict(0, 0, 1) == "unverified"
    assert join_verdict(1, 0, 2) == "unverified"


def test_ground_at_grazing_incidence_is_not_free_space_of_its_neighbouring_bins():
    """Ground seen from a scanner 1.6 m above it, out to 60 m: its range changes by metres from one bin of the
    depth map to the next, so points of a second sampling of the same ground fall in front of their own bin's
    first surface; against the bins around them they do not. Ground lifted by a metre is in free space
    either way."""
    from types import SimpleNamespace

    from engine.matching.preprocess import DepthMap
    from engine.matching.resolution import voxel_downsample
    from engine.matching.verification import free_space_counts

    def ground(seed):
        g = np.random.default_rng(seed)
        r = np.exp(g.uniform(np.log(3.0), np.log(60.0), 400_000))
        a = g.uniform(0.0, 2.0 * np.pi, 400_000)
        return voxel_downsample(np.c_[r * np.cos(a), r * np.sin(a), np.full(len(r), -1.6)], 0.45)[0]

    observer = SimpleNamespace(depth_map=DepthMap.build(ground(1), np.radians(1.0), np.zeros(3)))
    other = ground(2)

    def violation(pts, neighbourhood):
        v, s = free_space_counts(observer, pts, 1.35, neighbourhood=neighbourhood)  # type: ignore[arg-type]
        return v / (v + s)

    assert violation(other, False) > 0.01
    assert violation(other, True) < 0.2 * violation(other, False)
    assert violation(other + [0.0, 0.0, 1.0], True) > 0.99 and violation(other + [0.0, 0.0, 1.0], False) > 0.99
