"""The Transformer denoiser (engine.diffusion.denoiser): shapes, gauge token, set equivariance, padding."""

from __future__ import annotations

import torch

from engine.diffusion.denoiser import DenoiserConfig, PoseDenoiser, count_parameters, sinusoidal

CFG = DenoiserConfig(feature_dim=10, d_model=32, layers=2, heads=4, ffn=64, time_dim=16)


def _net(seed: int = 0) -> PoseDenoiser:
    torch.manual_seed(seed)
    net = PoseDenoiser(CFG)
    # a non-trivial output layer (it is zero-initialised for training)
    torch.nn.init.normal_(net.out.weight, std=0.5)
    return net.eval()


def _inputs(B: int = 2, N: int = 5, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    y = torch.randn(B, N, 9, generator=g)
    f = torch.randn(B, N, CFG.feature_dim, generator=g)
    ref = torch.zeros(B, N, dtype=torch.bool)
    ref[:, 0] = True
    sigma = torch.tensor([0.05, 0.5])[:B]
    return y, sigma, f, ref


def test_shapes_and_reference_passthrough():
    net = _net()
    y, sigma, f, ref = _inputs()
    out = net(y, sigma, f, ref)
    assert out.shape == y.shape and torch.isfinite(out).all()
    torch.testing.assert_close(out[:, 0], y[:, 0], rtol=0, atol=0)
    assert not torch.allclose(out[:, 1:], y[:, 1:])


def test_permutation_equivariance():
    net = _net()
    y, sigma, f, ref = _inputs()
    perm = torch.tensor([3, 0, 4, 1, 2])
    out = net(y, sigma, f, ref)
    out_p = net(y[:, perm], sigma, f[:, perm], ref[:, perm])
    torch.testing.assert_close(out_p, out[:, perm], rtol=1e-5, atol=1e-5)


def test_padding_does_not_change_real_tokens():
    net = _net()
    y, sigma, f, ref = _inputs(B=1)
    out = net(y, sigma, f, ref)
    yp = torch.cat([y, torch.randn(1, 2, 9)], 1)
    fp = torch.cat([f, torch.randn(1, 2, CFG.feature_dim)], 1)
    rp = torch.cat([ref, torch.zeros(1, 2, dtype=torch.bool)], 1)
    pad = torch.zeros(1, 7, dtype=torch.bool)
    pad[0, 5:] = True
    outp = net(yp, sigma, fp, rp, pad)
    torch.testing.assert_close(outp[:, :5], out, rtol=1e-5, atol=1e-5)


def test_small_noise_output_stays_close_to_the_input():
    """Preconditioning: D(y, sigma) -> y as sigma -> 0, whatever the network computes."""
    net = _net()
    y, _, f, ref = _inputs(B=1)
    out = net(y, torch.tensor([1e-6]), f, ref)
    torch.testing.assert_close(out, y, rtol=0, atol=1e-4)


def test_config_round_trip_and_parameter_count():
    assert DenoiserConfig.from_dict(CFG.to_dict()) == CFG
    assert 10_000 < count_parameters(PoseDenoiser(CFG)) < 100_000
    assert sinusoidal(torch.tensor([0.1, 2.0]), 16).shape == (2, 16)


def test_a_few_steps_fit_a_fixed_batch():
    """The features carry the clean poses here, so the denoiser can learn to recover them."""
    torch.manual_seed(0)
    net = PoseDenoiser(CFG)
    g = torch.Generator().manual_seed(2)
    x0 = torch.randn(4, 5, 9, generator=g)
    f = torch.cat([x0, torch.zeros(4, 5, 1)], -1)
    ref = torch.zeros(4, 5, dtype=torch.bool)
    ref[:, 0] = True
    sigma = torch.tensor([0.3, 0.5, 1.0, 2.0])
    y = x0 + sigma[:, None, None] * torch.randn(4, 5, 9, generator=g) * (~ref)[..., None]
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(80):
        err = ((net(y, sigma, f, ref) - x0)[:, 1:] ** 2).mean((1, 2))
        loss = (net.loss_weight(sigma) * err).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.3 * losses[0]
