"""iCEM, the improved cross-entropy method (Pinneri et al. 2020, "Sample-efficient CEM for real-time
planning").

What it adds to CEM: samples are coloured noise over the horizon (power spectrum 1/f^beta: beta 0 is
white, 2 is smooth, "red"); the population shrinks by a factor `decay` every iteration (never below
2 x elites); a fraction `keep_elites` of the elites is carried into the next iteration, and, shifted
by one step, into the first iteration of the next plan; the mean itself is evaluated in the last
iteration; the plan is the best sequence seen, not the mean. The next plan starts from the mean
shifted by one step, with the std reset to init_std. Samples are clipped to [-1, 1].
"""

from __future__ import annotations

import math
from collections.abc import Generator
from typing import Annotated

import numpy as np
import torch
from torch import Tensor

from planners.base import SamplingConfig, SamplingPlanner, drive, shift
from testbed.config import FRACTION, above, at_least, below, between, config_class
from testbed.protocols import TrajectoryCost


@config_class
class ICEMConfig(SamplingConfig):
    """iCEM; defaults follow the paper's (population 500 decaying by 1.25, 10% elites kept 30%)."""

    elites: Annotated[int, between(1, 100_000)] = 50
    """cheapest samples the Gaussian is refitted to, at most population"""
    alpha: Annotated[float, below(0, 1)] = 0.1
    """smoothing: new = alpha * old + (1 - alpha) * elite statistic, for mean and std"""
    init_std: Annotated[float, above(0)] = 0.5
    """std each plan starts from"""
    beta: Annotated[float, at_least(0)] = 2.0
    """exponent of the coloured noise over the horizon: 0 white, 1 pink, 2 red (smoother)"""
    decay: Annotated[float, at_least(1)] = 1.25
    """population of iteration i: max(population / decay**i, 2 * elites)"""
    keep_elites: Annotated[float, FRACTION] = 0.3
    """fraction of the elites carried to the next iteration and (shifted) to the next plan"""

    def __post_init__(self) -> None:
        if self.elites > self.population:
            raise ValueError(f"elites must be between 1 and population ({self.population}), got {self.elites}")


def coloured_scales(horizon: int, beta: float) -> tuple[Tensor, Tensor]:
    """Amplitudes of the real and imaginary parts of the rfft bins, (F,) each with F = H // 2 + 1,
    normalised so the inverse transform has unit variance at every step.

    The power spectrum is 1/f^beta with f cut off below 1/H; the DC bin (and, for even H, the Nyquist
    bin) are real, with twice the variance, which makes beta = 0 exactly white noise.
    """
    f = torch.fft.rfftfreq(horizon, dtype=torch.float64)
    f[f < 1.0 / horizon] = 1.0 / horizon
    s = f ** (-beta / 2.0)
    edge = [0, -1] if horizon % 2 == 0 and horizon > 1 else [0]  # DC and Nyquist: real bins
    real, imag = s.clone(), s.clone()
    real[edge] *= math.sqrt(2.0)
    imag[edge] = 0.0
    mid = torch.ones_like(s, dtype=torch.bool)
    mid[edge] = False
    # x_t = (X_0 + 2 sum_mid Re(X_k e^{i w_k t}) + X_nyq (-1)^t) / H, so its variance is this / H^2
    var = (real[~mid] ** 2).sum() + 4.0 * (s[mid] ** 2).sum()
    sigma = var.sqrt() / horizon
    return (real / sigma).float(), (imag / sigma).float()


def coloured_noise(n: int, act_dim: int, scales: tuple[Tensor, Tensor], horizon: int,
                   generator: torch.Generator) -> Tensor:
    """n sequences of unit-variance coloured Gaussian noise, independent per action dim: (n, H, A)."""
    real, imag = scales
    f = real.shape[0]
    re = torch.randn(n, act_dim, f, generator=generator) * real
    im = torch.randn(n, act_dim, f, generator=generator) * imag
    return torch.fft.irfft(torch.complex(re, im), n=horizon, dim=-1).transpose(1, 2)


class ICEM(SamplingPlanner):
    """plan(cost) -> (H, A): the cheapest sequence evaluated during this plan."""

    def __init__(self, cfg: ICEMConfig, act_dim: int, seed: int = 0) -> None:
        super().__init__(cfg, act_dim, seed)
        self.cfg: ICEMConfig = cfg
        self._scales = coloured_scales(cfg.horizon, cfg.beta)
        self.n_keep = int(cfg.keep_elites * cfg.elites)
        self._elites: Tensor | None = None  # (K, H, A) of the last plan, cheapest first
        self._proposals: Tensor | None = None  # (M, H, A) to evaluate in the next plan's first iteration

    def propose(self, seqs: Tensor) -> None:
        """Sequences (M, H, A) from elsewhere (e.g. a policy rolled out in the model) to be scored beside
        the samples of the next plan's first iteration (TD-MPC / LOOP warm starts)."""
        if seqs.ndim != 3 or tuple(seqs.shape[1:]) != self.shape:
            raise ValueError(f"proposals must be (M, {self.shape[0]}, {self.shape[1]}), got {tuple(seqs.shape)}")
        self._proposals = seqs.float().clamp(-1.0, 1.0)

    def populations(self) -> list[int]:
        """Fresh samples drawn in each iteration (kept elites and the mean come on top)."""
        c = self.cfg
        return [max(int(c.population / c.decay**i), 2 * c.elites) for i in range(c.iterations)]

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._elites = None
        self._proposals = None

    def carried_elites(self) -> Tensor | None:
        """(n_keep, H, A): the last plan's best elites shifted by one step, evaluated first next plan."""
        if self._elites is None or self.n_keep == 0:
            return None
        return shift(self._elites[: self.n_keep], self.cfg.shift_fill)

    def plan(self, cost: TrajectoryCost) -> np.ndarray:
        return drive(self.steps(), cost)

    @torch.no_grad()
    def steps(self) -> Generator[Tensor, Tensor, np.ndarray]:
        """The plan as a generator: yields each iteration's samples (N, H, A), is sent their costs (N,), and
        returns the plan (H, A), so several planners can share one cost call (planners.base.plan_together)."""
        cfg = self.cfg
        mean = self.initial_mean()
        std = torch.full_like(mean, cfg.init_std)
        kept = self.carried_elites()
        best, best_cost = mean, float("inf")
        sizes = self.populations()
        for i, n in enumerate(sizes):
            noise = coloured_noise(n, self.act_dim, self._scales, cfg.horizon, self.generator)
            parts = [torch.addcmul(mean, std, noise).clamp_(-1.0, 1.0)]
            if kept is not None:
                parts.append(kept)
            if i == 0 and self._proposals is not None:
                parts.append(self._proposals)
                self._proposals = None
            if i == len(sizes) - 1:
                parts.append(mean[None])
            samples = torch.cat(parts)
            costs = yield samples
            order = torch.topk(costs, cfg.elites, largest=False, sorted=True).indices
            elites = samples[order]
            if costs[order[0]].item() < best_cost:
                best, best_cost = elites[0], costs[order[0]].item()
            new_std, new_mean = torch.std_mean(elites, dim=0, correction=0)
            mean = cfg.alpha * mean + (1.0 - cfg.alpha) * new_mean
            std = cfg.alpha * std + (1.0 - cfg.alpha) * new_std
            kept = elites[: self.n_keep] if self.n_keep else None
        self._warm, self._elites = mean, elites
        return self._out(best)
