"""Pose uncertainty, loop misclosures and tolerances (engine.app.uncertainty, engine.app.quality) on synthetic
pose graphs with known noise: the predicted sigmas against the errors of Wednesday's own global solution over
repeated noise draws, a planted bad loop, a degenerate (sliding) edge, and the tolerance verdict."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from helpers import GLOBAL

from engine.app.pipeline import Pipeline
from engine.app.uncertainty import (
    CHI3_95,
    adjoint,
    describe_pose,
    edge_information,
    loop_misclosures,
    pose_covariances,
    variance_factor,
)
from engine.core.config import PipelineConfig
from engine.core.geometry import invert, make_transform, so3_exp, so3_log
from engine.core.graph import Edge, PoseGraph
from engine.core.scan import Scan
from engine.matching.resolution import Resolution

VOXEL = 0.1
SIGMA = 0.01  # correspondence noise (per axis)


def _kabsch(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    cp, cq = p.mean(axis=0), q.mean(axis=0)
    U, _, Vt = np.linalg.svd((p - cp).T @ (q - cq))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return make_transform(R, cq - R @ cp)


class _Survey:
    """Ten scans, 20 edges (a ring and chords); every edge's transform is the least-squares fit of 40 noisy
    correspondences, so its error follows the information of those correspondences."""

    def __init__(self, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.names = [f"s{i}" for i in range(10)]
        self.anchor = {n: rng.uniform(-1, 1, 3) for n in self.names}
        self.truth = {self.names[0]: np.eye(4)}
        for n in self.names[1:]:
            self.truth[n] = make_transform(so3_exp(rng.normal(size=3)), rng.uniform(-4, 4, 3))
        k = len(self.names)
        pairs = {(self.names[i], self.names[(i + 1) % k]) for i in range(k)}
        pairs |= {(self.names[i], self.names[(i + 3) % k]) for i in range(0, k, 2)}
        pairs |= {(self.names[i], self.names[(i + 5) % k]) for i in range(5)}
        self.pairs = sorted(pairs)
        self.points = {p: self.anchor[p[0]] + rng.uniform(-1.5, 1.5, (40, 3)) for p in self.pairs}

    def graph(self, rng: np.random.Generator) -> PoseGraph:
        g = PoseGraph(self.names)
        for s, t in self.pairs:
            Z = invert(self.truth[t]) @ self.truth[s]
            p = self.points[(s, t)]
            q = p @ Z[:3, :3].T + Z[:3, 3] + rng.normal(scale=SIGMA, size=p.shape)
            g.add_edge(Edge(s, t, _kabsch(p, q), method="synthetic", source_points=p, target_points=q))
        return g


def _pipeline(graph: PoseGraph, names: list[str], tmp_path, **config) -> Pipeline:
    scans = [Scan(n, n, np.zeros((1, 3))) for n in names]
    pl = Pipeline(scans, PipelineConfig(stages=GLOBAL, units_check=False, **config), work_dir=tmp_path)
    graph.disconnected = pl.config.disconnected
    pl.graph = graph
    pl.resolution = Resolution(voxel=VOXEL, fine_voxel=VOXEL / 2, point_spacing=VOXEL / 2,
                               median_extent=50 * VOXEL, source="config")
    return pl


@pytest.mark.slow
def test_predicted_sigmas_match_the_errors_of_the_global_solution(tmp_path, caplog):
    """Over 24 noise draws, the RMS rotation and position (at the centroid) errors of every scan's pose from
    the pipeline's global stages are within a factor 1.5 of the predicted ones."""
    caplog.set_level(logging.ERROR)
    survey = _Survey()
    rng = np.random.default_rng(1)
    errors: dict[str, list[np.ndarray]] = {n: [] for n in survey.names}
    predicted = None
    for d in range(24):
        pl = _pipeline(survey.graph(rng), survey.names, tmp_path / str(d))
        pl.run()
        P = pl.poses()
        if predicted is None:  # the prediction needs no truth: each edge's information from its own residuals
            infos = [(e.source, e.target, e.target_from_source,
                      edge_information(e.source_points, e.target_points, e.target_from_source).information)
                     for e in pl.graph.edges]
            factor, dof = variance_factor(survey.names, "s0", P, infos)
            # the noise is what the correspondences say: the a posteriori variance factor is about 1
            assert dof == 6 * 20 - 6 * 9 and 0.7 < factor < 1.5, factor
            cov = pose_covariances(survey.names, "s0", P, [(s, t, L) for s, t, _, L in infos])
            predicted = {n: max(1.0, factor) * c for n, c in cov.items()}  # as Pipeline.pose_uncertainty scales
        G = invert(P["s0"])  # the gauge: the reference scan
        for n in survey.names:
            E = G @ P[n] @ invert(survey.truth[n])
            c = survey.truth[n][:3, :3] @ survey.anchor[n] + survey.truth[n][:3, 3]
            errors[n].append(np.r_[so3_log(E[:3, :3]), E[:3, :3] @ c + E[:3, 3] - c])
    assert predicted is not None
    ratios = []
    for n in survey.names[1:]:
        c = survey.truth[n][:3, :3] @ survey.anchor[n] + survey.truth[n][:3, 3]
        J = np.hstack([-np.cross(np.eye(3), c), np.eye(3)])  # d(anchor) = w x c + v
        pred_rot = np.sqrt(np.trace(predicted[n][:3, :3]))
        pred_pos = np.sqrt(np.trace(J @ predicted[n] @ J.T))
        e = np.array(errors[n])
        emp_rot = np.sqrt((e[:, :3] ** 2).sum(axis=1).mean())
        emp_pos = np.sqrt((e[:, 3:] ** 2).sum(axis=1).mean())
        ratios += [emp_rot / pred_rot, emp_pos / pred_pos]
    ratios = np.array(ratios)
    assert np.all(ratios > 1 / 1.5) and np.all(ratios < 1.5), ratios.round(2)


