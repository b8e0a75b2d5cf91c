"""Correctness of translation averaging (engine.stages.translation_averaging) against synthetic ground truth.

Observations are world-frame displacements ``d_e = t_source - t_target`` built from the problem's edge
translations with the ground-truth rotations (``R_t @ t_ts``, what the pipeline does when translation
re-estimation is skipped), so an outlier edge of the generator is a random wrong displacement (0.5-2 edge
lengths off). Loss scale and truncation are those of the pipeline for a voxel of 0.05 (2 and 20 voxels).
"""

from __future__ import annotations

import numpy as np
import pytest

from engine.core.config import TranslationAveragingConfig
from engine.stages import translation_averaging as ta
from engine.synthetic import PoseGraphProblem, make_pose_graph_problem

SCALE = 0.1
TAU = 1.0


def _observations(problem: PoseGraphProblem) -> list[tuple[str, str, np.ndarray]]:
    gt = problem.gt_world_from_scan
    return [(e.source, e.target, gt[e.target][:3, :3] @ e.target_from_source[:3, 3]) for e in problem.edges]


def _gt_positions(problem: PoseGraphProblem) -> np.ndarray:
    return np.stack([problem.gt_world_from_scan[n][:3, 3] for n in problem.names])


def _run(problem: PoseGraphProblem, initial: dict[str, np.ndarray] | None = None, reference: str | None = None,
         obs: list | None = None, config: TranslationAveragingConfig | None = None,
         prior_weights: list[float] | None = None) -> ta.PositionResult:
    reference = reference or problem.names[0]
    if initial is None:  # zeros, except the reference at its true position (the gauge)
        initial = {n: np.zeros(3) for n in problem.names}
        initial[reference] = problem.gt_world_from_scan[reference][:3, 3].copy()
    inputs = ta.PositionInputs(
        names=problem.names, edges=obs if obs is not None else _observations(problem), initial=initial,
        reference=reference, scale=SCALE, truncation=TAU, prior_weights=prior_weights,
    )
    return ta.run(inputs, config or TranslationAveragingConfig())


def _errors(problem: PoseGraphProblem, res: ta.PositionResult) -> np.ndarray:
    X = np.stack([res.positions[n] for n in problem.names])
    return np.linalg.norm(X - _gt_positions(problem), axis=1)


def _well_determined(problem: PoseGraphProblem) -> np.ndarray:
    """At least 2 inlier edges and at least twice as many inlier as outlier edges (see the rotation tests)."""
    count = {n: [0, 0] for n in problem.names}
    for e in problem.edges:
        for n in (e.source, e.target):
            count[n][int(e.is_outlier)] += 1
    return np.array([count[n][0] >= 2 and count[n][0] >= 2 * count[n][1] for n in problem.names])


# ------------------------------------------------------------------------------------------- soft-L1


def test_soft_l1_values():
    s = 0.3
    r = np.array([0.0, 1e-4, s, 10.0, -10.0, 1e4])
    v = ta.soft_l1(r, s)
    assert v[0] == 0.0
    np.testing.assert_allclose(v[1], 1e-8, rtol=1e-6)  # quadratic near 0: r^2
    np.testing.assert_allclose(v[2], 2 * s * s * (np.sqrt(2.0) - 1.0), rtol=1e-14)
    assert v[3] == v[4]  # symmetric
    np.testing.assert_allclose(v[5], 2 * s * 1e4 - 2 * s * s, rtol=1e-6)  # linear far out: 2 s |r| - 2 s^2
    rr = np.linspace(0, 5, 200)
    assert np.all(np.diff(ta.soft_l1(rr, s)) > 0)
    assert np.all(ta.soft_l1(rr, s) <= rr**2 + 1e-15)  # never above the squared loss
    # the truncated cost caps every residual at rho(tau)
    w = np.ones(3)
    cap = float(ta.soft_l1(np.asarray(TAU), SCALE))
    assert ta._cost(np.array([0.0, TAU, 100.0]), w, SCALE, TAU) == pytest.approx(2 * cap)
    assert ta._cost(np.array([0.0, TAU, 100.0]), w, SCALE, None) == pytest.approx(
        cap + float(ta.soft_l1(np.asarray(100.0), SCALE)))


# ------------------------------------------------------------------------------------------ noise-free


@pytest.mark.parametrize(("n_nodes", "n_edges"), [(30, 100), (30, 29), (100, 400)])
@pytest.mark.parametrize("seed", [0, 1])
def test_noise_free_recovers_positions(n_nodes, n_edges, seed):
    """Measured: max position error 1.1e-13 (30 nodes) and 1.1e-12 (100 nodes) with a 50 x 50 x 10 scene."""
    problem = make_pose_graph_problem(n_nodes, n_edges, seed, rot_noise_deg=0.0, trans_noise=0.0)
    res = _run(problem)
    assert _errors(problem, res).max() < 1e-6 * 50.0
    assert max(res.residuals.values()) < 1e-6 * 50.0
    assert res.truncated == []


