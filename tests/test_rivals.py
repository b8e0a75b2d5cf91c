"""Rival placements (engine.app.rivals) on synthetic pose graphs with ground truth: a group placed by a mutually
consistent wrong cluster while the right edges were overruled is flagged as contested, with the group, the cut
that holds it and the rival edges named; overruled edges that disagree with each other, a lone overruled edge
and edges that agree with the result are no rival."""

from __future__ import annotations

import numpy as np
import pytest

from engine.app import rivals as rivals_mod
from engine.app.joins import JOIN_ORDER, Join, PairCheck, join_summary
from engine.app.rivals import Overruled, find_rivals
from engine.core.config import JoinCheckConfig
from engine.core.geometry import invert, make_transform, so3_exp

VOXEL = 0.05
NAMES = [f"s{i:02d}" for i in range(12)]
GROUP = NAMES[8:]  # the four scans the wrong cluster places


def _truth(seed: int = 0) -> dict[str, np.ndarray]:
    """Twelve setups around a 6 m room, each turned about the vertical."""
    rng = np.random.default_rng(seed)
    poses = {}
    for i, n in enumerate(NAMES):
        a = 2 * np.pi * i / len(NAMES)
        poses[n] = make_transform(so3_exp(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])),
                                  np.array([3 * np.cos(a), 3 * np.sin(a), 1.5]))
    return poses


def _rel(poses, s, t):
    """target_from_source under ``poses``."""
    return invert(poses[t]) @ poses[s]


def _turned_room(seed: int = 0):
    """The room with the group turned 90 degrees about the room's vertical axis: the symmetric room's twin.
    Returns (true poses, result poses, used edges, centroids under the result)."""
    truth = _truth(seed)
    twin = make_transform(so3_exp(np.array([0.0, 0.0, np.pi / 2])), np.zeros(3))
    result = {n: (twin @ T if n in GROUP else T.copy()) for n, T in truth.items()}
    ring = [(NAMES[i], NAMES[(i + 1) % 12]) for i in range(12)]
    chords = [(NAMES[i], NAMES[(i + 2) % 12]) for i in range(12)]
    rest = NAMES[:8]
    dense = [(rest[i], rest[j]) for i in range(8) for j in range(i + 3, 8)]  # the rest is well tied together
    inside = set(GROUP)
    # the group hangs on the rest by the two ring edges only (the chords across its ends are not matched)
    chords = [(a, b) for a, b in chords if (a in inside) == (b in inside)]
    used = sorted(set(ring + chords + dense))
    # the cut between the group and the rest: edges consistent with the turned (wrong) placement
    centroids = {n: result[n][:3, 3] + np.array([0.0, 0.0, -0.5]) for n in NAMES}
    return truth, result, used, centroids


def _cut_of(used):
    inside = set(GROUP)
    return sorted((s, t) for s, t in used if (s in inside) != (t in inside))


def test_a_group_placed_by_a_wrong_cluster_against_overruled_right_edges_is_contested():
    truth, result, used, cents = _turned_room()
    # four right edges between the group and the rest that the global stages overruled
    right = [("s09", "s02"), ("s10", "s04"), ("s11", "s05"), ("s08", "s03")]
    overruled = [Overruled(s, t, _rel(truth, s, t)) for s, t in right]
    found = find_rivals(NAMES, used, overruled, result, cents, VOXEL, JoinCheckConfig())
    assert len(found) == 1
    j = found[0]
    assert j.verdict == "contested" and j.flagged
    assert j.group == sorted(GROUP) and j.other == sorted(set(NAMES) - set(GROUP))
    assert j.edges == _cut_of(used)  # what holds the group where it is now
    assert j.rival_edges == sorted(right)
    assert j.rival_rotation_deg == pytest.approx(90.0, abs=1e-6)
    # the rival moves the group's centroid (about 3 m from the room's axis) by about 3 m * sqrt(2)
    assert 3.0 < j.rival_shift < 5.5
    text = j.describe()
    assert "contested" in text and "4 verified edges" in text and "90.0 deg" in text and "s09 -> s02" in text
    d = j.to_dict()
    assert d["flagged"] is True and d["rival_edges"][0] == list(sorted(right)[0])
    s = join_summary([j])
    assert s["flagged"][0]["verdict"] == "contested"


def test_the_group_is_named_whichever_side_the_edges_move():
    truth, result, used, cents = _turned_room()
    # the same right edges read the other way: each moves a scan of the rest relative to the group
    right = [("s02", "s09"), ("s04", "s10"), ("s05", "s11"), ("s03", "s08")]
    found = find_rivals(NAMES, used, [Overruled(s, t, _rel(truth, s, t)) for s, t in right], result, cents, VOXEL,
                        JoinCheckConfig())
    assert [j.group for j in found] == [sorted(GROUP)]
    assert found[0].rival_rotation_deg == pytest.approx(90.0, abs=1e-6)


