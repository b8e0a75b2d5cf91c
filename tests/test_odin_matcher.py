"""Tests of engine.matching.odin_matcher with the shipped weights: PairResult in the classical edge
form, determinism, configuration, the pairwise stage."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from engine.core.config import ClassicalMatcherConfig, PairwiseConfig, ResolutionConfig, VerificationConfig
from engine.core.geometry import pose_errors
from engine.matching import odin_matcher
from engine.matching.preprocess import prepare_scan
from engine.matching.resolution import choose_resolution
from engine.matching.result import PairResult
from engine.synthetic import make_dataset


@pytest.fixture(scope="module")
def scans():
    ds = make_dataset("room", n_scans=2, seed=4242, overlap="chain", points_per_scan=12000,
                      overlap_range=(0.5, 0.8))
    res = choose_resolution([s.points for s in ds.scans], ResolutionConfig())
    ws = [prepare_scan(s, res, ClassicalMatcherConfig()) for s in ds.scans]
    return ds, res, ws


def test_register_pair_returns_a_pair_result_in_edge_form(scans):
    ds, res, (a, b) = scans
    r = odin_matcher.register_pair(a, b, res, PairwiseConfig(), seed=0)
    assert isinstance(r, PairResult)
    assert r.method == odin_matcher.METHOD and r.source == a.name and r.target == b.name
    assert r.target_from_source.shape == (4, 4)
    np.testing.assert_allclose(r.target_from_source[3], [0, 0, 0, 1])
    assert isinstance(r.accepted, bool) and r.reason
    assert r.source_points.shape == r.target_points.shape and r.source_points.shape[1] == 3
    for k in ("overlap", "inlier_rmse", "free_space_violation", "feature_support", "score", "inlier_count",
              "correspondence_confidence_mean", "odin_overlap_estimate", "correspondences_total"):
        assert k in r.metrics, k
    if r.accepted:
        # accepted edges are explained by their correspondences
        d = np.linalg.norm(r.source_points @ r.target_from_source[:3, :3].T + r.target_from_source[:3, 3]
                           - r.target_points, axis=1)
        assert np.median(d) < 2.5 * res.fine_voxel
    edge = r.to_edge()
    assert edge.method == "odin"
    rot, _ = pose_errors(r.target_from_source, ds.gt_target_from_source(a.name, b.name))
    assert np.isfinite(rot)


def test_register_pair_is_deterministic_and_configurable(scans):
    _, res, (a, b) = scans
    cfg = SimpleNamespace(verification=VerificationConfig(),
                          odin=SimpleNamespace(overlap_iterations=0, denoise=False, icp=False, weights=None))
    r1 = odin_matcher.register_pair(a, b, res, cfg, seed=5)
    r2 = odin_matcher.register_pair(a, b, res, cfg, seed=5)
    np.testing.assert_array_equal(r1.target_from_source, r2.target_from_source)
    np.testing.assert_array_equal(r1.source_points, r2.source_points)
    assert r1.metrics["odin_iterations"] == 1 and r1.metrics["odin_denoise"] is False


def test_too_few_points_is_a_rejection(scans):
    _, res, (a, b) = scans
    import dataclasses

    tiny = dataclasses.replace(a, coarse=a.coarse[:5], fine=a.fine[:5], features=a.features[:5])
    r = odin_matcher.register_pair(tiny, b, res, PairwiseConfig(), seed=0)
    assert not r.accepted and "too few points" in r.reason


def test_pairwise_stage_runs_the_odin_matcher(scans):
    from engine.stages import pairwise

    _, res, (a, b) = scans
    inputs = pairwise.PairwiseInputs(scans={a.name: a, b.name: b}, pairs=[(a.name, b.name)], resolution=res,
                                     fingerprints={a.name: "fa", b.name: "fb"})
    out = pairwise.run(inputs, PairwiseConfig(matcher="odin", cache=False, workers=1))
    assert len(out.results) == 1 and out.results[0].method == "odin"
    assert out.summary["matcher"] == "odin"


def test_odin_score_floor_rejects_weak_edges():
    """ODIN edges need ``odin.min_score`` on top of the shared verification (its support counts are not on
    the classical scale, so a low-overlap wrong pose can pass the shared thresholds)."""
    from engine.matching.decision import Candidate, decide
    from engine.matching.verification import Verdict

    vd = Verdict(overlap_source=0.3, overlap_target=0.3, overlap=0.3, inlier_rmse=0.01, violation=0.01,
                 visible_support=500, score=0.15, accepted=True, reason="")
    c = Candidate(np.eye(4), vd, support=500, iteration=0)
    ver = VerificationConfig()
    assert decide(c, ver, use_visibility=True) == (True, "verified")
    ok, reason = decide(c, ver, use_visibility=True, min_score=0.2)
    assert not ok and reason == "score 0.150 < 0.2"
    assert PairwiseConfig().odin.min_score == 0.2