def test_noise_free_from_random_start_and_other_reference():
    """The convex first phase makes the result independent of the start: random initial positions, and the
    reference fixed at a wrong position -> everything is shifted by exactly that offset."""
    problem = make_pose_graph_problem(40, 150, 3, rot_noise_deg=0.0, trans_noise=0.0)
    rng = np.random.default_rng(0)
    ref = problem.names[11]
    offset = np.array([5.0, -3.0, 1.0])
    initial = {n: rng.uniform(-100, 100, 3) for n in problem.names}
    initial[ref] = problem.gt_world_from_scan[ref][:3, 3] + offset
    ref_start = initial[ref].copy()
    res = _run(problem, initial=initial, reference=ref)
    np.testing.assert_array_equal(res.positions[ref], ref_start)  # the gauge is held exactly
    X = np.stack([res.positions[n] for n in problem.names])
    assert np.abs(X - _gt_positions(problem) - offset).max() < 1e-6 * 50.0


# ------------------------------------------------------------------------------------ noisy + outliers

# 30 nodes, 150 edges, translation noise 0.02 per axis (about 0.032 per edge), outlier displacements off by
# 0.5-2 edge lengths. Measured over 10 seeds per fraction (0.2 / 0.3 / 0.4):
#   median node error                         max 0.024 / 0.025 / 0.024
#   mean / max error over well-determined     max 0.024 / 0.022 / 0.025  and  0.054 / 0.039 / 0.042
#   nodes off by more than 0.5                at most 1 / 1 / 2 (outlier-dominated nodes)
#   outlier edges truncated (residual >= tau) all of them on every seed; median outlier residual >= 20 tau
#   inlier edges truncated                    at most 0.8 % / 1.0 % / 5.6 % (edges at those nodes)
#   median inlier residual                    max 0.029 / 0.028 / 0.028
# Sparser graphs (30 nodes / 100 edges) at 30-40 % outliers: the convex phase can end several units off
# and the truncated phase does not recover (median error 2.4-4 in 3 of 10 seeds x 2 fractions); not covered.


@pytest.mark.parametrize("outlier_fraction", [0.2, 0.3, 0.4])
def test_noisy_with_outlier_edges(outlier_fraction):
    for seed in range(5):
        problem = make_pose_graph_problem(30, 150, seed, rot_noise_deg=1.0, trans_noise=0.02,
                                          outlier_fraction=outlier_fraction)
        res = _run(problem)
        err = _errors(problem, res)
        well = _well_determined(problem)
        msg = f"seed {seed}"
        assert np.median(err) < 0.05, msg
        assert err[well].mean() < 0.05, msg
        assert err[well].max() < 0.15, msg
        assert (err > 0.5).sum() <= 3, msg

        outlier = np.array([e.is_outlier for e in problem.edges])
        keys = [(e.source, e.target) for e in problem.edges]
        r = np.array([res.residuals[k] for k in keys])
        trunc = np.array([k in set(res.truncated) for k in keys])
        assert outlier.sum() == round(outlier_fraction * len(keys))
        assert trunc[outlier].mean() >= 0.95, msg
        assert np.median(r[outlier]) > 5 * TAU, msg
        assert trunc[~outlier].mean() <= 0.08, msg
        assert np.median(r[~outlier]) < 0.06, msg


def test_noisy_without_outliers_beats_edge_noise():
    """No outliers: measured median node error 0.020 / 0.023, max 0.037 / 0.041 (seeds 0, 1), against a mean
    per-edge translation error of 0.032."""
    for seed in (0, 1):
        problem = make_pose_graph_problem(30, 150, seed, rot_noise_deg=1.0, trans_noise=0.02)
        res = _run(problem)
        err = _errors(problem, res)
        assert np.median(err) < 0.04
        assert err.max() < 0.1
        assert res.truncated == []


def test_truncated_lists_exactly_the_edges_beyond_tau():
    problem = make_pose_graph_problem(30, 150, 6, rot_noise_deg=1.0, trans_noise=0.02, outlier_fraction=0.3)
    res = _run(problem)
    expected = [k for k, v in res.residuals.items() if v >= TAU]
    assert res.truncated == expected
    assert res.summary["truncated_edges"] == len(expected) > 0
    # residuals are ||t_s - t_t - d_e|| at the returned positions
    for s, t, d in _observations(problem)[:25]:
        assert res.residuals[(s, t)] == pytest.approx(np.linalg.norm(res.positions[s] - res.positions[t] - d))


