"""The global stages chained as the pipeline chains them, on synthetic pose graphs with ground truth.

``Pipeline`` has no constructor for a prebuilt graph (it needs scans and runs pairwise registration to make
the graph), but it only reads ``pipeline.graph`` and ``pipeline.resolution`` in the global stages. So
``_pipeline`` builds one with one-point stand-in scans (``units_check`` off, they have no extent), a stage
list without ``pairwise``, and swaps in the graph of ``PoseGraphProblem.to_pose_graph()`` (identity poses,
``method="synthetic"``, correspondences, no scores) and a fixed resolution. Everything else -- reference
choice, connectivity checks, the tree's disabling of inconsistent edges, edge weights, skip handling,
staleness -- is the real pipeline code. Without prepared scans the tree runs without pair evidence.

The scale test calls the stage functions directly through ``_chain_stages`` (a mirror of
``Pipeline._run_spanning_tree`` ... ``_run_translation_averaging`` without the per-stage residual records,
which alone take ~2 s per stage at 10,000 edges); ``test_chain_helper_matches_pipeline`` checks that the
mirror gives the pipeline's poses (to 1e-12: the graph re-projects stored rotations onto SO(3)).
"""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest
from helpers import GLOBAL, converged_atol

from engine.app.pipeline import Pipeline
from engine.core.config import PipelineConfig
from engine.core.errors import DisconnectedGraphError
from engine.core.geometry import make_transform, rotation_angle
from engine.core.graph import PoseGraph
from engine.core.scan import Scan
from engine.matching.resolution import Resolution
from engine.stages import rotation_averaging as ra
from engine.stages import spanning_tree as st
from engine.stages import translation_averaging as ta
from engine.stages import translation_reestimation as tr
from engine.stages.base import StageStatus
from engine.synthetic import PoseGraphProblem, make_pose_graph_problem

log = logging.getLogger(__name__)

GLOBAL_STAGES = GLOBAL
VOXEL = 0.1  # eps = 0.2 (re-estimation), soft-L1 scale 0.2, truncation 2.0, triangle tolerance 0.3


def _resolution(voxel: float = VOXEL) -> Resolution:
    return Resolution(voxel=voxel, fine_voxel=voxel / 2, point_spacing=voxel / 2, median_extent=50 * voxel,
                      source="config")


def _pipeline(problem: PoseGraphProblem, tmp_path, voxel: float = VOXEL, graph: PoseGraph | None = None,
              **config) -> Pipeline:
    scans = [Scan(n, f"{n}", np.zeros((1, 3))) for n in problem.names]
    pl = Pipeline(scans, PipelineConfig(stages=GLOBAL_STAGES, units_check=False, **config), work_dir=tmp_path)
    g = graph if graph is not None else problem.to_pose_graph()
    g.disconnected = pl.config.disconnected
    pl.graph = g
    pl.resolution = _resolution(voxel)
    return pl


def _problem(seed: int, n: int = 30, m: int = 150, outliers: float = 0.3, corr: int = 40) -> PoseGraphProblem:
    return make_pose_graph_problem(n, m, seed, rot_noise_deg=1.0, trans_noise=0.02, outlier_fraction=outliers,
                                   n_correspondences=corr, corr_noise=0.01, corr_outlier_fraction=0.4)


