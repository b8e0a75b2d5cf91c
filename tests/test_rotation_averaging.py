"""Correctness of the rotation averaging stage (engine.stages.rotation_averaging) against synthetic ground truth.

The stage is initialised the way the pipeline does it: from the spanning-tree stage's poses, with the
reference scan at the identity (no prior). Its output is in the reference's gauge, so errors are measured
after aligning the gauge: either at the reference (``R_gt[ref] R_est[ref]^T``, exact for noise-free data)
or, for noisy graphs with outliers, by a trimmed chordal alignment over the nodes (a plain chordal mean is
dragged by the few nodes that no estimator can recover, see ``_well_determined``).

Measured values (numbers quoted in the comments) were taken on the seeds used here and on 20-30 seeds
more, with the default config (Cauchy kernel, adaptive scale).
"""

from __future__ import annotations

import numpy as np
import pytest

from engine.core.config import RotationAveragingConfig, SpanningTreeConfig
from engine.core.errors import DisconnectedGraphError
from engine.core.geometry import make_transform, project_to_so3, random_rotation, rotation_angle, so3_exp
from engine.core.graph import Edge, PoseGraph
from engine.stages import rotation_averaging as ra
from engine.stages import spanning_tree as st
from engine.synthetic import PoseGraphProblem, make_pose_graph_problem

# ------------------------------------------------------------------------------------------------ helpers


VOXEL = 0.1  # the pipeline's tolerances are multiples of the voxel


def _tree(problem: PoseGraphProblem, reference: str) -> st.TreeResult:
    """The spanning-tree stage as the pipeline runs it (no scores: equal base weights; reference at the
    identity; tolerances from the default config for a voxel of 0.1)."""
    cfg = SpanningTreeConfig()
    edges = [st.TreeEdge(e.source, e.target, e.target_from_source, 1e-6) for e in problem.edges]
    inputs = st.TreeInputs(
        names=problem.names, edges=edges, reference=reference, cycle_rotation_deg=5.0,
        cycle_translation=3.0 * VOXEL, inconsistent_rotation_deg=cfg.inconsistent_rotation_deg,
        inconsistent_translation=cfg.inconsistent_translation_factor * VOXEL,
    )
    return st.run(inputs, cfg)


def _tree_init(problem: PoseGraphProblem, reference: str) -> dict[str, np.ndarray]:
    return _tree(problem, reference).poses


def _inputs(problem: PoseGraphProblem, initial: dict[str, np.ndarray], reference: str,
            noise_deg: float | None = None) -> ra.RotationInputs:
    """All edges of the problem (the pipeline would first disable the ones the tree flags as inconsistent;
    keeping them here tests the robustness of the averaging itself)."""
    return ra.RotationInputs(
        names=problem.names,
        edges=[(e.source, e.target, e.target_from_source[:3, :3]) for e in problem.edges],
        initial=initial,
        reference=reference,
        noise_deg=noise_deg,
    )


def _run(problem: PoseGraphProblem, reference: str | None = None, config: RotationAveragingConfig | None = None,
         initial: dict[str, np.ndarray] | None = None) -> tuple[ra.RotationResult, dict[str, np.ndarray]]:
    """Rotation averaging from the spanning-tree poses, with the tree's triangle closure noise as the
    pipeline passes it (or from ``initial``, without a noise level)."""
    reference = reference or problem.names[0]
    noise = None
    if initial is None:
        tree = _tree(problem, reference)
        initial, noise = tree.poses, tree.triangle_closure_deg
    res = ra.run(_inputs(problem, initial, reference, noise), config or RotationAveragingConfig())
    return res, initial


def _gt_rot(problem: PoseGraphProblem) -> np.ndarray:
    return np.stack([problem.gt_world_from_scan[n][:3, :3] for n in problem.names])


def _est_rot(problem: PoseGraphProblem, rotations: dict[str, np.ndarray]) -> np.ndarray:
    return np.stack([rotations[n] for n in problem.names])