def test_a_plane_constrains_three_motions_and_leaves_the_slide_free():
    rng = np.random.default_rng(2)
    p = np.c_[rng.uniform(-2, 2, (200, 2)), np.zeros(200)]  # a floor
    q = p + rng.normal(scale=SIGMA, size=p.shape) * [0, 0, 1]
    normals = np.tile([0.0, 0.0, 1.0], (200, 1))
    info = edge_information(p, q, np.eye(4), normals)
    assert info.model == "point-to-plane"
    w = np.linalg.eigvalsh(info.information)
    assert w[:3].max() < 1e-6 * w[-1]  # x, y and the turn about z are free
    cov = pose_covariances(["a", "b"], "a", {"a": np.eye(4), "b": np.eye(4)}, [("b", "a", info.information)])
    u = describe_pose(cov["b"], np.zeros(3))
    # the honest answer: unconstrained along the floor (hundreds of metres), held across it (millimetres)
    assert u.position_sigma > 100.0 and min(u.position_axes) < 0.1 * SIGMA
    assert abs(np.asarray(u.position_directions)[2, 2]) > 0.99  # the tight axis is the floor's normal
    pp = edge_information(p + rng.normal(scale=SIGMA, size=p.shape), p, np.eye(4))
    assert pp.model == "point-to-point" and pp.sigma == pytest.approx(SIGMA, rel=0.2)


def test_describe_pose_reports_sigmas_at_the_anchor_and_the_95_percent_bound():
    cov = np.diag([1e-6, 1e-6, 1e-6, 4e-4, 1e-4, 1e-4])
    u = describe_pose(cov, np.zeros(3))
    assert u.rotation_sigma_deg == pytest.approx(np.degrees(1e-3))
    assert u.position_sigma == pytest.approx(0.02)
    assert u.position_95 == pytest.approx(CHI3_95 * 0.02) and CHI3_95 == pytest.approx(2.7955, abs=1e-4)
    far = describe_pose(cov, np.array([100.0, 0.0, 0.0]))  # 1 mrad at 100 m adds 0.1 along y and z
    assert far.position_sigma == pytest.approx(np.sqrt(0.01 + 1e-4), rel=1e-6)