def test_a_rival_with_fewer_edges_than_hold_the_group_is_outvoted():
    truth, result, used, cents = _turned_room()
    assert len(_cut_of(used)) == 2
    lone_pair = [Overruled(s, t, _rel(truth, s, t)) for s, t in [("s09", "s02"), ("s10", "s04")]]
    assert len(find_rivals(NAMES, used, lone_pair, result, cents, VOXEL, JoinCheckConfig())) == 1  # 2 against 2
    # a third used edge between the group and the rest: now more edges agree on the result than on the rival
    held = sorted(set(used) | {("s08", "s06")})
    assert find_rivals(NAMES, held, lone_pair, result, cents, VOXEL, JoinCheckConfig()) == []


def test_overruled_edges_that_disagree_with_each_other_are_no_rival():
    truth, result, used, cents = _turned_room()
    rng = np.random.default_rng(3)
    overruled = []
    for s, t in [("s09", "s02"), ("s10", "s04"), ("s11", "s05"), ("s08", "s03"), ("s01", "s06")]:
        # each wrong its own way: random turns of 20-160 degrees and shifts of a metre or two
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        noise = make_transform(so3_exp(axis * np.radians(rng.uniform(20, 160))), rng.uniform(-2, 2, 3))
        overruled.append(Overruled(s, t, noise @ _rel(result, s, t)))
    assert find_rivals(NAMES, used, overruled, result, cents, VOXEL, JoinCheckConfig()) == []


def test_a_lone_overruled_edge_and_edges_that_agree_with_the_result_are_no_rival():
    truth, result, used, cents = _turned_room()
    lone = [Overruled("s09", "s02", _rel(truth, "s09", "s02"))]
    assert find_rivals(NAMES, used, lone, result, cents, VOXEL, JoinCheckConfig()) == []
    # disabled earlier but consistent with the final poses (to within a voxel): no other place for anything
    small = make_transform(so3_exp(np.array([0.0, 0.0, np.radians(0.5)])), np.array([0.01, 0.0, 0.0]))
    agreeing = [Overruled(s, t, small @ _rel(result, s, t)) for s, t in [("s09", "s02"), ("s10", "s04"),
                                                                         ("s11", "s05")]]
    assert find_rivals(NAMES, used, agreeing, result, cents, VOXEL, JoinCheckConfig()) == []
    # the check can be switched off, and raising the bar to five edges leaves four short of it
    right = [Overruled(s, t, _rel(truth, s, t)) for s, t in [("s09", "s02"), ("s10", "s04"), ("s11", "s05"),
                                                            ("s08", "s03")]]
    assert find_rivals(NAMES, used, right, result, cents, VOXEL, JoinCheckConfig(min_rival_edges=None)) == []
    assert find_rivals(NAMES, used, right, result, cents, VOXEL, JoinCheckConfig(min_rival_edges=5)) == []


def test_two_rivals_for_the_same_group_are_one_flag_and_rows_in_chunks_agree(monkeypatch):
    truth, result, used, cents = _turned_room()
    right = [Overruled(s, t, _rel(truth, s, t)) for s, t in [("s09", "s02"), ("s10", "s04"), ("s11", "s05"),
                                                            ("s08", "s03")]]
    # a second, weaker cluster: three edges that agree on turning the group by another 90 degrees instead
    flip = make_transform(so3_exp(np.array([0.0, 0.0, np.pi / 2])), np.zeros(3))
    flipped = {n: (flip @ T if n in GROUP else T) for n, T in result.items()}
    other = [Overruled(s, t, _rel(flipped, s, t)) for s, t in [("s08", "s04"), ("s09", "s05"), ("s11", "s06")]]
    found = find_rivals(NAMES, used, right + other, result, cents, VOXEL, JoinCheckConfig())
    assert len(found) == 1 and found[0].rival_edges == sorted(e.key for e in right)
    assert found[0].other_rivals == 1 and "1 weaker rival placement" in found[0].describe()
    monkeypatch.setattr(rivals_mod, "_CHUNK", 2)
    again = find_rivals(NAMES, used, right + other, result, cents, VOXEL, JoinCheckConfig())
    assert [(j.group, j.rival_edges, j.other_rivals) for j in again] == [(j.group, j.rival_edges, j.other_rivals)
                                                                         for j in found]


def test_contested_joins_are_listed_after_contradicted_and_before_unverified():
    bad = PairCheck("a", "c", 0.4, 0.1, 0.6, "contradiction")
    joins = [Join(["a"], ["b"], [("a", "b")], v, contradictions=[bad] if v == "contradicted" else [])
             for v in ("unverified", "contested", "contradicted", "supported")]
    assert [j["verdict"] for j in join_summary(joins)["flagged"]] == ["contradicted", "contested", "unverified"]
    assert JOIN_ORDER["contested"] < JOIN_ORDER["unverified"]
    held_by_nothing = Join(["a", "b"], ["c"], [], "contested", rival_edges=[("a", "c"), ("b", "c")])
    assert "held to the other 1 by no used edge" in held_by_nothing.describe()
