"""The cross-entropy method over action sequences, as PETS uses it (Chua et al. 2018).

Per iteration: sample a Gaussian around the mean, keep the `elites` cheapest, refit mean and std to
them (smoothed by alpha). With `truncated`, the std is capped at half the distance to the nearer
action bound and samples are drawn from a normal truncated at two std, so every sample is inside
[-1, 1] without clipping (PETS' truncated-normal version). The plan is the final mean; the next plan
starts from it shifted by one step, with the std reset to init_std.
"""

from __future__ import annotations

import math
from typing import Annotated

import numpy as np
import torch

from planners.base import SamplingConfig, SamplingPlanner, evaluate
from testbed.config import above, below, between, config_class
from testbed.protocols import TrajectoryCost

_EDGE = math.erf(2.0 / math.sqrt(2.0))  # sqrt(2) erfinv(u) for u uniform in +-_EDGE: a normal truncated at +-2


@config_class
class CEMConfig(SamplingConfig):
    """CEM with PETS' defaults (population 500, 50 elites, 5 iterations, alpha 0.1)."""

    elites: Annotated[int, between(1, 100_000)] = 50
    """cheapest samples the Gaussian is refitted to, at most population"""
    alpha: Annotated[float, below(0, 1)] = 0.1
    """smoothing: new = alpha * old + (1 - alpha) * elite statistic, for mean and std"""
    init_std: Annotated[float, above(0)] = 0.5
    """std each plan starts from (0.5 = a quarter of the action range, as PETS)"""
    truncated: bool = True
    """cap the std by the bounds and sample a 2-std truncated normal (PETS); else a clipped Gaussian.
    The cap shrinks the std as the mean nears a bound, so optima within ~0.1 of a bound can stall short
    of it (measured on a quadratic: target 0.87 reached 0.78); the clipped Gaussian does not stall"""

    def __post_init__(self) -> None:
        if self.elites > self.population:
            raise ValueError(f"elites must be between 1 and population ({self.population}), got {self.elites}")


class CEM(SamplingPlanner):
    """plan(cost) -> (H, A): the mean of the refitted Gaussian after `iterations` rounds."""

    def __init__(self, cfg: CEMConfig, act_dim: int, seed: int = 0) -> None:
        super().__init__(cfg, act_dim, seed)
        self.cfg: CEMConfig = cfg
        self._z = torch.empty(cfg.population, cfg.horizon, act_dim)
        self._samples = torch.empty_like(self._z)

    def _noise(self) -> torch.Tensor:
        """(P, H, A) standard (or 2-std truncated) normal draws, in the reused buffer."""
        if not self.cfg.truncated:
            return self._z.normal_(generator=self.generator)
        return self._z.uniform_(-_EDGE, _EDGE, generator=self.generator).erfinv_().mul_(math.sqrt(2.0))

    @torch.no_grad()
    def plan(self, cost: TrajectoryCost) -> np.ndarray:
        cfg = self.cfg
        mean = self.initial_mean()
        std = torch.full_like(mean, cfg.init_std)
        for _ in range(cfg.iterations):
            s = torch.minimum(std, (1.0 - mean.abs()) / 2.0) if cfg.truncated else std
            samples = torch.addcmul(mean, s, self._noise(), out=self._samples).clamp_(-1.0, 1.0)
            costs = evaluate(cost, samples)
            elite = samples[torch.topk(costs, cfg.elites, largest=False, sorted=False).indices]
            new_std, new_mean = torch.std_mean(elite, dim=0, correction=0)
            mean = cfg.alpha * mean + (1.0 - cfg.alpha) * new_mean
            std = cfg.alpha * std + (1.0 - cfg.alpha) * new_std
        self._warm = mean
        return self._out(mean)
