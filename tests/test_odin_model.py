"""Tests of engine.odin.model and engine.odin.weights: the whole network, training losses, inference,
weights files, the shipped weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from engine.odin.config import InferenceConfig, LossConfig, ModelConfig
from engine.odin.losses import patch_overlap_matrix
from engine.odin.model import OdinNet, count_parameters, metric_transform, network_transform, prepare_pair
from engine.odin.weights import DEFAULT_WEIGHTS, WeightsError, load_model, read_weights, save_weights
from tests.test_odin_util import box_surface, cloud_levels, random_pose


@pytest.fixture(scope="module")
def pair_data():
    rng = np.random.default_rng(0)
    world = box_surface(rng, 8000)
    a = world[world[:, 0] < 1.4]
    b = world[world[:, 0] > 0.6]
    T = random_pose(rng)  # target_from_source
    b = b @ T[:3, :3].T + T[:3, 3]
    fa, da = cloud_levels(a, 0.1)
    fb, db = cloud_levels(b, 0.1)
    pair = prepare_pair(fa, da, None, fb, db, None, 0.1, ModelConfig())
    return pair, T


def test_network_transform_round_trip(pair_data):
    pair, T = pair_data
    Tn = network_transform(T, pair.source, pair.target)
    np.testing.assert_allclose(metric_transform(Tn, pair.source, pair.target), T, atol=1e-9)
    x = pair.source.dense[:5].astype(np.float64)
    lhs = pair.target.to_metric(x @ Tn[:3, :3].T + Tn[:3, 3])
    rhs = pair.source.to_metric(x) @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(lhs, rhs, atol=1e-6)


def test_training_losses_are_finite_and_reach_every_module(pair_data):
    pair, T = pair_data
    torch.manual_seed(0)
    net = OdinNet(ModelConfig())
    Tn = network_transform(T, pair.source, pair.target)
    ov = patch_overlap_matrix(pair.source.dense, pair.target.dense, pair.source.point_to_node,
                              pair.target.point_to_node, len(pair.source.superpoints),
                              len(pair.target.superpoints), Tn, 1.0)
    assert ov.max() > 0.5
    rng = np.random.default_rng(0)
    losses = net.training_losses(pair, ov, Tn, LossConfig(), rng, prior_pose=Tn, sinkhorn_iterations=10)
    assert set(losses) == {"circle_a", "circle_b", "circle_d", "denoise", "fine", "loss"}
    assert all(torch.isfinite(v) for v in losses.values())
    losses["loss"].backward()
    for name in ("backbone", "attention.shared", "attention.stream_a", "attention.stream_b", "denoiser", "matcher"):
        grads = [p.grad for n, p in net.named_parameters() if n.startswith(name)]
        assert any(g is not None and float(g.abs().sum()) > 0 for g in grads), name


def test_register_returns_one_result_per_iteration_and_is_deterministic(pair_data):
    pair, _ = pair_data
    torch.manual_seed(1)
    net = OdinNet(ModelConfig()).eval()
    cfg = InferenceConfig(overlap_iterations=2)
    a = net.register(pair, cfg, seed=3)
    b = net.register(pair, cfg, seed=3)
    assert len(a) == 3
    assert a[0].anchors == (len(pair.source.superpoints), len(pair.target.superpoints))  # all anchors first
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.hypotheses, y.hypotheses)
        np.testing.assert_array_equal(x.source_points, y.source_points)
        assert x.source_points.shape == x.target_points.shape and len(x.confidence) == len(x.source_points)
    assert len(net.register(pair, InferenceConfig(overlap_iterations=0, denoise=False))) == 1


def test_weights_round_trip(tmp_path, pair_data):
    torch.manual_seed(2)
    net = OdinNet(ModelConfig(dims=(32, 64, 64), d_model=64, dense_dim=32))
    p = save_weights(net, tmp_path / "w.pt", {"note": "test"})
    back = load_model(p)
    assert back.config == net.config
    for (n1, t1), (n2, t2) in zip(net.state_dict().items(), back.state_dict().items(), strict=True):
        assert n1 == n2 and torch.equal(t1, t2)
    assert read_weights(p)["meta"]["note"] == "test"
    with pytest.raises(WeightsError):
        load_model(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(WeightsError):
        load_model(tmp_path / "junk.pt")


def test_shipped_weights_are_small_and_load():
    assert DEFAULT_WEIGHTS.is_file(), "assets/odin/odin.pt is missing"
    assert DEFAULT_WEIGHTS.stat().st_size < 8 * 2**20
    net = load_model()
    assert 2e5 < count_parameters(net) < 3e6
    meta = read_weights(DEFAULT_WEIGHTS)["meta"]
    assert meta.get("steps", 0) > 0
