"""Groups of scans that only the free-space check keeps apart are joined by their strongest waived pair,
and the join is then a weak join like any other (checked, flagged)."""

from __future__ import annotations

import numpy as np

from engine.core.config import PairwiseConfig
from engine.matching.resolution import Resolution
from engine.matching.result import PairResult
from engine.stages.pairwise import reconnect_without_free_space

RES = Resolution(voxel=0.05, fine_voxel=0.025, point_spacing=0.01, median_extent=2.0, source="auto")


def _pair(s: str, t: str, accepted: bool, waivable: bool = False, overlap: float = 0.5) -> PairResult:
    T = np.eye(4)
    T[0, 3] = len(s + t)  # a pose of its own, to tell the results apart
    metrics = {"overlap": overlap, "free_space_violation": 0.2 if waivable else 0.01}
    if not accepted:
        metrics.update(accepted_without_free_space=waivable,
                       reason_without_free_space="accepted" if waivable else "overlap too low")
    return PairResult(s, t, "classical", T, accepted, "accepted" if accepted else
                      ("free-space violation 0.200 > 0.15" if waivable else "overlap too low"), metrics=metrics)


def test_two_groups_are_joined_by_their_strongest_waived_pair_only() -> None:
    results = [
        _pair("a", "b", True), _pair("c", "d", True),
        _pair("b", "c", False, waivable=True, overlap=0.6),  # the strongest pair across: joins
        _pair("a", "d", False, waivable=True, overlap=0.3),  # also across, but the groups are joined by then
        _pair("a", "c", False),  # refused for another reason: never waived
        _pair("e", "a", False, waivable=False),  # e stays alone: nothing waivable joins it
    ]
    out = reconnect_without_free_space(results, {}, RES, PairwiseConfig(), seed=0)
    accepted = {(r.source, r.target) for r in out if r.accepted}
    assert accepted == {("a", "b"), ("c", "d"), ("b", "c")}
    bc = out[2]
    assert bc.metrics["free_space_waived"] is True and bc.metrics["free_space_check"] is True
    assert "free-space check refused it (violation 0.200)" in bc.reason
    np.testing.assert_array_equal(bc.target_from_source, results[2].target_from_source)
    assert not any(r.metrics.get("free_space_waived") for k, r in enumerate(out) if k != 2)
    assert out[0] is results[0] and out[4] is results[4]  # the others untouched


def test_a_connected_graph_is_left_as_it_is() -> None:
    results = [_pair("a", "b", True), _pair("b", "c", True), _pair("a", "c", False, waivable=True)]
    out = reconnect_without_free_space(results, {}, RES, PairwiseConfig(), seed=0)
    assert [r.accepted for r in out] == [True, True, False]