def test_the_ellipsoid_moves_with_the_point_it_is_judged_at():
    """A pose's uncertainty at another point (the scanner's origin, for the 3D view) comes from the same
    covariance: at the anchor it is the anchor's ellipsoid, 100 m away a 1 mrad rotation adds 0.1 across."""
    cov = np.diag([1e-6, 1e-6, 1e-6, 4e-4, 1e-4, 1e-4])
    u = describe_pose(cov, np.array([3.0, -2.0, 1.0]))
    axes, dirs = u.ellipsoid_at(np.array([3.0, -2.0, 1.0]))
    np.testing.assert_allclose(axes, u.position_axes, rtol=1e-12)
    np.testing.assert_allclose(np.abs(dirs), np.abs(np.asarray(u.position_directions)), atol=1e-9)
    axes, dirs = u.ellipsoid_at(np.array([100.0, 0.0, 0.0]))
    np.testing.assert_allclose(axes, [np.sqrt(0.01 + 1e-4)] * 2 + [0.02], rtol=1e-6)
    assert abs(dirs[0, 2]) > 0.999  # the long axes are across the lever arm, the short one along it
    assert "covariance" in u.to_dict() and np.asarray(u.to_dict()["covariance"]).shape == (6, 6)


def test_adjoint_moves_twists_between_frames():
    rng = np.random.default_rng(3)
    T = make_transform(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    xi = rng.normal(size=6) * 1e-5
    E = make_transform(so3_exp(xi[:3]), xi[3:])
    moved = T @ E @ invert(T)
    axi = adjoint(T) @ xi
    # to first order (make_transform(Exp(w), v) is SE(3)'s exponential up to O(|xi|^2))
    np.testing.assert_allclose(moved, make_transform(so3_exp(axi[:3]), axi[3:]), atol=1e-9)


def test_a_planted_bad_loop_is_the_worst_misclosure():
    rng = np.random.default_rng(4)
    names = ["a", "b", "c", "d"]
    truth = {n: make_transform(so3_exp(rng.normal(size=3)), rng.normal(size=3)) for n in names}
    edges = {(s, t): invert(truth[t]) @ truth[s] for s, t in [("a", "b"), ("b", "c"), ("c", "a"), ("c", "d"),
                                                               ("d", "a")]}
    anchors = {n: np.zeros(3) for n in names}
    assert max(lp.rotation_deg for lp in loop_misclosures(edges, anchors)) < 1e-6
    edges[("c", "d")] = make_transform(so3_exp(np.radians([0.0, 0.0, 5.0])), [0.0, 0.0, 0.2]) @ edges[("c", "d")]
    loops = loop_misclosures(edges, anchors)
    assert len(loops) == 2  # a cycle basis of 5 edges on 4 scans
    assert loops[0].rotation_deg == pytest.approx(5.0, abs=1e-6) and ("c", "d") in loops[0].edges
    assert set(loops[0].scans) == {"a", "c", "d"} and loops[1].rotation_deg < 1e-6


def test_tolerances_pass_and_fail(tmp_path, caplog):
    from engine.app.quality import quality_document

    caplog.set_level(logging.ERROR)
    survey = _Survey(seed=5)
    pl = _pipeline(survey.graph(np.random.default_rng(6)), survey.names, tmp_path / "a")
    pl.run()
    q = quality_document(pl)
    assert q["checked"] and q["passed"] is None and q["text"].startswith("no tolerance set")
    assert set(q["uncertainty"]) == set(survey.names) and q["uncertainty"]["s0"]["reference"]
    assert q["loops"]["count"] == len(survey.pairs) - len(survey.names) + 1
    worst = q["worst_position_sigma"]["value"]
    loose = pl.config.model_copy(update={"tolerances": pl.config.tolerances.model_copy(
        update={"max_position_sigma": 10 * worst, "max_loop_rotation_deg": 5.0})})
    pl.set_config(loose)
    assert all(s == "done" for s in (pl.status[x].value for x in pl.stages))  # tolerances are no stage input
    q = quality_document(pl)
    assert q["passed"] is True and q["text"].startswith("PASS")
    tight = loose.model_copy(update={"tolerances": loose.tolerances.model_copy(
        update={"max_position_sigma": worst / 2})})
    pl.set_config(tight)
    q = quality_document(pl)
    assert q["passed"] is False and q["text"].startswith("FAIL")
    assert {f["kind"] for f in q["failures"]} == {"position sigma"}
    assert q["worst_position_sigma"]["scan"] in {f["what"] for f in q["failures"]}


def test_a_planted_bad_edge_fails_the_edge_tolerance_by_name(tmp_path, caplog):
    from engine.app.quality import quality_document

    caplog.set_level(logging.ERROR)
    survey = _Survey(seed=7)
    rng = np.random.default_rng(8)
    g = survey.graph(rng)
    # the matcher was wrong on this pair: its correspondences and its transform agree with each other, 3 degrees
    # and 10 cm off the truth; the robust averaging outvotes it, and the final poses leave it with a large RMSE
    Z = make_transform(so3_exp(np.radians([0.0, 3.0, 0.0])), [0.1, 0.0, 0.0]) @ (invert(survey.truth["s2"])
                                                                                 @ survey.truth["s1"])
    p = survey.points[("s1", "s2")]
    q = p @ Z[:3, :3].T + Z[:3, 3] + rng.normal(scale=SIGMA, size=p.shape)
    g.add_edge(Edge("s1", "s2", _kabsch(p, q), method="synthetic", source_points=p, target_points=q), replace=True)
    pl = _pipeline(g, survey.names, tmp_path, tolerances={"max_edge_rmse": 5 * SIGMA})
    pl.run()
    q = quality_document(pl)
    assert q["passed"] is False
    assert [f["what"] for f in q["failures"] if f["kind"] == "edge RMSE"] == ["s1 -> s2"]
    # and the loops through it are the worst misclosures
    assert q["loops"]["worst"][0]["rotation_deg"] > 2.0 and ["s1", "s2"] in q["loops"]["worst"][0]["edges"]


def test_check_links_are_held_out_seeded_never_bridges_and_checked(tmp_path, caplog):
    from engine.app.quality import quality_document

    caplog.set_level(logging.ERROR)
    survey = _Survey(seed=9)
    g = survey.graph(np.random.default_rng(10))
    # a scan that hangs on one edge: that edge is a bridge and is never held out
    g.add_node("leaf")
    T = make_transform(so3_exp(np.array([0.1, 0.2, 0.3])), [1.0, 2.0, 0.5])
    p = np.random.default_rng(11).uniform(-1, 1, (40, 3))
    g.add_edge(Edge("leaf", "s0", T, method="synthetic", source_points=p, target_points=p @ T[:3, :3].T + T[:3, 3]))
    names = [*survey.names, "leaf"]
    pl = _pipeline(g, names, tmp_path / "a", check_links=0.3)
    pl.run()
    held = [e.key for e in pl.graph.edges if e.check_link]
    assert len(held) == round(0.3 * 21) and ("leaf", "s0") not in held
    assert all(not pl.graph.is_used(pl.graph.edge(*k)) for k in held)
    assert len(pl.graph.components()) == 1
    # seeded: the same choice again
    again = _pipeline(survey.graph(np.random.default_rng(10)), names, tmp_path / "b", check_links=0.3)
    again.graph.add_node("leaf")
    again.graph.add_edge(pl.graph.edge("leaf", "s0").copy_as(check_link=False))
    again.run()
    assert [e.key for e in again.graph.edges if e.check_link] == held
    # their residuals under the final poses, beside the used edges'
    c = quality_document(pl)["check_links"]
    assert sorted(map(tuple, c["held_out"])) == sorted(held)
    assert c["check"]["edges"] == len(held) and c["used"]["edges"] == 21 - len(held)
    assert c["check"]["rmse_median"] is not None and c["check"]["rmse_median"] < 5 * SIGMA
    assert c["check"]["rotation_median_deg"] < 1.0
