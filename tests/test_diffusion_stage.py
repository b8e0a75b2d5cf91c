"""The diffusion refinement stage (engine.stages.diffusion_refinement): in the pipeline, honesty, gauge,
determinism, typed errors, serialisation.

The pipeline here has real prepared scans (a small synthetic object dataset) and a pose graph whose edges are
the true relative poses with correspondences taken from the fine clouds under them (what the pairwise
stage stores), so no pairwise registration has to run. The denoiser is a freshly initialised one (the
stage's behaviour, not the weights' quality, is under test); the shipped weights have their own test.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from engine.app import serialize
from engine.app.pipeline import Pipeline
from engine.core.config import PipelineConfig
from engine.core.errors import StageError
from engine.core.geometry import invert, make_transform, so3_exp
from engine.core.graph import Edge, PoseGraph
from engine.diffusion.denoiser import DenoiserConfig, PoseDenoiser
from engine.diffusion.diffuser import ScheduleConfig
from engine.diffusion.features import DescriptorFeatures
from engine.diffusion.weights import DEFAULT_WEIGHTS, DiffusionWeightsError, load_model, save_weights
from engine.matching.classical import edge_correspondences
from engine.stages import diffusion_refinement as dr
from engine.stages.base import StageStatus
from engine.synthetic import make_dataset

STAGES = ["pairwise", "spanning_tree", "rotation_averaging", "translation_reestimation", "translation_averaging",
          "diffusion_refinement"]


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    net = PoseDenoiser(DenoiserConfig(feature_dim=DescriptorFeatures.dim, d_model=32, layers=1, heads=2, ffn=64))
    return save_weights(net, ScheduleConfig(), "descriptor", tmp_path_factory.mktemp("w") / "d.pt", {"test": True})


@pytest.fixture(scope="module")
def dataset():
    return make_dataset("object", 5, seed=3, points_per_scan=4000)


def _perturbed(gt: dict[str, np.ndarray], seed: int, rot: float, trans: float) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {n: make_transform(so3_exp(rng.normal(0, rot, 3)) @ T[:3, :3], T[:3, 3] + rng.normal(0, trans, 3))
            for n, T in gt.items()}


def _pipeline(dataset, tmp_path: Path, weights: Path, poses: dict[str, np.ndarray] | None = None, **dcfg) -> Pipeline:
    cfg = PipelineConfig(stages=STAGES, diffusion_refinement={"weights": str(weights), **dcfg})
    pl = Pipeline(dataset.scans, cfg, work_dir=tmp_path)
    pl.prepare()
    W = pl.working
    fv = pl.resolution.fine_voxel
    g = PoseGraph(dataset.names)
    for a, b, _ in dataset.overlap_graph(0.1):
        T = dataset.gt_target_from_source(a, b)
        sp, tp = edge_correspondences(W[a], W[b], T, 2.0 * fv, 1500, 0)
        g.add_edge(Edge(a, b, T, method="gt", source_points=sp, target_points=tp))
    assert g.is_connected()
    g.set_poses(poses if poses is not None else dataset.gt_world_from_scan)
    pl.graph = g
    return pl


def test_refinement_lowers_the_edge_loss_and_keeps_the_gauge(dataset, tmp_path, weights):
    v = 0.005
    start = _perturbed(dataset.gt_world_from_scan, 1, 0.01, 0.5 * v)
    pl = _pipeline(dataset, tmp_path, weights, start)
    ref = pl._reference()
    res = pl.run_stage("diffusion_refinement")
    assert isinstance(res, dr.DiffusionResult)
    s = res.summary
    assert s["accepted"] is True and res.accepted
    assert s["edge_loss_after"] < s["edge_loss_before"]
    assert "lowered" in s["reason"]
    np.testing.assert_allclose(res.poses[ref], start[ref], atol=1e-12)
    np.testing.assert_allclose(pl.graph.pose(ref), start[ref], atol=1e-12)
    for n in dataset.names:
        np.testing.assert_allclose(pl.graph.pose(n), res.poses[n], atol=1e-9)
    assert all("diffusion_refinement" in e.residuals for e in pl.graph.enabled_edges())
    assert pl.status["diffusion_refinement"] == StageStatus.DONE
    k = s["start_step"]
    assert len(res.loss_trace) == k and len(res.sigma_trace) == k
    # the automatic start: noise of about half a voxel
    assert s["start_sigma"] == pytest.approx(0.5 * pl.resolution.voxel / pl.resolution.median_extent, rel=0.05)


def test_deterministic_given_the_seed(dataset, tmp_path, weights):
    start = _perturbed(dataset.gt_world_from_scan, 2, 0.01, 0.003)
    a = _pipeline(dataset, tmp_path / "a", weights, start).run_stage("diffusion_refinement")
    b = _pipeline(dataset, tmp_path / "b", weights, start).run_stage("diffusion_refinement")
    for n in dataset.names:
        np.testing.assert_array_equal(a.poses[n], b.poses[n])
    assert a.edge_loss_after == b.edge_loss_after


def test_rejected_refinement_keeps_the_previous_poses(dataset, tmp_path, weights):
    """Without guidance the denoiser only adds its noise: the edge loss cannot go down from the truth."""
    start = dataset.gt_world_from_scan
    pl = _pipeline(dataset, tmp_path, weights, start, guidance_scale=0.0, start_step=60)
    res = pl.run_stage("diffusion_refinement")
    assert res.summary["accepted"] is False and "not lowered" in res.summary["reason"]
    assert res.summary["edge_loss_after"] >= res.summary["edge_loss_before"]
    for n in dataset.names:
        np.testing.assert_allclose(pl.graph.pose(n), start[n], atol=1e-12)
        np.testing.assert_allclose(res.poses[n], start[n], atol=1e-12)
    assert all("diffusion_refinement" in e.residuals for e in pl.graph.enabled_edges())
    # the registration report says so in the stage table
    from engine.export.report import stage_rows

    row = next(r for r in stage_rows({"stages": [{"stage": "diffusion_refinement", "status": "done", "seconds": 1.0,
                                                 "summary": res.summary, "error": None}]}))
    assert row[3].startswith("refinement NOT accepted: the previous poses were kept")


def _biased(pl: Pipeline, offset: float, seed: int = 4) -> Pipeline:
    """The pipeline's edges with every target correspondence moved by ``offset`` in a random direction."""
    rng = np.random.default_rng(seed)
    for e in pl.graph.edges:
        d = rng.normal(size=3)
        e.target_points = e.target_points + offset * d / np.linalg.norm(d)
    return pl


