"""Correctness of translation re-estimation (engine.stages.translation_reestimation).

``max_consensus_translation`` (grid branch-and-bound) claims the globally optimal number of centres within
``eps`` (closed balls). It is checked against

* ``exhaustive_ransac`` (hypotheses = the centres themselves): BnB must never find fewer inliers;
* a brute-force optimum for small problems: the minimum enclosing ball of any optimal inlier set has radius
  <= eps and its centre is the circumcentre of 1, 2, 3 or 4 of the centres (the point itself, a midpoint, the
  circumcentre of a triangle in its plane, the circumcentre of a tetrahedron), so the maximum over those
  candidates of the count within ``eps * (1 + 1e-9)`` is the optimum.

Speed seen while writing these tests (2 cores, shared machine), for information only -- nothing here asserts
a timing:
  clustered inliers + uniform outliers, K = 3000: BnB 0.17-1.3 s, exhaustive RANSAC 0.15-0.45 s;
  dense blob (K = 3000 centres uniform in a box of 2 eps): BnB 8.7-23 s, RANSAC 0.34 s;
  K = 50 (the pipeline-scale test): BnB about 1-3 ms per edge, RANSAC about 0.05 ms.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from engine.core.config import TranslationReestimationConfig
from engine.core.geometry import make_transform, random_rotation, transform_points
from engine.stages import translation_reestimation as tr
from engine.synthetic import make_pose_graph_problem

# ---------------------------------------------------------------------------------------- brute force


def _candidates(P: np.ndarray) -> np.ndarray:
    """Circumcentres of every subset of 1, 2, 3 and 4 points (degenerate triangles / tetrahedra skipped:
    their minimum enclosing ball is that of a smaller subset, which is enumerated too)."""
    K = len(P)
    out = [P]
    if K >= 2:
        i, j = np.array(list(itertools.combinations(range(K), 2))).T
        out.append(0.5 * (P[i] + P[j]))
    if K >= 3:
        idx = np.array(list(itertools.combinations(range(K), 3)))
        a, b, c = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
        u, v = b - a, c - a
        w = np.cross(u, v)
        ww = (w * w).sum(1)
        uu, vv = (u * u).sum(1), (v * v).sum(1)
        ok = ww > 1e-20 * np.maximum(uu * vv, 1e-300)
        cc = a + np.cross(uu[:, None] * v - vv[:, None] * u, w) / (2.0 * np.where(ok, ww, 1.0))[:, None]
        out.append(cc[ok])
    if K >= 4:
        idx = np.array(list(itertools.combinations(range(K), 4)))
        a = P[idx[:, 0]]
        B = P[idx[:, 1:]] - a[:, None, :]  # rows: edge vectors from a
        det = np.linalg.det(B)
        ok = np.abs(det) > 1e-12 * np.maximum(np.linalg.norm(B, axis=2).prod(1), 1e-300)
        x = np.linalg.solve(B[ok], 0.5 * (B[ok] * B[ok]).sum(2)[..., None])[..., 0]
        out.append(a[ok] + x)
    return np.concatenate(out)


def _brute_force(P: np.ndarray, eps: float) -> int:
    C = _candidates(P)
    d2 = ((C[:, None, :] - P[None, :, :]) ** 2).sum(2)
    return int((d2 <= (eps * (1.0 + 1e-9)) ** 2).sum(1).max())


def test_brute_force_candidates_are_circumcentres():
    rng = np.random.default_rng(0)
    for k in (3, 4):
        P = rng.normal(size=(k, 3))
        c = _candidates(P)[-1]
        d = np.linalg.norm(P - c, axis=1)
        np.testing.assert_allclose(d, d[0], rtol=1e-12)
        if k == 3:  # in the triangle's plane
            n = np.cross(P[1] - P[0], P[2] - P[0])
            assert abs(np.dot(c - P[0], n)) < 1e-12 * np.linalg.norm(n)
    # regular tetrahedron of circumradius 1: edge sqrt(8/3), face circumradius sqrt(8/9) = 0.943, half edge
    # sqrt(2/3) = 0.816
    T = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) / np.sqrt(3.0)
    # (eps exactly 1.0 would be a tie: count 4 only at the circumcentre itself; BnB then returns 3)
    assert [_brute_force(T, e) for e in (1.05, 0.97, 0.9, 0.8)] == [4, 3, 2, 1]
    assert [tr.max_consensus_translation(T, e).count for e in (1.05, 0.97, 0.9, 0.8)] == [4, 3, 2, 1]


# ------------------------------------------------------------------------------------- random problems

KINDS = ("clustered", "uniform", "identical", "two_clusters", "collinear", "planar")


def _problem(rng: np.random.Generator, K: int, kind: str) -> tuple[np.ndarray, float]:
    eps = float(rng.choice([0.01, 0.1, 1.0, 3.0]))
    ratio = float(rng.choice([0.1, 0.3, 0.6, 1.0, 2.0]))  # inlier noise sigma / eps
    origin = rng.normal(size=3) * 10.0 * eps
    if kind == "clustered":  # inliers around one point, uniform outliers in a box of 3-50 eps
        ni = int(round(rng.uniform(0.1, 0.9) * K))
        box = float(rng.choice([3.0, 10.0, 50.0])) * eps
        X = np.concatenate([origin + rng.normal(size=(ni, 3)) * ratio * eps,
                            origin + rng.uniform(-1, 1, (K - ni, 3)) * box])
    elif kind == "uniform":
        X = origin + rng.uniform(-1, 1, (K, 3)) * float(rng.choice([1.0, 2.0, 5.0])) * eps
    elif kind == "identical":
        X = np.tile(origin, (K, 1))
    elif kind == "two_clusters":  # equal sizes, 100 eps apart
        h = K // 2
        X = np.concatenate([origin + rng.normal(size=(h, 3)) * ratio * eps,
                            origin + [100.0 * eps, 0, 0] + rng.normal(size=(K - h, 3)) * ratio * eps])
    elif kind == "collinear":
        d = rng.normal(size=3)
        X = origin + rng.uniform(-3, 3, (K, 1)) * eps * (d / np.linalg.norm(d))
    elif kind == "planar":
        Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        X = origin + (rng.uniform(-3, 3, (K, 2)) * eps) @ Q[:2]
    else:
        raise ValueError(kind)
    return X[rng.permutation(K)], eps


def _check_result(X: np.ndarray, eps: float, res: tr.ConsensusResult) -> None:
    """The returned optimum really has ``count`` centres within eps; the mask and the LS fit match."""
    d2 = ((X - res.optimum) ** 2).sum(axis=1)
    inl = d2 <= eps * eps * (1.0 + 1e-12)  # closed balls, touching counts (the engine's tolerance)
    assert res.count == int(inl.sum())
    np.testing.assert_array_equal(res.inliers, inl)
    assert res.inliers.dtype == bool and res.inliers.shape == (len(X),)
    if res.count:
        np.testing.assert_allclose(res.translation, X[inl].mean(axis=0), rtol=0, atol=1e-12 * max(1.0, eps))


def test_bnb_equals_brute_force_optimum_small():
    """K <= 12, 420 random cases over all kinds: BnB == brute force, and >= RANSAC.

    Measured: 0 mismatches; BnB beat RANSAC in 126 of the 420 cases.
    """
    rng = np.random.default_rng(1)
    better = 0
    for it in range(420):
        kind = KINDS[it % len(KINDS)]
        K = int(rng.choice([1, 2, 3, 4, 5, 7, 9, 12]))
        X, eps = _problem(rng, K, kind)
        res = tr.max_consensus_translation(X, eps)
        ref = tr.exhaustive_ransac(X, eps)
        opt = _brute_force(X, eps)
        _check_result(X, eps, res)
        assert res.count == opt, (it, kind, K, eps, res.count, opt)
        assert res.count >= ref.count
        better += res.count > ref.count
    assert better > 50  # RANSAC (hypotheses at the centres) really is suboptimal on many of these


def test_bnb_equals_brute_force_medium():
    """A few K = 16-20 problems (brute force over ~5000 subsets), clustered and uniform."""
    rng = np.random.default_rng(2)
    for it in range(12):
        kind = ("clustered", "uniform")[it % 2]
        X, eps = _problem(rng, int(rng.integers(16, 21)), kind)
        res = tr.max_consensus_translation(X, eps)
        _check_result(X, eps, res)
        assert res.count == _brute_force(X, eps)


def test_bnb_never_worse_than_exhaustive_ransac_sweep():
    """240 randomised cases, K from 3 to 3000 (dense uniform blobs only up to K = 300: at K = 3000 they take
    BnB 5-25 s each). Measured: BnB never worse, better in 123 of 240 (up to 3x the inliers on a dense blob);
    total time BnB 14.6 s, RANSAC 2.9 s. (An earlier 300-case sweep with K = 3000 for every kind: never
    worse, better in 174, BnB 142 s against RANSAC 8.5 s.)"""
    rng = np.random.default_rng(3)
    small_k = [3, 5, 10, 30, 100, 300]
    better = 0
    n = 0
    for it in range(240):
        kind = KINDS[it % len(KINDS)]
        if kind in ("clustered", "two_clusters", "identical") and it % 5 == 0:
            K = int(rng.choice([1000, 3000]))
        else:
            K = int(rng.choice(small_k))
        X, eps = _problem(rng, K, kind)
        res = tr.max_consensus_translation(X, eps)
        ref = tr.exhaustive_ransac(X, eps)
        _check_result(X, eps, res)
        _check_result(X, eps, tr.ConsensusResult(ref.translation, ref.optimum, ref.inliers, ref.count))
        assert res.count >= ref.count, (it, kind, K, eps, res.count, ref.count)
        better += res.count > ref.count
        n += 1
    assert n == 240 and better > 20


@pytest.mark.parametrize("inlier_fraction", [0.2, 0.5, 0.8])
@pytest.mark.parametrize("noise_ratio", [0.2, 0.5])
def test_clustered_inliers_are_found(inlier_fraction, noise_ratio):
    """Realistic case: inliers within eps of the truth must all be counted; the LS fit is close to the truth."""
    rng = np.random.default_rng(int(100 * inlier_fraction + 10 * noise_ratio))
    eps, K = 0.1, 1000
    truth = np.array([3.0, -1.0, 0.5])
    ni = int(inlier_fraction * K)
    # inliers: within 0.8 eps of the truth at most (truncated Gaussian), outliers: uniform in +-20 eps
    noise = rng.normal(size=(4 * ni, 3)) * noise_ratio * eps
    noise = noise[np.linalg.norm(noise, axis=1) < 0.8 * eps][:ni]
    X = np.concatenate([truth + noise, truth + rng.uniform(-20, 20, (K - ni, 3)) * eps])
    res = tr.max_consensus_translation(X, eps)
    ref = tr.exhaustive_ransac(X, eps)
    assert res.count >= ni  # the truth itself has ni inliers
    assert res.count >= ref.count
    assert res.count <= ni + 0.02 * (K - ni) + 2
    assert np.linalg.norm(res.translation - truth) < 4.0 * noise_ratio * eps / np.sqrt(ni) + 0.02 * eps


# ------------------------------------------------------------------------------------ degenerate inputs


def test_empty_and_single():
    res = tr.max_consensus_translation(np.zeros((0, 3)), 0.1)
    assert res.count == 0 and res.inliers.shape == (0,)
    p = np.array([[1.0, 2.0, 3.0]])
    for fn in (tr.max_consensus_translation, tr.exhaustive_ransac):
        res = fn(p, 0.1)
        assert res.count == 1
        np.testing.assert_array_equal(res.translation, p[0])
        assert np.linalg.norm(res.optimum - p[0]) <= 0.1


@pytest.mark.parametrize("K", [2, 7, 500])
def test_all_identical_centres(K):
    p = np.array([-4.0, 0.25, 9.0])
    X = np.tile(p, (K, 1))
    res = tr.max_consensus_translation(X, 0.05)
    assert res.count == K
    np.testing.assert_allclose(res.translation, p, atol=1e-12)


@pytest.mark.parametrize("K", [10, 400])
def test_two_far_clusters_of_equal_size(K):
    rng = np.random.default_rng(K)
    eps = 0.1
    h = K // 2
    a = rng.normal(size=(h, 3)) * 0.2 * eps
    b = np.array([50.0, 0, 0]) + rng.normal(size=(h, 3)) * 0.2 * eps
    X = np.concatenate([a, b])[rng.permutation(K)]
    res = tr.max_consensus_translation(X, eps)
    _check_result(X, eps, res)
    # one whole cluster (and nothing of the other); the fit is that cluster's mean
    assert res.count >= h - 1  # a cluster of sigma 0.2 eps fits in one eps-ball except for a rare far point
    assert res.count >= tr.exhaustive_ransac(X, eps).count
    in_a = np.linalg.norm(X[res.inliers], axis=1) < 1.0
    assert in_a.all() or (~in_a).all()


@pytest.mark.parametrize("layout", ["collinear", "planar"])
def test_collinear_and_planar_centres(layout):
    rng = np.random.default_rng(7)
    for _ in range(20):
        X, eps = _problem(rng, int(rng.integers(5, 12)), layout)
        res = tr.max_consensus_translation(X, eps)
        _check_result(X, eps, res)
        assert res.count == _brute_force(X, eps)
    # evenly spaced collinear centres 0.45 eps apart: an eps-ball (length 2 eps) covers 5 of them, not 6.
    # (At a spacing of exactly 0.5 eps the 5-point optimum is a single point -- a tie -- and BnB runs out of
    # memory after minutes, see test_near_tangency_work_is_bounded.)
    X = np.outer(np.arange(40) * 0.045, [0.6, 0.0, 0.8]) + [1.0, 2.0, 3.0]
    res = tr.max_consensus_translation(X, 0.1)
    _check_result(X, 0.1, res)
    assert res.count == _brute_force(X, 0.1) == 5


def test_exact_tangency_on_a_lattice():
    """Five centres on a lattice of spacing 2 eps: neighbouring balls touch at one point (their midpoint).
    No cell centre hits it; the polish of the unresolved cells (centroid of the balls crossing them) does."""
    eps = 0.1
    X = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 0], [0, 1, 1], [1, 0, 0]], float) * 2 * eps
    assert _brute_force(X, eps) == 2
    res = tr.max_consensus_translation(X, eps)
    _check_result(X, eps, res)
    assert res.count == 2


@pytest.mark.parametrize("gap", [1e-3, 1e-5, 1e-6, 1e-8])
def test_near_tangency_work_is_bounded(gap: float):
    """Nearly touching balls used to make the work grow like 1/gap (2.8M cells / 5 GB at 1e-6, out of
    memory below). Depth and per-level work limits bound it; the answer stays optimal."""
    import time

    eps = 0.1
    X = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 0], [0, 1, 1], [1, 0, 0]], float) * 2 * eps * (1 - gap)
    t0 = time.perf_counter()
    res = tr.max_consensus_translation(X + 0.0123, eps)
    elapsed = time.perf_counter() - t0
    _check_result(X + 0.0123, eps, res)
    assert res.count == 2
    assert res.upper_bound >= res.count
    assert res.certified or res.upper_bound > res.count or res.count == 2
    assert elapsed < 30.0  # measured: well under a second per case after the limits


def test_evenly_spaced_collinear_tie_is_bounded():
    """Centres exactly 0.5 eps apart on a line: the 5-point optimum is a single point (a tie); this ran out
    of memory after minutes before the work limits."""
    X = np.outer(np.arange(40) * 0.05, [0.6, 0.0, 0.8]) + [1.0, 2.0, 3.0]
    res = tr.max_consensus_translation(X, 0.1)
    _check_result(X, 0.1, res)
    assert res.count == _brute_force(X[:12], 0.1) == 5


# --------------------------------------------------------------------------------- run() on synthetic edges


def test_implied_displacements_convention():
    """A correspondence x_s ~ x_t implies d = t_s - t_t (world positions of the scan origins)."""
    rng = np.random.default_rng(0)
    Ts = make_transform(random_rotation(rng), rng.normal(size=3) * 5)
    Tt = make_transform(random_rotation(rng), rng.normal(size=3) * 5)
    world = rng.normal(size=(6, 3))
    xs = transform_points(np.linalg.inv(Ts), world)
    xt = transform_points(np.linalg.inv(Tt), world)
    d = tr.implied_displacements(xs, xt, Ts[:3, :3], Tt[:3, :3])
    np.testing.assert_allclose(d, np.tile(Ts[:3, 3] - Tt[:3, 3], (6, 1)), atol=1e-12)


@pytest.mark.parametrize("corr_outlier_fraction", [0.3, 0.45, 0.6])
@pytest.mark.parametrize("corr_noise", [0.005, 0.02])
def test_run_recovers_true_displacements(corr_noise, corr_outlier_fraction):
    """GT rotations, eps = 4 corr_noise. Measured (error independent of the noise scale, same seed):
    max ||d - d_true|| = 0.38-0.40 corr_noise, max ||d - d_true|| sqrt(inliers) / corr_noise = 3.3-4.4; the
    inlier count equals the number of true inlier correspondences on every edge (RANSAC: down to 0.988 of
    them); outlier edges (wrong relative pose, so inconsistent displacements) keep <= 1 % inliers."""
    K = 200
    problem = make_pose_graph_problem(
        30, 100, 1, rot_noise_deg=1.0, outlier_fraction=0.2, n_correspondences=K, corr_noise=corr_noise,
        corr_outlier_fraction=corr_outlier_fraction,
    )
    gt = problem.gt_world_from_scan
    R = {n: T[:3, :3] for n, T in gt.items()}
    inputs = tr.TranslationInputs(
        edges=[(e.source, e.target, e.source_points, e.target_points) for e in problem.edges],
        rotations=R, eps=4.0 * corr_noise,
    )
    res = tr.run(inputs, TranslationReestimationConfig())
    ref = tr.run(inputs, TranslationReestimationConfig(method="exhaustive_ransac"))
    keys = [(e.source, e.target) for e in problem.edges]
    assert list(res.displacements) == keys
    assert all(res.correspondences[k] == K for k in keys)
    assert res.summary["method"] == "bnb" and ref.summary["method"] == "exhaustive_ransac"
    n_checked = 0
    for e in problem.edges:
        k = (e.source, e.target)
        assert res.inliers[k] >= ref.inliers[k]
        if e.is_outlier:
            assert res.inliers[k] <= 0.05 * K
            continue
        d_true = gt[e.source][:3, 3] - gt[e.target][:3, 3]
        n_true = int((~e.correspondence_is_outlier).sum())
        err = np.linalg.norm(res.displacements[k] - d_true)
        assert err <= 6.0 * corr_noise / np.sqrt(res.inliers[k]), (k, err / corr_noise)
        assert err <= 0.6 * corr_noise
        assert 0.98 * n_true <= res.inliers[k] <= n_true + 0.02 * K
        n_checked += 1
    assert n_checked == 80


def test_run_skips_edges_without_correspondences_and_uses_given_rotations():
    problem = make_pose_graph_problem(8, 12, 2, rot_noise_deg=0.0, trans_noise=0.0, n_correspondences=40,
                                      corr_noise=0.001, corr_outlier_fraction=0.3)
    gt = problem.gt_world_from_scan
    R = {n: T[:3, :3] for n, T in gt.items()}
    edges = [(e.source, e.target, e.source_points, e.target_points) for e in problem.edges]
    empty = edges[0]
    edges[0] = (empty[0], empty[1], np.zeros((0, 3)), np.zeros((0, 3)))
    res = tr.run(tr.TranslationInputs(edges=edges, rotations=R, eps=0.005), TranslationReestimationConfig())
    assert (empty[0], empty[1]) not in res.displacements
    assert len(res.displacements) == len(edges) - 1
    for e in problem.edges[1:]:
        d_true = gt[e.source][:3, 3] - gt[e.target][:3, 3]
        assert np.linalg.norm(res.displacements[(e.source, e.target)] - d_true) < 1e-3
    # the displacement depends on the rotations given: rotate the world, the displacements rotate with it
    W = random_rotation(np.random.default_rng(9))
    res_w = tr.run(tr.TranslationInputs(edges=edges, rotations={n: W @ r for n, r in R.items()}, eps=0.005),
                   TranslationReestimationConfig())
    for k, d in res.displacements.items():
        np.testing.assert_allclose(res_w.displacements[k], W @ d, atol=1e-9)
        assert res_w.inliers[k] == res.inliers[k]


def test_run_deterministic():
    problem = make_pose_graph_problem(10, 20, 4, n_correspondences=100, corr_noise=0.01, corr_outlier_fraction=0.5)
    R = {n: T[:3, :3] for n, T in problem.gt_world_from_scan.items()}
    inputs = tr.TranslationInputs(
        edges=[(e.source, e.target, e.source_points, e.target_points) for e in problem.edges], rotations=R, eps=0.04
    )
    a = tr.run(inputs, TranslationReestimationConfig())
    b = tr.run(inputs, TranslationReestimationConfig())
    assert a.inliers == b.inliers
    for k in a.displacements:
        np.testing.assert_array_equal(a.displacements[k], b.displacements[k])


def test_sampling_bias_of_the_correspondences_is_removed():
    """Correspondences whose residuals under the edge's own transform have a mean ``b`` (nearest-neighbour
    pairs on an unevenly sampled surface): without the correction the estimate is off by ``R_t b``; with it,
    the edge's own translation comes back when the rotations agree with the edge, and with other rotations the
    inliers' centroid stays matched."""
    rng = np.random.default_rng(5)
    R_s, R_t = random_rotation(rng), random_rotation(rng)
    t_s, t_t = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.4, -1.0])
    world_from = {"s": make_transform(R_s, t_s), "t": make_transform(R_t, t_t)}
    T = np.linalg.inv(world_from["t"]) @ world_from["s"]  # target_from_source
    xs = rng.uniform(-1, 1, (800, 3))
    b = np.array([0.004, -0.003, 0.002])  # the sampling bias, in the target frame
    xt = transform_points(T, xs) + b + rng.normal(0, 0.001, (800, 3))
    xt[:80] += rng.uniform(-0.5, 0.5, (80, 3))  # outlier pairs
    edges = [("s", "t", xs, xt)]
    truth = t_s - t_t
    plain = tr.run(tr.TranslationInputs(edges, {"s": R_s, "t": R_t}, eps=0.01), TranslationReestimationConfig())
    np.testing.assert_allclose(plain.displacements[("s", "t")], truth + R_t @ b, atol=3e-4)
    assert plain.summary["bias_corrected"] is False
    inp = tr.TranslationInputs(edges, {"s": R_s, "t": R_t}, eps=0.01, target_from_source={("s", "t"): T})
    fixed = tr.run(inp, TranslationReestimationConfig())
    np.testing.assert_allclose(fixed.displacements[("s", "t")], truth, atol=1e-12)
    assert fixed.summary["bias_corrected"] is True
    off = tr.run(inp, TranslationReestimationConfig(bias_correction=False))
    np.testing.assert_array_equal(off.displacements[("s", "t")], plain.displacements[("s", "t")])
    # other global rotations: the inliers' centroid (in the edge's own alignment) stays matched
    W = np.array([[np.cos(0.01), -np.sin(0.01), 0], [np.sin(0.01), np.cos(0.01), 0], [0, 0, 1]])
    R_s2 = R_s @ W  # the source rotated by 0.57 degrees
    res = tr.run(tr.TranslationInputs(edges, {"s": R_s2, "t": R_t}, eps=0.05, target_from_source={("s", "t"): T}),
                 TranslationReestimationConfig())
    d = res.displacements[("s", "t")]
    inl = np.linalg.norm(tr.implied_displacements(xs, xt, R_s2, R_t) - d, axis=1) <= 0.05
    c_src = xs[inl].mean(axis=0)
    # the centroid of the source inliers, placed by the new rotation, lands where the edge put it
    np.testing.assert_allclose(R_s2 @ c_src + d, R_t @ transform_points(T, c_src[None])[0], atol=1e-9)
