"""Tests of engine.odin.kpconv: KPConv as gather + kernel correlation, residual blocks, the backbone."""

from __future__ import annotations

import numpy as np
import torch

from engine.odin.config import ModelConfig
from engine.odin.kpconv import KPConv, KPConvFPN, ResBlock, kernel_points
from engine.odin.pyramid import build_pyramid
from tests.test_odin_util import box_surface, cloud_levels


def test_kernel_points_centre_and_shell():
    k = kernel_points(15)
    assert k.shape == (15, 3)
    np.testing.assert_allclose(k[0], 0.0)
    np.testing.assert_allclose(np.linalg.norm(k[1:], axis=1), 0.66, atol=1e-6)
    assert kernel_points(7).shape == (7, 3)


def _explicit_kpconv(conv: KPConv, q, s, f, nbr):
    out = torch.zeros(len(q), conv.cout)
    for i in range(len(q)):
        acc = torch.zeros(conv.cout)
        cnt = 0
        for j in nbr[i].tolist():
            if j >= len(s):
                continue
            cnt += 1
            rel = s[j] - q[i]
            for m in range(len(conv.kernel)):
                h = max(0.0, 1.0 - float((rel - conv.kernel[m]).norm()) / conv.sigma)
                acc += h * (f[j] @ conv.weight[m])
        out[i] = acc / max(cnt, 1)
    return out


def test_kpconv_matches_the_definition_and_ignores_shadow_neighbours():
    torch.manual_seed(0)
    conv = KPConv(3, 4, radius=1.0, sigma=0.8, n_kernel=15)
    s = torch.rand(12, 3)
    q = torch.rand(5, 3)
    f = torch.randn(12, 3)
    nbr = torch.randint(0, 13, (5, 6))  # 12 = shadow (missing)
    with torch.no_grad():
        got = conv(q, s, f, nbr)
        ref = _explicit_kpconv(conv, q, s, f, nbr)
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-4)


def test_kpconv_is_translation_invariant_and_geometry_only_mode():
    torch.manual_seed(1)
    conv = KPConv(1, 4, radius=1.0, sigma=0.8)
    s, q = torch.rand(20, 3), torch.rand(6, 3)
    nbr = torch.randint(0, 20, (6, 5))
    shift = torch.tensor([10.0, -3.0, 2.0])
    with torch.no_grad():
        a = conv(q, s, None, nbr)
        b = conv(q + shift, s + shift, None, nbr)
        c = conv(q, s, torch.ones(20, 1), nbr)
    torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(a, c, atol=1e-6, rtol=1e-6)


def test_strided_block_max_pools_the_shortcut():
    torch.manual_seed(2)
    blk = ResBlock(8, 16, 1.0, 0.8, 15, strided=True)
    s, q = torch.rand(30, 3), torch.rand(7, 3)
    nbr = torch.full((7, 4), 30)
    nbr[:, 0] = torch.arange(7)
    out = blk(q, s, torch.randn(30, 8), nbr)
    assert out.shape == (7, 16) and torch.isfinite(out).all()


def test_backbone_shapes_and_gradients():
    rng = np.random.default_rng(3)
    cfg = ModelConfig()
    fine, dense = cloud_levels(box_surface(rng, 5000), 0.1)
    feats = rng.random((len(dense), 33)) * 10
    p = build_pyramid(fine, dense, feats, 0.1, cfg)
    torch.manual_seed(0)
    net = KPConvFPN(cfg)
    sp, de = net(p.tensors())
    assert sp.shape == (len(p.superpoints), cfg.d_model)
    assert de.shape == (len(p.dense), cfg.dense_dim)
    (sp.sum() + de.sum()).backward()
    assert all(par.grad is not None for par in net.parameters())
