"""Tests of engine.odin.diffusion: schedule, denoiser, deterministic DDIM sampling."""

from __future__ import annotations

import torch

from engine.odin.diffusion import CorrelationDenoiser, cosine_schedule


def test_cosine_schedule_decreases_from_one():
    a = cosine_schedule(50)
    assert a.shape == (51,)
    assert float(a[0]) == 1.0
    assert (a[1:] < a[:-1]).all()
    assert float(a[-1]) < 1e-3


def test_q_sample_mixes_signal_and_noise():
    den = CorrelationDenoiser(16, (4, 8, 8), steps=20)
    x0 = torch.ones(5, 6)
    eps = torch.zeros(5, 6)
    torch.testing.assert_close(den.q_sample(x0, torch.tensor(0), eps), x0)
    xk = den.q_sample(x0, torch.tensor(20), torch.ones(5, 6))
    a = den.abar[20]
    torch.testing.assert_close(xk, (a.sqrt() + (1 - a).sqrt()) * torch.ones(5, 6))


def test_denoiser_shapes_for_any_matrix_size_and_feature_update():
    torch.manual_seed(0)
    den = CorrelationDenoiser(16, (4, 8, 8), steps=20)
    for n, m in [(7, 13), (16, 16), (1, 3)]:
        x = torch.randn(n, m)
        fp, fq = torch.randn(n, 16), torch.randn(m, 16)
        logits, fp2, fq2 = den(x, torch.tensor(5), torch.rand(n, m), fp, fq)
        assert logits.shape == (n, m)
        assert fp2.shape == fp.shape and fq2.shape == fq.shape
        # the update MLP starts at zero: features pass through at initialisation
        torch.testing.assert_close(fp2, fp)


def test_sampling_is_deterministic_given_the_generator():
    torch.manual_seed(1)
    den = CorrelationDenoiser(16, (4, 8, 8), steps=20).eval()
    c = torch.rand(9, 11)
    fp, fq = torch.randn(9, 16), torch.randn(11, 16)
    a = den.sample(c, fp, fq, 3, 0.5, torch.Generator().manual_seed(7))[0]
    b = den.sample(c, fp, fq, 3, 0.5, torch.Generator().manual_seed(7))[0]
    c2 = den.sample(c, fp, fq, 3, 0.5, torch.Generator().manual_seed(8))[0]
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c2)
    assert ((a >= 0) & (a <= 1)).all()


def test_denoiser_learns_a_toy_denoising_task():
    torch.manual_seed(2)
    den = CorrelationDenoiser(8, (4, 8, 8), steps=10)
    opt = torch.optim.Adam(den.parameters(), 3e-3)
    target = torch.eye(12)
    fp, fq = torch.randn(12, 8), torch.randn(12, 8)
    losses = []
    for _ in range(60):
        k = torch.randint(1, 11, ())
        xk = den.q_sample(2 * target - 1, k, torch.randn(12, 12))
        logits, _, _ = den(xk, k, target * 0.5 + 0.25 * torch.rand(12, 12), fp, fq)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert sum(losses[-10:]) < 0.5 * sum(losses[:10])
