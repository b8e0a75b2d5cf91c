"""Tests of engine.odin.attention: geometric embedding, attention layers, one-way attention, streams."""

from __future__ import annotations

import math

import numpy as np
import torch

from engine.core.geometry import random_rotation
from engine.odin.attention import (
    MultiHeadAttention,
    OdinAttention,
    dual_normalise,
    gaussian_correlation,
    geometric_embedding,
    one_way,
    overlap_prior,
    sinusoidal,
)
from engine.odin.config import ModelConfig


def test_geometric_embedding_is_invariant_to_rigid_motions():
    rng = np.random.default_rng(0)
    p = rng.random((40, 3)) * 5
    R = random_rotation(rng)
    q = p @ R.T + np.array([3.0, -1.0, 2.0])
    a = geometric_embedding(torch.tensor(p, dtype=torch.float32), 1.0, 15.0, 3, 16)
    b = geometric_embedding(torch.tensor(q, dtype=torch.float32), 1.0, 15.0, 3, 16)
    assert a.shape == (40, 40, 32)
    torch.testing.assert_close(a[..., :16], b[..., :16], atol=2e-3, rtol=1e-3)
    # angles are embedded from a table at 0.25 degree steps: a value may move by one step
    assert float((a[..., 16:] - b[..., 16:]).abs().max()) < 0.02


def test_geometric_embedding_distance_part_is_the_sinusoid_of_distances():
    p = torch.tensor([[0.0, 0, 0], [3.0, 0, 0], [0, 4.0, 0]])
    e = geometric_embedding(p, 2.0, 15.0, 1, 8)
    torch.testing.assert_close(e[0, 1, :8], sinusoidal(torch.tensor(1.5), 8))
    torch.testing.assert_close(e[1, 2, :8], sinusoidal(torch.tensor(2.5), 8))


def test_rpe_attention_equals_the_explicit_formula():
    torch.manual_seed(0)
    d, h, E, n = 16, 4, 6, 9
    att = MultiHeadAttention(d, h, E)
    x = torch.randn(n, d)
    r = torch.randn(n, n, E)
    got = att(x, x, r)
    q = att.q(x).view(n, h, 4)
    k = att.k(x)[None].expand(n, n, d) + att.r(r)  # x_j W^K + r_ij W^R
    k = k.view(n, n, h, 4)
    v = att.v(x).view(n, h, 4)
    e = torch.einsum("ihc,ijhc->hij", q, k) / math.sqrt(4)
    ref = torch.einsum("hij,jhc->ihc", torch.softmax(e, -1), v).reshape(n, d)
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)


def test_one_way_attention_keeps_anchors_and_updates_non_anchors():
    torch.manual_seed(1)
    cfg = ModelConfig(d_model=16, heads=2, embed_dim=4)
    oa = OdinAttention(cfg)
    layer = oa.stream_a.layers[0]
    x = torch.randn(10, 16)
    r = torch.randn(10, 10, 8)
    anchor = torch.zeros(10, dtype=torch.bool)
    anchor[:4] = True
    y = one_way(layer, x, r, anchor)
    torch.testing.assert_close(y[:4], x[:4])
    assert not torch.allclose(y[4:], x[4:])
    # non-anchors see only anchors: changing a non-anchor's input does not change another non-anchor
    x2 = x.clone()
    x2[5] += 1.0
    y2 = one_way(layer, x2, r, anchor)
    torch.testing.assert_close(y2[6:], y[6:])
    # all anchors (first iteration) or none: pass-through
    torch.testing.assert_close(one_way(layer, x, r, torch.ones(10, dtype=torch.bool)), x)
    torch.testing.assert_close(one_way(layer, x, r, torch.zeros(10, dtype=torch.bool)), x)


def test_stream_weight_starts_at_zero_and_mask_favours_confident_matches():
    torch.manual_seed(2)
    oa = OdinAttention(ModelConfig(d_model=16, heads=2, embed_dim=4))
    assert float(oa.stream_weight.detach()) == 0.0
    fa = (torch.randn(6, 16), torch.randn(7, 16))
    fb = (torch.randn(6, 16), torch.randn(7, 16))
    c = oa.correlation(fa, fb)
    fa2 = (torch.randn(6, 16), torch.randn(7, 16))
    torch.testing.assert_close(c, oa.correlation(fa2, fb))  # stream A has no weight yet
    m = gaussian_correlation(*fb)
    assert (c <= m + 1e-6).all()
    i = int(torch.argmax(dual_normalise(m)))
    assert torch.isclose(c.reshape(-1)[i], m.reshape(-1)[i])  # the most confident pair is unmasked


def test_overlap_prior_and_dual_normalise():
    pr = overlap_prior(torch.tensor([1.0, 0.0]), torch.tensor([1.0, 0.5]), floor=0.1)
    torch.testing.assert_close(pr, torch.tensor([[1.0, 0.55], [0.1, 0.055]]))
    m = torch.tensor([[0.9, 0.1], [0.1, 0.9]])
    dn = dual_normalise(m)
    assert dn[0, 0] > dn[0, 1] and dn[1, 1] > dn[1, 0]
