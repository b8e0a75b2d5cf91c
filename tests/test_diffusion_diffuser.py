"""Noise schedule, forward noising and the reverse loop (engine.diffusion.diffuser)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from engine.core.errors import ConfigError
from engine.diffusion.diffuser import NoiseSchedule, ScheduleConfig, refine


def test_schedule_is_log_linear_and_variance_preserving():
    s = NoiseSchedule(ScheduleConfig(steps=100, sigma_min=1e-3, sigma_max=1.0))
    assert s.sigma[0] == 0 and s.abar[0] == 1
    np.testing.assert_allclose(float(s.sigma[1]), 1e-3)
    np.testing.assert_allclose(float(s.sigma[100]), 1.0)
    r = (s.sigma[2:] / s.sigma[1:-1]).numpy()
    np.testing.assert_allclose(r, r[0])
    assert (s.beta[1:] > 0).all() and (s.beta < 1).all()
    np.testing.assert_allclose(torch.cumprod(s.alpha, 0).numpy(), s.abar.numpy(), rtol=1e-12)


def test_q_sample_statistics():
    s = NoiseSchedule()
    x0 = torch.zeros(20000, 9, dtype=torch.float64) + 0.3
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    for t in (1, 40, 100):
        xt = s.q_sample(x0, t, noise)
        y = xt / s.abar[t].sqrt()
        np.testing.assert_allclose(float((y - x0).std()), float(s.sigma[t]), rtol=0.02)
    # per-set steps
    xt = s.q_sample(x0[:2], torch.tensor([1, 100]), noise[:2])
    assert xt.shape == (2, 9)


def test_posterior_of_a_clean_point_is_the_clean_point():
    s = NoiseSchedule()
    x0 = torch.randn(4, 9, dtype=torch.float64)
    for t in (2, 30, 100):
        mean, var = s.posterior(x0, s.abar[t].sqrt() * x0, t)
        torch.testing.assert_close(mean, s.abar[t - 1].sqrt() * x0)
        assert 0 < var < float(s.beta[t])


def _setup(N: int = 6):
    g = torch.Generator().manual_seed(3)
    x_true = torch.randn(N, 9, generator=g, dtype=torch.float64)
    return NoiseSchedule(), x_true


def test_oracle_denoiser_recovers_the_truth_and_keeps_the_reference():
    s, x_true = _setup()
    start = x_true + 0.01
    start[2] = x_true[2]
    out, trace = refine(s, lambda y, sig: x_true.clone(), start, 2, 40, torch.Generator().manual_seed(0))
    torch.testing.assert_close(out, x_true)
    assert trace.steps == list(range(40, 0, -1))
    assert all(np.isnan(trace.losses))


def test_reference_row_never_changes_and_ancestral_sampling_is_seeded():
    s, x_true = _setup()

    def identity(y, sig):
        return y.clone()

    a, _ = refine(s, identity, x_true, 0, 50, torch.Generator().manual_seed(7), eta=1.0)
    b, _ = refine(s, identity, x_true, 0, 50, torch.Generator().manual_seed(7), eta=1.0)
    c, _ = refine(s, identity, x_true, 0, 50, torch.Generator().manual_seed(8), eta=1.0)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a, c)
    torch.testing.assert_close(a[0], x_true[0], rtol=0, atol=0)
    # an identity denoiser leaves noise of the order of the start level
    assert float((a - x_true)[1:].std()) < 5 * float(s.sigma[50])


def test_guidance_runs_from_the_chosen_step():
    s, x_true = _setup()
    calls = []

    def guide(x, sig):
        calls.append(sig)
        return x

    refine(s, lambda y, sig: y.clone(), x_true, 0, 30, torch.Generator().manual_seed(0), guide=guide,
           guidance_from=10, loss=lambda x: 0.0)
    assert len(calls) == 10 and calls[0] == pytest.approx(float(s.sigma[10]))


def test_start_step_must_be_in_the_schedule():
    s, x_true = _setup()
    with pytest.raises(ConfigError):
        refine(s, lambda y, sig: y, x_true, 0, 0, torch.Generator())
    with pytest.raises(ConfigError):
        refine(s, lambda y, sig: y, x_true, 0, 101, torch.Generator())
    with pytest.raises(ConfigError):
        NoiseSchedule(ScheduleConfig(steps=10, sigma_min=1.0, sigma_max=0.5))


def test_ddim_step_eta_one_is_the_ddpm_posterior_and_eta_zero_is_deterministic():
    s = NoiseSchedule()
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(1, 9, generator=g, dtype=torch.float64)
    x_t = s.q_sample(x0, 30, torch.randn(1, 9, generator=g, dtype=torch.float64))
    x0_hat = x0 + 0.01
    mean, var = s.posterior(x0_hat, x_t, 30)
    draws = torch.stack([s.ddim_step(x0_hat, x_t, 30, 1.0, g) for _ in range(4000)])
    np.testing.assert_allclose(draws.mean(0).numpy(), mean.numpy(), atol=4 * var**0.5 / 60)
    np.testing.assert_allclose(float(draws.var(0).mean()), var, rtol=0.1)
    a = s.ddim_step(x0_hat, x_t, 30, 0.0, torch.Generator().manual_seed(1))
    b = s.ddim_step(x0_hat, x_t, 30, 0.0, torch.Generator().manual_seed(2))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    # eta = 0 keeps the implied noise: x_{t-1} / sqrt(abar_{t-1}) - x0_hat = sigma_{t-1} / sigma_t (x_t / sqrt(abar_t) - x0_hat)
    lhs = a / s.abar[29].sqrt() - x0_hat
    rhs = (s.sigma[29] / s.sigma[30]) * (x_t / s.abar[30].sqrt() - x0_hat)
    torch.testing.assert_close(lhs, rhs)


def test_deterministic_path_with_an_oracle_ends_at_the_truth():
    s, x_true = _setup()
    x_start = x_true + 0.05
    out, _ = refine(s, lambda y, sig: x_true.clone(), x_start, 0, 60, torch.Generator().manual_seed(0), eta=0.0)
    torch.testing.assert_close(out[1:], x_true[1:])
    torch.testing.assert_close(out[0], x_start[0], rtol=0, atol=0)  # the reference (gauge) row never moves