def test_prior_weights_silence_an_edge():
    """A wildly wrong displacement with prior weight ~0 does not move anything (noise-free graph)."""
    problem = make_pose_graph_problem(20, 60, 5, rot_noise_deg=0.0, trans_noise=0.0)
    obs = _observations(problem)
    s, t, d = obs[0]
    obs[0] = (s, t, d + np.array([30.0, 0.0, 0.0]))
    loud = _run(problem, obs=obs)
    quiet = _run(problem, obs=obs, prior_weights=[1e-9] + [1.0] * (len(obs) - 1))
    assert _errors(problem, quiet).max() < 1e-5
    assert (s, t) in quiet.truncated
    # with full weight the single outlier is still truncated away here (well-connected graph)
    assert _errors(problem, loud).max() < 1e-3


def test_no_edges_returns_initial():
    init = {"a": np.array([1.0, 2.0, 3.0]), "b": np.array([-1.0, 0.0, 4.0])}
    res = ta.run(ta.PositionInputs(names=["a", "b"], edges=[], initial=init, reference="a", scale=SCALE,
                                   truncation=TAU), TranslationAveragingConfig())
    for n in init:
        np.testing.assert_array_equal(res.positions[n], init[n])
    assert res.residuals == {} and res.truncated == []


def test_deterministic():
    problem = make_pose_graph_problem(30, 150, 7, rot_noise_deg=1.0, trans_noise=0.02, outlier_fraction=0.3)
    a, b = _run(problem), _run(problem)
    for n in problem.names:
        np.testing.assert_array_equal(a.positions[n], b.positions[n])
    assert a.residuals == b.residuals
    assert a.truncated == b.truncated
    assert a.iterations == b.iterations


def _corridor(slid: float, information: bool) -> tuple[ta.PositionResult, np.ndarray]:
    """Eight setups 2 m apart along a corridor (x); each pair of neighbours and next-but-one neighbours
    observed exactly, and three pairs that overlap on the corridor's walls and floor only, slid ``slid`` m
    along it. With ``information`` the slid pairs weigh x by 1 % (their walls and floor leave it free),
    the others every direction alike."""
    names = [f"s{i}" for i in range(8)]
    truth = np.array([[2.0 * i, 0.3 * (i % 2), 0.0] for i in range(8)])
    edges, info = [], []
    for i in range(8):
        for j in (i + 1, i + 2):
            if j < 8:
                edges.append((names[j], names[i], truth[j] - truth[i]))
                info.append(np.eye(3))
    for i, j in ((0, 3), (2, 5), (4, 7)):
        edges.append((names[j], names[i], truth[j] - truth[i] + np.array([slid, 0.0, 0.0])))
        info.append(np.diag([0.01, 1.0, 1.0]))
    inputs = ta.PositionInputs(names=names, edges=edges, initial={n: np.zeros(3) for n in names}, reference="s0",
                               scale=SCALE, truncation=3.0, information=info if information else None)
    res = ta.run(inputs, TranslationAveragingConfig())
    return res, np.stack([res.positions[n] for n in names]) - truth


def test_an_edge_slid_along_a_corridor_does_not_pull_when_its_information_says_so():
    iso, err_iso = _corridor(0.8, information=False)
    aniso, err_aniso = _corridor(0.8, information=True)
    worst_iso = float(np.abs(err_iso).max())
    worst_aniso = float(np.abs(err_aniso).max())
    assert worst_iso > 0.02  # every direction alike: the slid pairs pull the setups along the corridor
    assert worst_aniso < 0.1 * worst_iso and worst_aniso < 0.02
    assert aniso.summary["information"] == "correspondences" and iso.summary["information"] == "isotropic"
    # residuals are measured in each edge's metric: the slide is 10x shorter along the free direction
    slid = [aniso.residuals[(f"s{j}", f"s{i}")] for i, j in ((0, 3), (2, 5), (4, 7))]
    assert all(0.05 < r < 0.1 for r in slid), slid


def test_the_information_path_gives_the_laplacian_path_when_every_edge_weighs_all_directions_alike():
    problem = make_pose_graph_problem(12, 40, 4, outlier_fraction=0.1)
    a = _run(problem)
    obs = _observations(problem)
    inputs = ta.PositionInputs(
        names=problem.names, edges=obs, initial={n: np.zeros(3) for n in problem.names}, reference=problem.names[0],
        scale=SCALE, truncation=TAU, information=[np.eye(3)] * len(obs))
    inputs.initial[problem.names[0]] = problem.gt_world_from_scan[problem.names[0]][:3, 3].copy()
    b = ta.run(inputs, TranslationAveragingConfig())
    for n in problem.names:
        np.testing.assert_allclose(b.positions[n], a.positions[n], atol=1e-6 * max(1.0, np.abs(a.positions[n]).max()))