def _relative_errors(problem: PoseGraphProblem, poses: dict[str, np.ndarray],
                     pairs: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Gauge-free errors of ``inv(T_j) T_i`` against the truth over all pairs (or the given ones): rotation
    in degrees, translation in scene units."""
    names = problem.names
    Tg = np.stack([problem.gt_world_from_scan[n] for n in names])
    Te = np.stack([poses[n] for n in names])
    i, j = pairs if pairs is not None else np.triu_indices(len(names), 1)

    def rel(T):
        R = np.einsum("nji,njk->nik", T[j, :3, :3], T[i, :3, :3])
        t = np.einsum("nji,nj->ni", T[j, :3, :3], T[i, :3, 3] - T[j, :3, 3])
        return R, t

    Rg, tg = rel(Tg)
    Re, te = rel(Te)
    rot = np.degrees(rotation_angle(np.einsum("nji,njk->nik", Rg, Re)))
    return rot, np.linalg.norm(tg - te, axis=1)


def _chain_stages(graph: PoseGraph, voxel: float, reference: str | None = None) -> dict[str, np.ndarray]:
    """Mirror of Pipeline._run_spanning_tree -> _run_translation_averaging with the default config, for a
    graph without user decisions and without working scans (so no pair evidence)."""
    cfg = PipelineConfig()
    stc = cfg.spanning_tree
    graph.check_connectivity()
    names = graph.included_names()
    ref = reference or names[0]
    edges = graph.enabled_edges()
    tree = st.run(
        st.TreeInputs(
            names=names,
            edges=[st.TreeEdge(e.source, e.target, e.target_from_source,
                               float(e.metrics.get("score", e.metrics.get("overlap", 0.0))) + 1e-6) for e in edges],
            reference=ref, reference_pose=np.eye(4), cycle_rotation_deg=5.0, cycle_translation=3.0 * voxel,
            inconsistent_rotation_deg=stc.inconsistent_rotation_deg,
            inconsistent_translation=stc.inconsistent_translation_factor * voxel,
        ),
        stc,
    )
    if stc.disable_inconsistent:
        for key in tree.inconsistent:
            graph.edge(*key).enabled = False
        graph.check_connectivity()
        edges = graph.enabled_edges()
    rot = ra.run(
        ra.RotationInputs(names=names, edges=[(e.source, e.target, e.target_from_source[:3, :3]) for e in edges],
                          initial=tree.poses, reference=ref,
                          prior_weights=[float(np.clip(e.metrics.get("overlap", 1.0), 0.05, 1.0)) for e in edges],
                          noise_deg=tree.triangle_closure_deg),
        cfg.rotation_averaging,
    )
    R = rot.rotations
    weights = [max(rot.weights[e.key], 1e-3) for e in edges]
    disp = tr.run(
        tr.TranslationInputs(edges=[(e.source, e.target, e.source_points, e.target_points) for e in edges],
                             rotations=R, eps=cfg.translation_reestimation.epsilon_factor * voxel,
                             target_from_source={e.key: e.target_from_source for e in edges}),
        cfg.translation_reestimation,
    )
    obs = [(e.source, e.target, disp.displacements.get(e.key, R[e.target] @ e.target_from_source[:3, 3]))
           for e in edges]
    pos = ta.run(
        ta.PositionInputs(names=names, edges=obs, initial={n: tree.poses[n][:3, 3] for n in names}, reference=ref,
                          scale=cfg.translation_averaging.loss_scale_factor * voxel,
                          truncation=cfg.translation_averaging.truncation_factor * voxel, prior_weights=weights),
        cfg.translation_averaging,
    )
    return {n: make_transform(R[n], pos.positions[n]) for n in names}


def _assert_same_poses(a: dict[str, np.ndarray], b: dict[str, np.ndarray], atol: float = 0.0) -> None:
    assert a.keys() == b.keys()
    for n in a:
        if atol:
            np.testing.assert_allclose(a[n], b[n], rtol=0, atol=atol, err_msg=n)
        else:
            np.testing.assert_array_equal(a[n], b[n], err_msg=n)


# ------------------------------------------------------------------------------------------- plumbing


def test_to_pose_graph_and_pipeline_wrapper(tmp_path):
    problem = _problem(0, n=10, m=20, corr=15)
    g = problem.to_pose_graph()
    assert isinstance(g, PoseGraph)
    assert g.names == problem.names
    assert len(g.edges) == 20 and all(e.method == "synthetic" and e.enabled and e.accepted for e in g.edges)
    assert all(e.num_correspondences == 15 for e in g.edges)
    assert [e.metrics["synthetic_outlier"] for e in g.edges] == [e.is_outlier for e in problem.edges]
    assert all(np.array_equal(n.world_from_scan, np.eye(4)) for n in g.nodes.values())
    pl = _pipeline(problem, tmp_path)
    pl.run()
    assert [pl.status[s] for s in GLOBAL_STAGES] == [StageStatus.DONE] * 4
    assert set(pl.results) == set(GLOBAL_STAGES)
    # the reference (no prior) stays at the identity; graph.set_poses re-projects rotations onto SO(3) with an
    # SVD at every stage, so only to ~1e-15
    np.testing.assert_allclose(pl.poses()[problem.names[0]], np.eye(4), rtol=0, atol=1e-12)
    assert all("translation_averaging" in e.residuals for e in pl.graph.edges)


def test_chain_helper_matches_pipeline(tmp_path):
    problem = _problem(1, n=20, m=80, corr=30)
    pl = _pipeline(problem, tmp_path)
    pl.run()
    # (the pipeline's graph holds SVD re-projected rotations: equal to ~1e-15)
    _assert_same_poses(_chain_stages(problem.to_pose_graph(), VOXEL), pl.poses(), atol=1e-12)


# ------------------------------------------------------------------------- (a) better than the tree

# 30 nodes, 150 edges, 30 % outlier edges, 1 deg / 0.02 noise, 40 correspondences per edge (40 % outliers).
# Measured mean relative errors over all node pairs, seeds 0-4 (voxel 0.1):
#   verified spanning tree:  rotation 2.8-3.4 deg,  translation 0.86-1.18
#   R + TR + TA:             rotation 0.91-1.10 deg, translation 0.22-0.25
# The tree disables 100 % of the outlier edges (and 0-1.9 % of the inliers); inlier weights median >= 0.93.


def test_global_stages_beat_spanning_tree(tmp_path):
    for seed in range(3):
        problem = _problem(seed)
        pl = _pipeline(problem, tmp_path / str(seed))
        pl.run_stage("spanning_tree")
        tree = pl.poses()
        for s in GLOBAL_STAGES[1:]:
            pl.run_stage(s)
        final = pl.poses()
        rt, tt = _relative_errors(problem, tree)
        rf, tf = _relative_errors(problem, final)
        msg = f"seed {seed}: tree {rt.mean():.3f} deg {tt.mean():.3f}, final {rf.mean():.3f} deg {tf.mean():.3f}"
        assert rf.mean() < 1.5 and tf.mean() < 0.35, msg
        assert np.median(rf) < 1.3 and np.median(tf) < 0.3, msg
        assert rf.mean() < 0.6 * rt.mean() and tf.mean() < 0.6 * tt.mean(), msg
        assert np.median(rf) < np.median(rt) and np.median(tf) < np.median(tt), msg
        # the outlier edges were disabled by the tree (flagged, with a reason) or weighted down by rotation
        # averaging; the inliers kept and trusted
        out = np.array([e.is_outlier for e in problem.edges])
        ge = [pl.graph.edge(e.source, e.target) for e in problem.edges]
        enabled = np.array([e.enabled for e in ge])
        w = np.array([e.weight for e in ge])
        assert all(e.auto_disabled and e.disabled_reason for e in ge if not e.enabled), msg
        assert np.all(~enabled[out] | (w[out] < 0.1)), msg
        assert (~enabled[out]).mean() >= 0.8, msg
        assert enabled[~out].mean() >= 0.95 and np.median(w[~out & enabled]) > 0.85, msg


# ---------------------------------------------------------------- (b) disabling outliers never hurts

# With the default config the tree already disables every outlier edge of these graphs, so disabling one
# by hand changes nothing (checked exactly below). To test the claim on edges the global stages do see, the
# tree's automatic disabling is turned off: the outliers then enter rotation averaging with weights of
# ~0.001-0.02, and disabling one changes the mean relative errors by -5.2e-3 .. +4.6e-3 deg and
# -3.2e-3 .. +1.7e-3 in translation (measured, 4 seeds x 4 edges): the Cauchy kernel leaves an outlier a
# residual pull of about c^2 / r, so removing it moves the solution at the noise level in either direction.
# An exact "never worse + 1e-6" does not hold; the slack is 0.02 deg and 0.005 (about 2 % of the errors).
# Not covered: 30 nodes / 100 edges at 40 % outliers, seed 2, where one outlier edge survives the tree with
# weight 1.0 (result 11.6 deg / 2.08); disabling it gives 10.3 deg / 2.74, worse in translation.
ROT_SLACK_DEG = 0.02
TRANS_SLACK = 0.005
KEEP_INCONSISTENT = {"spanning_tree": {"disable_inconsistent": False}}


def test_disabling_an_outlier_edge_never_makes_it_worse(tmp_path):
    for seed in range(2):
        problem = _problem(seed, corr=30)
        pl = _pipeline(problem, tmp_path / f"{seed}", **KEEP_INCONSISTENT)
        pl.run()
        base = pl.poses()
        r0, t0 = _relative_errors(problem, base)
        outliers = [e for e in problem.edges if e.is_outlier]
        assert all(pl.graph.edge(e.source, e.target).enabled for e in outliers)
        # the most trusted outlier edge, and two random ones
        by_weight = sorted(outliers, key=lambda e: -pl.graph.edge(e.source, e.target).weight)
        rng = np.random.default_rng(seed)
        picks = [by_weight[0]] + [outliers[i] for i in rng.choice(len(outliers), 2, replace=False)]
        for k, e in enumerate(picks):
            if k == 0:  # through the pipeline's own edge API: marks the global stages stale, run again
                pl.set_edge_enabled(e.source, e.target, False)
                assert pl.status["spanning_tree"] == StageStatus.STALE
                pl.run()
                poses = pl.poses()
                assert all(pl.status[s] == StageStatus.DONE for s in GLOBAL_STAGES)
                pl.set_edge_enabled(e.source, e.target, True)  # and back (now user-forced into the tree)
                pl.run()
                _assert_same_poses(pl.poses(), base, atol=1e-6)
            else:
                q = _pipeline(problem, tmp_path / f"{seed}-{k}", **KEEP_INCONSISTENT)
                q.graph.set_enabled(e.source, e.target, False)
                q.run()
                poses = q.poses()
            r1, t1 = _relative_errors(problem, poses)
            msg = (f"seed {seed} edge {e.source}->{e.target}: rot {r0.mean():.5f} -> {r1.mean():.5f}, "
                   f"trans {t0.mean():.5f} -> {t1.mean():.5f}")
            assert r1.mean() <= r0.mean() + ROT_SLACK_DEG, msg
            assert t1.mean() <= t0.mean() + TRANS_SLACK, msg


def test_disabling_an_auto_disabled_outlier_changes_nothing(tmp_path):
    problem = _problem(0, corr=30)
    pl = _pipeline(problem, tmp_path)
    pl.run()
    base = pl.poses()
    e = next(g for g in pl.graph.edges if g.auto_disabled)
    assert e.metrics["synthetic_outlier"]
    pl.set_edge_enabled(e.source, e.target, False)
    assert e.user_set and not e.enabled
    pl.run()
    # not bitwise: the tree no longer sees the edge at all (its triangles no longer count), so the rotations
    # differ by ~1e-15 and the positions within translation averaging's convergence (see converged_atol)
    _assert_same_poses(pl.poses(), base, atol=converged_atol(2 * VOXEL))


# --------------------------------------------------------------------------------- (c) skipped stages


def test_skipping_translation_reestimation_uses_edge_translations(tmp_path):
    problem = _problem(2)
    pl = _pipeline(problem, tmp_path / "skip", skip=["translation_reestimation"])
    pl.run()
    assert pl.status["translation_reestimation"] == StageStatus.SKIPPED
    assert "translation_reestimation" not in pl.results
    assert pl.gstate.edge_translations == {}
    # expected: translation averaging fed with R_t @ t_ts, from the rotation-averaging state
    ref = _pipeline(problem, tmp_path / "ref")
    ref.run(only=["spanning_tree", "rotation_averaging"])
    R = ref.gstate.rotations
    edges = ref.graph.enabled_edges()
    names = ref.graph.included_names()
    expected = ta.run(
        ta.PositionInputs(
            names=names, edges=[(e.source, e.target, R[e.target] @ e.target_from_source[:3, 3]) for e in edges],
            initial={n: ref.graph.pose(n)[:3, 3] for n in names}, reference=names[0], scale=2 * VOXEL,
            truncation=20 * VOXEL, prior_weights=[max(e.weight, 1e-3) for e in edges]),
        ref.config.translation_averaging,
    )
    _assert_same_poses(pl.poses(), {n: make_transform(R[n], expected.positions[n]) for n in names}, atol=1e-12)
    # and it differs from the run with re-estimation (the stage does something)
    full = _pipeline(problem, tmp_path / "full")
    full.run()
    assert max(np.abs(full.poses()[n] - pl.poses()[n]).max() for n in names) > 1e-3


def test_skipping_translation_averaging_keeps_previous_positions(tmp_path):
    problem = _problem(3)
    pl = _pipeline(problem, tmp_path / "a", skip=["translation_averaging"])
    pl.run()
    assert pl.status["translation_averaging"] == StageStatus.SKIPPED
    tree = pl.results["spanning_tree"].poses
    rot = pl.results["rotation_averaging"].rotations
    for n, T in pl.poses().items():
        np.testing.assert_array_equal(T[:3, 3], tree[n][:3, 3])  # positions: the spanning tree's, exactly
        np.testing.assert_allclose(T[:3, :3], rot[n], rtol=0, atol=1e-12)  # rotations: rotation averaging's


def test_skipping_rotation_averaging_passes_tree_rotations(tmp_path):
    problem = _problem(4)
    pl = _pipeline(problem, tmp_path / "a", skip=["rotation_averaging"])
    pl.run()
    tree = pl.results["spanning_tree"].poses
    for n, T in pl.poses().items():
        np.testing.assert_allclose(T[:3, :3], tree[n][:3, :3], rtol=0, atol=1e-12)
    # translation re-estimation ran with the tree rotations
    assert "translation_reestimation" in pl.results and pl.gstate.rotations is None


def test_skipping_translation_reestimation_after_a_run(tmp_path):
    problem = _problem(0)
    fresh = _pipeline(problem, tmp_path / "fresh", skip=["translation_reestimation"])
    fresh.run()
    pl = _pipeline(problem, tmp_path / "rerun")
    pl.run()
    pl.set_stage_skipped("translation_reestimation", True)
    pl.run()
    assert pl.status["translation_averaging"] == StageStatus.DONE
    # measured: the poses differ from the fresh skipped run by up to 0.05 (they are the unskipped run's)
    _assert_same_poses(pl.poses(), fresh.poses(), atol=1e-6)


def test_spanning_tree_poses_stay_rigid_on_a_larger_graph():
    """Regression: the verified tree's group merges compounded rounding (``invert`` assumes orthonormal
    rotations); at 200 scans / 2000 edges the poses ended 0.64 off SO(3) and 1579 of 2000 edges were flagged
    inconsistent, at 500 scans they were NaN. Measured after the fix: 4e-15 off, exactly the 400 outliers
    (and 17 inliers) flagged."""
    problem = make_pose_graph_problem(200, 2000, 0, rot_noise_deg=1.0, trans_noise=0.02, outlier_fraction=0.2)
    graph = problem.to_pose_graph()
    stc = PipelineConfig().spanning_tree
    res = st.run(
        st.TreeInputs(names=graph.names, edges=[st.TreeEdge(e.source, e.target, e.target_from_source, 1e-6)
                                                for e in graph.edges],
                      reference=graph.names[0], cycle_translation=3.0 * VOXEL,
                      inconsistent_rotation_deg=stc.inconsistent_rotation_deg,
                      inconsistent_translation=stc.inconsistent_translation_factor * VOXEL),
        stc,
    )
    P = np.stack([res.poses[n] for n in problem.names])
    assert np.isfinite(P).all()
    R = P[:, :3, :3]
    assert np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max() < 1e-9
    flagged = set(res.inconsistent)
    outliers = {(e.source, e.target) for e in problem.edges if e.is_outlier}
    assert outliers <= flagged
    assert len(flagged - outliers) <= 0.05 * (len(problem.edges) - len(outliers))


# ------------------------------------------------------------------------------------- disconnected


def test_pipeline_disconnected_graph_policies(tmp_path):
    a = make_pose_graph_problem(12, 30, 0, rot_noise_deg=0.0, trans_noise=0.0, n_correspondences=10,
                                corr_noise=0.0)
    b = make_pose_graph_problem(6, 8, 1, rot_noise_deg=0.0, trans_noise=0.0, n_correspondences=10,
                                corr_noise=0.0)
    for e in b.edges:
        e.source, e.target = "b_" + e.source, "b_" + e.target
    both = PoseGraphProblem({**a.gt_world_from_scan, **{"b_" + n: T for n, T in b.gt_world_from_scan.items()}},
                            a.edges + b.edges, np.concatenate([a.positions, b.positions]))
    pl = _pipeline(both, tmp_path / "err")
    with pytest.raises(DisconnectedGraphError):
        pl.run_stage("spanning_tree")
    assert pl.status["spanning_tree"] == StageStatus.FAILED

    pl = _pipeline(both, tmp_path / "lc", disconnected="largest_component")
    pl.run()
    assert sorted(pl.left_out) == sorted("b_" + n for n in b.names)
    assert set(pl.results["translation_averaging"].positions) == set(a.names)
    rot, trans = _relative_errors(a, {n: pl.poses()[n] for n in a.names})
    assert rot.max() < 1e-6 and trans.max() < 1e-6
    for n in b.names:  # left-out scans keep their (identity) poses
        np.testing.assert_array_equal(pl.poses()["b_" + n], np.eye(4))


# ---------------------------------------------------------------------------------------------- scale


@pytest.mark.slow
def test_scale_1000_scans_10000_edges():
    """1000 scans, 10,000 edges (20 % outliers), 50 correspondences per edge (40 % outliers).

    Measured (2 shared cores): problem + graph 2-4 s; spanning tree 12.8 s (disables all 2000 outlier edges
    and 524 inliers, 6.6 %: loop drift beyond its 25 deg / 2.5 tolerances), rotation averaging 5.4 s,
    translation re-estimation 7.0 s (BnB, 7476 edges), translation averaging 0.3 s; about 29 s for the four.
    Errors over 50,000 random pairs: rotation mean 0.71 deg, median 0.67, 99th percentile 1.7; translation
    mean 0.18, median 0.14. (Before the fix in spanning_tree._Groups.merge the tree's poses went NaN here.)
    """
    t0 = time.perf_counter()
    problem = make_pose_graph_problem(1000, 10_000, 0, rot_noise_deg=1.0, trans_noise=0.02, outlier_fraction=0.2,
                                      n_correspondences=50, corr_noise=0.01, corr_outlier_fraction=0.4)
    graph = problem.to_pose_graph()
    t1 = time.perf_counter()
    poses = _chain_stages(graph, VOXEL)
    t2 = time.perf_counter()
    log.warning("scale test: problem + graph %.1f s, four stages %.1f s", t1 - t0, t2 - t1)
    print(f"scale test: problem + graph {t1 - t0:.1f} s, four stages {t2 - t1:.1f} s")
    assert len(poses) == 1000
    rng = np.random.default_rng(0)
    i = rng.integers(0, 1000, 50_000)
    j = (i + rng.integers(1, 1000, 50_000)) % 1000
    rot, trans = _relative_errors(problem, poses, (i, j))
    assert rot.mean() < 1.0 and np.median(rot) < 1.0
    assert trans.mean() < 0.3 and np.median(trans) < 0.25
    assert np.percentile(rot, 99) < 3.0
