"""The diffuser: noise schedule, forward noising and the (guided) reverse sampling loop.

Forward process (DDPM, variance preserving) over ``T`` steps::

    x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps,        eps ~ N(0, I),   t = 1..T

with ``abar_t = 1 / (1 + sigma_t^2)``, i.e. ``x_t / sqrt(abar_t) = x_0 + sigma_t eps``. The noise levels
``sigma_t`` are log-linear from ``sigma_min`` to ``sigma_max``: the refinement works at small noise (a few
tenths of a degree to a few degrees), where a linear-beta schedule spends almost no steps.

Reverse step ``t -> t-1`` (DDIM, Song et al. ICLR 2021, with stochasticity ``eta``): the denoiser's estimate
``x0_hat = D(x_t, t, psi)``, steered by the guidance (from ``guidance_from`` on,
:mod:`engine.diffusion.guidance`), and the noise it implies ``eps_hat = (x_t - sqrt(abar_t) x0_hat) /
sqrt(1 - abar_t)`` give::

    x_{t-1} = sqrt(abar_{t-1}) x0_hat + sqrt(1 - abar_{t-1} - c_t^2) eps_hat + c_t z,
    c_t = eta sqrt((1 - abar_{t-1}) / (1 - abar_t)) sqrt(1 - abar_t / abar_{t-1})

``eta = 1`` is ancestral DDPM sampling (the posterior ``q(x_{t-1} | x_t, x0_hat)``, fresh noise every step: a
sample), ``eta = 0`` the deterministic DDIM path (the start noise decays step by step: a refinement that
settles where the guidance and the denoiser agree). The last step returns ``x0_hat`` itself.

Gauge: poses are relative to the reference scan, whose encoding is the identity and is never noised.
Refinement: sampling starts from the given poses noised to ``start_step`` (seeded), not from pure noise.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import torch

from engine.core.config import dataclass_from_dict
from engine.core.errors import ConfigError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ScheduleConfig:
    """The noise schedule (saved with the weights)."""

    steps: int = 100
    sigma_min: float = 2e-3
    sigma_max: float = 2.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ScheduleConfig:
        return dataclass_from_dict(cls, data, "schedule")


class NoiseSchedule:
    """Discrete schedule: ``sigma[t]``, ``abar[t]``, ``beta[t]`` for ``t = 0..T`` (``t = 0`` is clean)."""

    def __init__(self, config: ScheduleConfig | None = None):
        self.config = c = config or ScheduleConfig()
        if c.steps < 2 or not 0 < c.sigma_min < c.sigma_max:
            raise ConfigError(f"invalid noise schedule {c}")
        T = c.steps
        k = torch.arange(T, dtype=torch.float64) / (T - 1)
        s = c.sigma_min * (c.sigma_max / c.sigma_min) ** k
        self.sigma = torch.cat([torch.zeros(1, dtype=torch.float64), s])
        self.abar = 1.0 / (1.0 + self.sigma**2)
        self.alpha = torch.ones_like(self.abar)
        self.alpha[1:] = self.abar[1:] / self.abar[:-1]
        self.beta = 1.0 - self.alpha

    @property
    def steps(self) -> int:
        return self.config.steps

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor | int, noise: torch.Tensor) -> torch.Tensor:
        """Forward noising ``x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise`` (``t`` per set or one step)."""
        a = self._at(self.abar, t, x0)
        return torch.sqrt(a) * x0 + torch.sqrt(1.0 - a) * noise

    def posterior(self, x0_hat: torch.Tensor, x_t: torch.Tensor, t: int) -> tuple[torch.Tensor, float]:
        """Mean and variance of ``q(x_{t-1} | x_t, x_0 = x0_hat)`` for ``t >= 1``."""
        ab, ab1 = float(self.abar[t]), float(self.abar[t - 1])
        al, be = float(self.alpha[t]), float(self.beta[t])
        c0 = ab1**0.5 * be / (1.0 - ab)
        ct = al**0.5 * (1.0 - ab1) / (1.0 - ab)
        var = be * (1.0 - ab1) / (1.0 - ab)
        return c0 * x0_hat + ct * x_t, var

    def ddim_step(self, x0_hat: torch.Tensor, x_t: torch.Tensor, t: int, eta: float,
                  generator: torch.Generator | None = None) -> torch.Tensor:
        """``x_{t-1}`` from ``x_t`` and the estimate ``x0_hat`` (see the module docstring); ``t >= 1``.

        ``eta = 1`` draws from the DDPM posterior :meth:`posterior`; ``eta = 0`` is deterministic.
        """
        ab, ab1 = float(self.abar[t]), float(self.abar[t - 1])
        eps = (x_t - ab**0.5 * x0_hat) / (1.0 - ab) ** 0.5
        c = eta * ((1.0 - ab1) / (1.0 - ab)) ** 0.5 * (1.0 - ab / ab1) ** 0.5
        out = ab1**0.5 * x0_hat + max(1.0 - ab1 - c * c, 0.0) ** 0.5 * eps
        if c > 0:
            z = torch.randn(x_t.shape, generator=generator, dtype=torch.float64).to(x_t.dtype)
            out = out + c * z
        return out

    @staticmethod
    def _at(v: torch.Tensor, t: torch.Tensor | int, x: torch.Tensor) -> torch.Tensor:
        if isinstance(t, int):
            return v[t].to(x.dtype)
        return v[t].to(x.dtype).reshape(-1, *([1] * (x.dim() - 1)))


#: the denoiser as the sampler calls it: (y = x_t / sqrt(abar_t), sigma_t) -> x0_hat, for one set
Denoise = Callable[[torch.Tensor, float], torch.Tensor]
#: the guidance as the sampler calls it: (x0_hat, sigma_t) -> steered x0_hat
Guide = Callable[[torch.Tensor, float], torch.Tensor]


@dataclass
class SampleTrace:
    """What happened during sampling (for the stage's result)."""

    steps: list[int]
    sigmas: list[float]
    #: the guidance loss after each step's guidance (NaN where no guidance ran)
    losses: list[float]


def refine(
    schedule: NoiseSchedule,
    denoise: Denoise,
    x_start: torch.Tensor,
    ref: int,
    start_step: int,
    generator: torch.Generator,
    guide: Guide | None = None,
    guidance_from: int | None = None,
    loss: Callable[[torch.Tensor], float] | None = None,
    check: Callable[[], None] | None = None,
    eta: float = 0.0,
) -> tuple[torch.Tensor, SampleTrace]:
    """Noise ``x_start`` to ``start_step`` and run the reverse process down to 0.

    Parameters
    ----------
    schedule:
        The noise schedule.
    denoise:
        ``(y, sigma) -> x0_hat`` for the ``(N, 9)`` set (the reference row must come back unchanged).
    x_start:
        ``(N, 9)`` float64 encodings of the poses to refine (relative to the reference).
    ref:
        Row of the reference scan (kept at its value, never noised).
    start_step:
        Step the start is noised to (``1..T``).
    generator:
        Seeded generator of all the noise (the result is a deterministic function of it).
    guide:
        ``(x0_hat, sigma) -> x0_hat`` steering by the edge loss, or None.
    guidance_from:
        Apply ``guide`` at steps ``t <= guidance_from`` (default: every step).
    loss:
        Optional ``x0 -> loss`` recorded in the trace.
    check:
        Called once per step (cancellation).
    eta:
        Stochasticity of the reverse steps (0: deterministic DDIM, 1: ancestral DDPM).

    Returns
    -------
    tuple
        The ``(N, 9)`` refined encodings and the :class:`SampleTrace`.
    """
    T = schedule.steps
    if not 1 <= start_step <= T:
        raise ConfigError(f"start_step must be in [1, {T}], got {start_step}")
    g_from = start_step if guidance_from is None else int(guidance_from)
    x_ref = x_start[ref].clone()
    keep = torch.ones(x_start.shape[0], 1, dtype=x_start.dtype)
    keep[ref] = 0.0
    noise = torch.randn(x_start.shape, generator=generator, dtype=torch.float64).to(x_start.dtype)
    x_t = schedule.q_sample(x_start, start_step, noise * keep)
    x_t[ref] = x_ref * float(schedule.abar[start_step]) ** 0.5
    trace = SampleTrace([], [], [])
    x0_hat = x_start
    for t in range(start_step, 0, -1):
        if check is not None:
            check()
        sig = float(schedule.sigma[t])
        y = x_t / float(schedule.abar[t]) ** 0.5
        y[ref] = x_ref
        x0_hat = denoise(y, sig)
        x0_hat[ref] = x_ref
        guided = guide is not None and t <= g_from
        if guided:
            assert guide is not None
            x0_hat = guide(x0_hat, sig)
            x0_hat[ref] = x_ref
        trace.steps.append(t)
        trace.sigmas.append(sig)
        trace.losses.append(loss(x0_hat) if (loss is not None and guided) else float("nan"))
        if t > 1:
            x_t = schedule.ddim_step(x0_hat, x_t, t, eta, generator)
            x_t[ref] = x_ref * float(schedule.abar[t - 1]) ** 0.5
    return x0_hat, trace