def _errors_ref_gauge(problem: PoseGraphProblem, rotations: dict[str, np.ndarray], reference: str) -> np.ndarray:
    """Per-node rotation error (radians) after aligning the gauge at the reference node."""
    Rg, Re = _gt_rot(problem), _est_rot(problem, rotations)
    i = problem.names.index(reference)
    G = Rg[i] @ Re[i].T  # world_gt_from_world_est
    return rotation_angle(np.einsum("nji,jk,nkl->nil", Rg, G, Re))


def _errors_robust_gauge(problem: PoseGraphProblem, rotations: dict[str, np.ndarray]) -> np.ndarray:
    """Per-node rotation error (degrees) after a trimmed chordal gauge alignment (3 rounds, keep < 3 median)."""
    Rg, Re = _gt_rot(problem), _est_rot(problem, rotations)
    keep = np.ones(len(Rg), bool)
    for _ in range(3):
        G = project_to_so3(np.einsum("nij,nkj->ik", Rg[keep], Re[keep]))
        err = np.degrees(rotation_angle(np.einsum("nji,jk,nkl->nil", Rg, G, Re)))
        keep = err <= max(3.0 * float(np.median(err)), 1e-12)
    return err


def _relative_errors(problem: PoseGraphProblem, rotations: dict[str, np.ndarray]) -> np.ndarray:
    """Gauge-free: error (radians) of ``R_j^T R_i`` against the truth, over every edge of the problem."""
    Rg, Re = _gt_rot(problem), _est_rot(problem, rotations)
    idx = {n: k for k, n in enumerate(problem.names)}
    i = np.array([idx[e.source] for e in problem.edges])
    j = np.array([idx[e.target] for e in problem.edges])
    Qg = np.einsum("nji,njk->nik", Rg[j], Rg[i])
    Qe = np.einsum("nji,njk->nik", Re[j], Re[i])
    return rotation_angle(np.einsum("nji,njk->nik", Qg, Qe))


def _well_determined(problem: PoseGraphProblem) -> np.ndarray:
    """Nodes with at least 2 inlier edges and at least twice as many inlier as outlier edges.

    The generator draws outlier edges independently, so a few nodes end up with e.g. 1 inlier and 2 outlier
    edges: no estimator can tell which is right, and those nodes are excluded from the per-node checks.
    """
    count = {n: [0, 0] for n in problem.names}
    for e in problem.edges:
        for n in (e.source, e.target):
            count[n][int(e.is_outlier)] += 1
    return np.array([count[n][0] >= 2 and count[n][0] >= 2 * count[n][1] for n in problem.names])


def _auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """Probability that a random inlier edge has a higher weight than a random outlier edge (ties count 1/2)."""
    p, q = np.asarray(positive)[:, None], np.asarray(negative)[None, :]
    return float((p > q).mean() + 0.5 * (p == q).mean())


def _chain_with_loops(n: int, rng: np.random.Generator) -> PoseGraphProblem:
    """A chain 0-1-...-(n-1), closed into a ring, with loop closures (i, i+7) every 5 nodes; exact edges."""
    from engine.synthetic import SyntheticEdge

    pos = np.cumsum(rng.normal(size=(n, 3)), axis=0)
    gt = {f"c{i:03d}": make_transform(random_rotation(rng), pos[i]) for i in range(n)}
    names = list(gt)
    pairs = [(i, i + 1) for i in range(n - 1)] + [(n - 1, 0)] + [(i, i + 7) for i in range(0, n - 7, 5)]
    edges = []
    for a, b in pairs:
        s, t = (names[a], names[b]) if rng.random() < 0.5 else (names[b], names[a])
        T = np.linalg.inv(gt[t]) @ gt[s]
        edges.append(SyntheticEdge(s, t, T, False, T.copy()))
    return PoseGraphProblem(gt, edges, pos)


# --------------------------------------------------------------------------------------------- noise-free

TOL_EXACT = 1e-6  # radians; measured: <= 2e-16 (noise-free, tree or perturbed init)


