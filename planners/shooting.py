"""Random shooting: sample uniform action sequences, keep the cheapest (Nagabandi et al. 2018).

Warm start: the previous best sequence, shifted by one step, is the first candidate of the next plan,
so a plan is never worse (under an unchanged cost) than the shifted last one.
"""

from __future__ import annotations

import numpy as np
import torch

from planners.base import SamplingConfig, SamplingPlanner, evaluate
from testbed.config import config_class
from testbed.protocols import TrajectoryCost


@config_class
class RandomConfig(SamplingConfig):
    """Random shooting: iterations x population uniform sequences per plan, the best one wins."""

    iterations: int = 1
    """batches of `population` uniform sequences per plan"""


class RandomShooting(SamplingPlanner):
    """plan(cost) -> (H, A): the cheapest of the sampled sequences (and the shifted previous best)."""

    def __init__(self, cfg: RandomConfig, act_dim: int, seed: int = 0) -> None:
        super().__init__(cfg, act_dim, seed)
        self._samples = torch.empty(cfg.population, cfg.horizon, act_dim)

    @torch.no_grad()
    def plan(self, cost: TrajectoryCost) -> np.ndarray:
        best, best_cost = None, float("inf")
        for i in range(self.cfg.iterations):
            samples = self._samples.uniform_(-1.0, 1.0, generator=self.generator)
            if i == 0 and self._warm is not None:
                samples[0] = self.initial_mean()
            costs = evaluate(cost, samples)
            c, j = torch.min(costs, 0)
            if best is None or c.item() < best_cost:
                best, best_cost = samples[j].clone(), c.item()
        self._warm = best
        return self._out(best)
