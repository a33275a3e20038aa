"""Model-predictive path integral control (Williams et al. 2017), the information-theoretic update.

Per iteration: perturb the mean with Gaussian noise (std `noise_std`), clip to [-1, 1], weight each
sample by exp(-(cost - min cost) / lam) and move the mean to the weighted average, smoothed by
alpha. lam is in cost units: small lam approaches "take the best sample", large lam the plain
average. The plan is the mean; the next plan starts from it shifted by one step.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
import torch

from planners.base import SamplingConfig, SamplingPlanner, evaluate
from testbed.config import above, below, config_class
from testbed.protocols import TrajectoryCost


@config_class
class MPPIConfig(SamplingConfig):
    """MPPI: one importance-weighted update per iteration; warm-started across env steps."""

    iterations: int = 1
    """weighted updates per plan (1 is the classic receding-horizon MPPI)"""
    lam: Annotated[float, above(0)] = 1.0
    """temperature of the exponential weighting, in cost units"""
    noise_std: Annotated[float, above(0)] = 0.5
    """std of the Gaussian perturbations of the mean"""
    alpha: Annotated[float, below(0, 1)] = 0.0
    """smoothing: mean = alpha * old mean + (1 - alpha) * weighted average"""


class MPPI(SamplingPlanner):
    """plan(cost) -> (H, A): the weighted mean after `iterations` updates."""

    def __init__(self, cfg: MPPIConfig, act_dim: int, seed: int = 0) -> None:
        super().__init__(cfg, act_dim, seed)
        self.cfg: MPPIConfig = cfg
        self._samples = torch.empty(cfg.population, cfg.horizon, act_dim)

    @torch.no_grad()
    def plan(self, cost: TrajectoryCost) -> np.ndarray:
        cfg = self.cfg
        mean = self.initial_mean()
        for _ in range(cfg.iterations):
            noise = self._samples.normal_(0.0, cfg.noise_std, generator=self.generator)
            samples = noise.add_(mean).clamp_(-1.0, 1.0)
            costs = evaluate(cost, samples)
            w = torch.softmax(-(costs - costs.min()) / cfg.lam, dim=0)
            avg = torch.einsum("p,pha->ha", w, samples)
            mean = cfg.alpha * mean + (1.0 - cfg.alpha) * avg
        self._warm = mean
        return self._out(mean)