def test_a_refinement_that_overfits_the_correspondences_fails_the_dense_check(dataset, tmp_path, weights):
    """Correspondences off by most of a fine voxel (as a biased matcher leaves them): the guidance lowers the
    edge loss by moving the scans away from the truth, and the dense fit of the clouds themselves says so."""
    start = dataset.gt_world_from_scan
    pl = _pipeline(dataset, tmp_path, weights, start)
    offset = 0.8 * pl.resolution.fine_voxel
    res = _biased(pl, offset).run_stage("diffusion_refinement")
    s = res.summary
    assert s["edge_loss_after"] < s["edge_loss_before"]  # the edge loss alone would accept it
    assert s["accepted"] is False and "dense fit of the enabled edges got worse" in s["reason"]
    assert s["dense_fit_after"] > s["dense_fit_before"]
    for n in dataset.names:
        np.testing.assert_allclose(pl.graph.pose(n), start[n], atol=1e-12)
    # without the check, the same refinement is accepted and moves the scans
    off = _biased(_pipeline(dataset, tmp_path / "off", weights, start, dense_check=False), offset)
    r = off.run_stage("diffusion_refinement")
    assert r.summary["accepted"] is True and r.summary["dense_fit_before"] is None
    assert r.summary["edge_loss_after"] == pytest.approx(s["edge_loss_after"])
    assert max(np.abs(off.graph.pose(n) - start[n]).max() for n in dataset.names) > 0.1 * offset


def test_missing_weights_fail_with_a_typed_error(dataset, tmp_path):
    pl = _pipeline(dataset, tmp_path, tmp_path / "missing.pt")
    with pytest.raises(StageError, match="missing.pt: file not found") as info:
        pl.run_stage("diffusion_refinement")
    assert isinstance(info.value, DiffusionWeightsError) and info.value.stage == "diffusion_refinement"
    assert pl.status["diffusion_refinement"] == StageStatus.FAILED
    assert "assets/diffusion" in info.value.hint


