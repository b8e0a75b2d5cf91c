"""The classical matcher's shortcuts: hypotheses without feature support skip the fine stage, and a pose
that coarse ICP reached twice is refined once. Neither may change which pairs are accepted."""

from __future__ import annotations

import numpy as np
import pytest

from engine.core.config import PipelineConfig
from engine.core.geometry import pose_errors
from engine.io import read_folder
from engine.matching import classical
from engine.matching.classical import _distinct_poses, register_pair
from engine.matching.preprocess import prepare_scan
from engine.matching.resolution import choose_resolution


@pytest.fixture(scope="module")
def prepared(fragment_room):
    d, ds = fragment_room
    scans = {s.name: s for s in read_folder(d).scans}
    cfg = PipelineConfig()
    res = choose_resolution([s.points for s in scans.values()], cfg.resolution)
    w = {n: prepare_scan(s, res, cfg.pairwise.classical) for n, s in scans.items()}
    return ds, w, res, cfg


def _count_fine(monkeypatch) -> list[np.ndarray]:
    starts: list[np.ndarray] = []
    real = classical.refine_fine

    def counting(source, target, T, *a, **k):
        starts.append(np.asarray(T).copy())
        return real(source, target, T, *a, **k)

    monkeypatch.setattr(classical, "refine_fine", counting)
    return starts


def test_an_overlapping_pair_is_refined_and_accepted_with_the_gates_on(prepared, monkeypatch) -> None:
    ds, w, res, cfg = prepared
    src = "scan_001.ply"
    tgt = ds.parents[src]
    starts = _count_fine(monkeypatch)
    timings: dict[str, float] = {}
    r = register_pair(w[src], w[tgt], res, cfg.pairwise.classical, cfg.pairwise.verification, timings=timings)
    assert r.accepted, r.reason
    rot, trans = pose_errors(r.target_from_source, ds.gt_target_from_source(src, tgt))
    assert rot < 1.0 and trans < 0.5 * res.voxel
    assert "fine_icp" in timings and 1 <= len(starts) <= 3
    # no two fine refinements started from the same pose
    for i in range(len(starts)):
        for j in range(i):
            e = pose_errors(starts[i], starts[j])
            assert e[0] > 0.1 or e[1] > 0.1 * res.fine_voxel


def test_hypotheses_without_feature_support_skip_the_fine_stage(prepared, monkeypatch) -> None:
    """Shuffled features match at random: no hypothesis keeps half the support the verdict needs, so the
    pair is rejected before the fine ICP, saying why; refining them anyway (fraction 0) rejects it too."""
    ds, w, res, cfg = prepared
    src = "scan_001.ply"
    tgt = ds.parents[src]
    import dataclasses

    perm = np.random.default_rng(0).permutation(len(w[src].features))
    scrambled = dataclasses.replace(w[src], features=w[src].features[perm], _trees={})
    starts = _count_fine(monkeypatch)
    timings: dict[str, float] = {}
    r = register_pair(scrambled, w[tgt], res, cfg.pairwise.classical, cfg.pairwise.verification, timings=timings)
    assert not r.accepted
    floor = cfg.pairwise.classical.fine_support_fraction * cfg.pairwise.verification.min_inliers
    if r.reason.startswith("coarse overlap"):
        pytest.skip("the coarse overlap gate stopped this pair first")
    assert "for every hypothesis" in r.reason and r.metrics["feature_support"] < floor
    assert "fine_icp" not in timings and not starts
    every = cfg.pairwise.classical.model_copy(update={"fine_support_fraction": 0.0})
    r0 = register_pair(scrambled, w[tgt], res, every, cfg.pairwise.verification)
    assert not r0.accepted and starts


def test_distinct_poses_drops_repeats_only() -> None:
    T = np.eye(4)
    near = np.eye(4)
    near[0, 3] = 0.05  # 0.05 of a fine voxel of 1
    far = np.eye(4)
    far[0, 3] = 0.5
    assert _distinct_poses([T, near, far, far.copy()], [3, 1, 7, 2], fine_voxel=1.0) == [3, 7]