@pytest.mark.parametrize(
    "make",
    [
        lambda seed: make_pose_graph_problem(30, 100, seed, rot_noise_deg=0.0, trans_noise=0.0),
        lambda seed: make_pose_graph_problem(30, 29, seed, rot_noise_deg=0.0, trans_noise=0.0),
        lambda seed: _chain_with_loops(40, np.random.default_rng(seed)),
    ],
    ids=["30nodes-100edges", "tree-only-29edges", "chain-with-loops-40nodes"],
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noise_free_recovers_rotations_from_tree_init(make, seed):
    problem = make(seed)
    ref = problem.names[0]
    res, initial = _run(problem)
    err_ref = _errors_ref_gauge(problem, res.rotations, ref)
    err_rel = _relative_errors(problem, res.rotations)
    assert err_ref.max() < TOL_EXACT, err_ref.max()
    assert err_rel.max() < TOL_EXACT, err_rel.max()
    # every edge is consistent: residual ~0 and full weight
    assert max(res.residual_deg.values()) < np.degrees(TOL_EXACT)
    assert min(res.weights.values()) > 0.999
    np.testing.assert_array_equal(res.rotations[ref], initial[ref][:3, :3])


@pytest.mark.parametrize("perturb_deg", [30.0, 90.0])
@pytest.mark.parametrize("seed", [0, 3])
def test_noise_free_converges_from_perturbed_init(seed, perturb_deg):
    """Start every non-reference node ``perturb_deg`` away from the truth: the solver itself must converge.

    Measured: max error <= 2e-16 rad after 4-6 L1 iterations, for 10-90 degree perturbations (5 seeds).
    """
    problem = make_pose_graph_problem(30, 100, seed, rot_noise_deg=0.0, trans_noise=0.0)
    ref = problem.names[0]
    rng = np.random.default_rng(100 + seed)
    initial = {}
    for n in problem.names:
        R = problem.gt_world_from_scan[n][:3, :3]
        if n != ref:
            w = rng.normal(size=3)
            R = so3_exp(w * np.radians(perturb_deg) / np.linalg.norm(w)) @ R
        initial[n] = make_transform(R, np.zeros(3))
    before = _errors_ref_gauge(problem, {n: T[:3, :3] for n, T in initial.items()}, ref)
    assert np.degrees(np.median(before)) > 0.9 * perturb_deg  # the start really is far off
    res, _ = _run(problem, initial=initial)
    err = _errors_ref_gauge(problem, res.rotations, ref)
    assert err.max() < TOL_EXACT, err.max()


# ---------------------------------------------------------------------------------- noisy, with outliers

# 30 nodes, 150 edges (mean degree 10), 1 degree noise per axis (about 1.6 degrees per edge), outlier edges
# with uniformly random rotations at least 30 degrees off. Measured over 20 seeds per fraction (0.2 / 0.3 /
# 0.4), default config, verified spanning-tree init (its median node error <= 2.5 / 3.0 / 3.4 deg):
#   median node error (trimmed gauge)       max 0.65 / 0.73 / 0.84 deg
#   mean error over well-determined nodes   max 0.73 / 0.75 / 0.97 deg
#   max error over well-determined nodes    max 2.4  / 2.4  / 2.5  deg
#   nodes off by more than 5 degrees        at most 1 of 30 (an outlier-dominated node)
#   median inlier weight                    min 0.921 / 0.924 / 0.923
#   median outlier weight                   max 0.0018 / 0.0017 / 0.0018
#   AUC of the weights (inlier vs outlier)  min 0.965 / 0.975 / 0.973 (1.0 on most seeds)
#   outlier edges with weight > 0.5         at most 3.3 %
# The kernel scale comes out the same with or without the triangle noise (both clip at 5 deg here).
# Sparser graphs (30 nodes / 100 edges, mean degree 6.7) at 30-40 % outliers leave several well-determined
# nodes wrong on some seeds (mean over them up to 8.7 / 26 deg), which these tests do not cover.
NOISY_SEEDS = [0, 1, 2, 3, 4]


@pytest.mark.parametrize("outlier_fraction", [0.2, 0.3, 0.4])
def test_noisy_graph_with_outliers_accuracy_and_weights(outlier_fraction):
    for seed in NOISY_SEEDS:
        problem = make_pose_graph_problem(30, 150, seed, rot_noise_deg=1.0, outlier_fraction=outlier_fraction)
        res, _ = _run(problem)
        err = _errors_robust_gauge(problem, res.rotations)
        well = _well_determined(problem)
        assert well.sum() >= 8
        msg = f"seed {seed}"
        assert np.median(err) < 1.2, msg
        assert err[well].mean() < 1.3, msg
        assert err[well].max() < 4.0, msg
        assert (err > 5.0).sum() <= 2, msg

        outlier = np.array([e.is_outlier for e in problem.edges])
        w = np.array([res.weights[(e.source, e.target)] for e in problem.edges])
        assert outlier.sum() == round(outlier_fraction * len(problem.edges))
        assert np.median(w[~outlier]) > 0.85, msg
        assert np.median(w[outlier]) < 0.01, msg
        assert _auc(w[~outlier], w[outlier]) > 0.94, msg
        assert (w[outlier] > 0.5).mean() <= 0.06, msg


@pytest.mark.parametrize(
    ("kernel", "median_tol", "well_mean_tol", "outlier_weight_tol"),
    # measured over 8 seeds at 20 % / 40 % outliers:
    #   geman_mcclure: median <= 0.64 / 0.84 deg, well-mean <= 0.74 / 0.99, outlier weight median <= 1e-5
    #   huber (not redescending, so outliers still pull): median <= 1.3 / 2.8 deg, well-mean <= 1.3 / 2.2,
    #   outlier weight median <= 0.041
    [("geman_mcclure", 1.2, 1.3, 0.001), ("huber", 2.0, 2.0, 0.08)],
)
def test_other_kernels_at_20_percent_outliers(kernel, median_tol, well_mean_tol, outlier_weight_tol):
    for seed in (0, 1, 2):
        problem = make_pose_graph_problem(30, 150, seed, rot_noise_deg=1.0, outlier_fraction=0.2)
        res, _ = _run(problem, config=RotationAveragingConfig(kernel=kernel))
        err = _errors_robust_gauge(problem, res.rotations)
        well = _well_determined(problem)
        assert np.median(err) < median_tol
        assert err[well].mean() < well_mean_tol
        outlier = np.array([e.is_outlier for e in problem.edges])
        w = np.array([res.weights[(e.source, e.target)] for e in problem.edges])
        assert np.median(w[outlier]) < outlier_weight_tol
        assert np.median(w[~outlier]) > 0.8


def test_noisy_without_outliers_is_near_noise_level():
    """No outliers: averaging beats the per-edge noise (measured on seeds 0, 1: mean error of the estimated
    relative rotations 0.68 / 0.74 deg against a mean per-edge measurement error of 1.65 deg; max 1.8 deg;
    smallest weight 0.70)."""
    for seed in (0, 1):
        problem = make_pose_graph_problem(30, 150, seed, rot_noise_deg=1.0)
        res, _ = _run(problem)
        meas = np.array([
            rotation_angle(e.true_target_from_source[:3, :3].T @ e.target_from_source[:3, :3])
            for e in problem.edges
        ])
        rel = _relative_errors(problem, res.rotations)
        assert np.degrees(rel.mean()) < 0.7 * np.degrees(meas.mean())
        assert np.degrees(rel.max()) < 3.0
        assert min(res.weights.values()) > 0.5


# ------------------------------------------------------------------------------------ gauge, determinism


@pytest.mark.parametrize("ref_index", [0, 7])
def test_reference_rotation_is_unchanged(ref_index):
    problem = make_pose_graph_problem(30, 150, 3, rot_noise_deg=1.0, outlier_fraction=0.3)
    ref = problem.names[ref_index]
    res, initial = _run(problem, reference=ref)
    np.testing.assert_array_equal(res.rotations[ref], initial[ref][:3, :3])
    # and the others did move (the test would be vacuous otherwise)
    moved = [np.abs(res.rotations[n] - initial[n][:3, :3]).max() for n in problem.names if n != ref]
    assert np.median(moved) > 1e-4


def test_deterministic():
    problem = make_pose_graph_problem(30, 150, 4, rot_noise_deg=1.0, outlier_fraction=0.3)
    ref = problem.names[0]
    initial = _tree_init(problem, ref)
    a = ra.run(_inputs(problem, initial, ref), RotationAveragingConfig())
    b = ra.run(_inputs(problem, {k: v.copy() for k, v in initial.items()}, ref), RotationAveragingConfig())
    assert a.rotations.keys() == b.rotations.keys()
    for n in a.rotations:
        np.testing.assert_array_equal(a.rotations[n], b.rotations[n])
    assert a.weights == b.weights
    assert a.residual_deg == b.residual_deg
    assert (a.l1_iterations, a.irls_iterations) == (b.l1_iterations, b.irls_iterations)
    # the input is not modified in place (and the tree init itself is deterministic)
    again = _tree_init(problem, ref)
    for n in initial:
        np.testing.assert_array_equal(initial[n], again[n])


def test_weights_and_residuals_exposed_per_edge_key():
    problem = make_pose_graph_problem(30, 150, 2, rot_noise_deg=1.0, outlier_fraction=0.2)
    res, _ = _run(problem)
    keys = [(e.source, e.target) for e in problem.edges]
    assert list(res.weights) == keys
    assert list(res.residual_deg) == keys
    w = np.array([res.weights[k] for k in keys])
    r = np.array([res.residual_deg[k] for k in keys])
    assert np.all((w >= 0.0) & (w <= 1.0))
    assert np.all(r >= 0.0)
    # the final weights are a decreasing function of the final residuals
    order = np.argsort(r, kind="stable")
    assert np.all(np.diff(w[order]) <= 1e-15)
    # the residuals are the exact angles of R_t M R_s^T
    for e in problem.edges[:20]:
        Rs, Rt = res.rotations[e.source], res.rotations[e.target]
        ang = np.degrees(rotation_angle(Rt @ e.target_from_source[:3, :3] @ Rs.T))
        assert abs(ang - res.residual_deg[(e.source, e.target)]) < 1e-9
    assert res.summary["edges"] == len(keys)
    assert res.summary["edges_weight_below_0.5"] == int((w < 0.5).sum())


def test_prior_weight_zero_edge_is_ignored():
    """A wrong edge with prior weight ~0 must not pull: the result equals the one without that edge."""
    problem = make_pose_graph_problem(20, 60, 5, rot_noise_deg=0.0, trans_noise=0.0)
    ref = problem.names[0]
    initial = _tree_init(problem, ref)
    inputs = _inputs(problem, initial, ref)
    bad = (problem.names[3], problem.names[11], random_rotation(np.random.default_rng(0)))
    inputs.edges.append(bad)
    inputs.prior_weights = [1.0] * (len(inputs.edges) - 1) + [1e-12]
    res = ra.run(inputs, RotationAveragingConfig())
    err = _errors_ref_gauge(problem, res.rotations, ref)
    assert err.max() < 1e-6


def test_no_edges_returns_initial():
    init = {"a": make_transform(random_rotation(np.random.default_rng(1)), np.zeros(3))}
    res = ra.run(ra.RotationInputs(names=["a"], edges=[], initial=init, reference="a"), RotationAveragingConfig())
    np.testing.assert_array_equal(res.rotations["a"], init["a"][:3, :3])
    assert res.weights == {} and res.residual_deg == {}


# ---------------------------------------------------------------------------------------- disconnected


def _two_components() -> tuple[PoseGraphProblem, PoseGraphProblem, list[str]]:
    a = make_pose_graph_problem(12, 30, 0, rot_noise_deg=0.0, trans_noise=0.0)
    b = make_pose_graph_problem(8, 16, 1, rot_noise_deg=0.0, trans_noise=0.0)
    return a, b, a.names + ["b_" + n for n in b.names]


def test_disconnected_input_stage_level():
    """The stage does not check connectivity (the pipeline does, before it, see the graph-level test).

    Documented behaviour is either an error or per-component results; accept a DisconnectedGraphError, and
    otherwise require finite rotations that are exact within each component.
    """
    a, b, names = _two_components()
    edges = [(e.source, e.target, e.target_from_source[:3, :3]) for e in a.edges]
    edges += [("b_" + e.source, "b_" + e.target, e.target_from_source[:3, :3]) for e in b.edges]
    initial = {n: np.eye(4) for n in names}
    try:
        res = ra.run(ra.RotationInputs(names=names, edges=edges, initial=initial, reference=names[0]),
                     RotationAveragingConfig())
    except DisconnectedGraphError:
        return
    R = np.stack([res.rotations[n] for n in names])
    assert np.all(np.isfinite(R))
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    assert _relative_errors(a, {n: res.rotations[n] for n in a.names}).max() < 1e-6
    assert _relative_errors(b, {n: res.rotations["b_" + n] for n in b.names}).max() < 1e-6


def test_disconnected_graph_policies():
    """Graph level (what the pipeline runs before the stage): ``error`` raises, ``largest_component`` leaves
    the smaller component out and the stage then solves the included scans exactly."""
    a, b, names = _two_components()
    g = PoseGraph(names, disconnected="error")
    for e in a.edges:
        g.add_edge(Edge(e.source, e.target, e.target_from_source))
    for e in b.edges:
        g.add_edge(Edge("b_" + e.source, "b_" + e.target, e.target_from_source))
    with pytest.raises(DisconnectedGraphError):
        g.check_connectivity()
    tree_edges = [st.TreeEdge(e.source, e.target, e.target_from_source, 1.0) for e in g.enabled_edges()]
    with pytest.raises(DisconnectedGraphError):
        st.run(st.TreeInputs(names=names, edges=tree_edges, reference=names[0]), SpanningTreeConfig())

    g.disconnected = "largest_component"
    left = g.check_connectivity()
    assert sorted(left) == sorted("b_" + n for n in b.names)
    included = g.included_names()
    assert included == a.names
    edges = g.enabled_edges()
    assert len(edges) == len(a.edges)
    tree = st.run(
        st.TreeInputs(names=included, edges=[st.TreeEdge(e.source, e.target, e.target_from_source, 1.0)
                                             for e in edges], reference=included[0]),
        SpanningTreeConfig(),
    )
    res = ra.run(
        ra.RotationInputs(names=included, edges=[(e.source, e.target, e.target_from_source[:3, :3]) for e in edges],
                          initial=tree.poses, reference=included[0]),
        RotationAveragingConfig(),
    )
    assert set(res.rotations) == set(a.names)
    assert _errors_ref_gauge(a, res.rotations, included[0]).max() < 1e-6


def test_the_overlap_edge_prior_weighs_edges_by_their_verified_overlap() -> None:
    from types import SimpleNamespace

    from engine.app.pipeline import Pipeline
    from engine.core.config import PipelineConfig
    from engine.core.graph import Edge

    def edge(overlap: float | None) -> Edge:
        return Edge(source="a", target="b", target_from_source=np.eye(4),
                    metrics={} if overlap is None else {"overlap": overlap})

    edges = [edge(0.8), edge(0.25), edge(0.01), edge(None)]
    cfg = PipelineConfig()
    assert Pipeline._edge_priors(SimpleNamespace(config=cfg), edges) is None  # uniform: no prior
    cfg.rotation_averaging.edge_prior = "overlap"
    w = Pipeline._edge_priors(SimpleNamespace(config=cfg), edges)
    assert w == pytest.approx([1.0, 0.5, 0.1, 1.0])  # full from 0.5, floor 0.1, a hand-made edge weighs 1