def test_broken_weights_fail_with_a_typed_error(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(DiffusionWeightsError, match="cannot read"):
        load_model(bad)
    torch.save({"format": "odin-weights-1"}, tmp_path / "odin.pt")
    with pytest.raises(DiffusionWeightsError, match="not a diffusion weights file"):
        load_model(tmp_path / "odin.pt")


def test_start_step_beyond_the_schedule(dataset, tmp_path, weights):
    pl = _pipeline(dataset, tmp_path, weights, start_step=101)
    with pytest.raises(StageError, match="beyond the schedule"):
        pl.run_stage("diffusion_refinement")


def test_result_round_trips_through_the_project_encoding(dataset, tmp_path, weights):
    start = _perturbed(dataset.gt_world_from_scan, 4, 0.005, 0.002)
    res = _pipeline(dataset, tmp_path, weights, start, start_step=10).run_stage("diffusion_refinement")
    import json

    back = serialize.decode(json.loads(json.dumps(serialize.encode(res))))
    assert isinstance(back, dr.DiffusionResult)
    assert back.summary == res.summary and back.accepted == res.accepted and back.reason == res.reason
    assert set(back.rmse_before) == set(res.rmse_before) and all(isinstance(k, tuple) for k in back.rmse_before)
    for n in res.poses:
        np.testing.assert_array_equal(back.poses[n], res.poses[n])
    np.testing.assert_array_equal(back.loss_trace, res.loss_trace)


def test_runs_after_translation_averaging_in_the_stage_list(dataset, tmp_path, weights):
    """Skipping the stage passes the poses through; it runs when listed after translation averaging."""
    start = _perturbed(dataset.gt_world_from_scan, 5, 0.01, 0.003)
    pl = _pipeline(dataset, tmp_path, weights, start)
    assert pl.stages[-1] == "diffusion_refinement" and pl.stages[-2] == "translation_averaging"
    pl.set_stage_skipped("diffusion_refinement", True)
    pl.run(only=["diffusion_refinement"])
    assert pl.status["diffusion_refinement"] == StageStatus.SKIPPED
    for n in dataset.names:
        np.testing.assert_allclose(pl.graph.pose(n), start[n], atol=1e-12)


def test_run_checks_its_inputs(weights):
    model = load_model(weights)
    cfg = PipelineConfig().diffusion_refinement
    inp = dr.DiffusionInputs(names=["a", "b"], initial={"a": np.eye(4), "b": np.eye(4)}, reference="c", edges=[],
                             features=np.zeros((2, model.feature_dim)), scale=1.0, voxel=0.1)
    with pytest.raises(StageError, match="reference scan"):
        dr.run(inp, cfg, model)
    inp.reference = "a"
    inp.features = np.zeros((2, 3))
    with pytest.raises(StageError, match="features have shape"):
        dr.run(inp, cfg, model)
    inp.features = np.zeros((2, model.feature_dim))
    res = dr.run(inp, cfg, model)  # no edges: nothing to judge by
    assert res.accepted is False and "no edge" in res.reason


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="shipped weights not built yet")
def test_shipped_weights_load_and_match_their_extractor():
    from engine.diffusion.features import make_extractor

    model = load_model()
    ex = make_extractor(model.features, model.feature_dim)
    assert ex.dim == model.feature_dim
    assert model.meta.get("data_recipe") and model.meta.get("steps", 0) > 0
    assert invert(np.eye(4)).shape == (4, 4)


def test_run_again_it_starts_from_the_stage_before_not_from_its_own_output(dataset, tmp_path, weights):
    """After translation averaging, the refinement's start is what translation averaging left, whatever the
    graph holds since (an earlier refinement's accepted output, say): run again, it gives the same poses."""
    start = _perturbed(dataset.gt_world_from_scan, 1, 0.01, 0.0025)
    pl = _pipeline(dataset, tmp_path, weights, start)
    pl.run(only=["spanning_tree", "rotation_averaging", "translation_reestimation", "translation_averaging"])
    after_ta = pl.graph.poses()
    pl.graph.set_poses(_perturbed(after_ta, 2, 0.02, 0.005))  # as a refinement would leave them
    model = dr.load_model(str(weights))
    inputs = dr.pipeline_inputs(pl, model.features, model.feature_dim)
    for n in dataset.names:
        assert np.array_equal(inputs.initial[n], after_ta[n]), n
