"""What every sampling planner shares: the common config fields, warm-start shifting, seeded noise.

Shapes: P population, H horizon, A action size. Action sequences live in [-1, 1]; the cost closure
(testbed.protocols.TrajectoryCost) maps (P, H, A) to (P,) costs, lower is better, and averages over
model particles itself. Planners keep their tensors float32 on the CPU and run under torch.no_grad.
The (P, H, A) tensor handed to the cost is a buffer the planner reuses: clone it to keep it.
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from typing import Annotated

import numpy as np
import torch
from torch import Tensor

from testbed.config import between, config_class, one_of
from testbed.protocols import TrajectoryCost

SHIFT_FILLS = ("zero", "repeat")


@config_class
class SamplingConfig:
    """Fields shared by the sampling planners (random, cem, icem, mppi)."""

    horizon: Annotated[int, between(1, 1_000)] = 15
    """planning horizon H, in env steps"""
    population: Annotated[int, between(1, 100_000)] = 500
    """action sequences sampled per iteration"""
    iterations: Annotated[int, between(1, 10_000)] = 5
    """optimisation iterations per plan"""
    shift_fill: Annotated[str, one_of(*SHIFT_FILLS)] = "zero"
    """warm start: the step appended after shifting the last plan by one: zero (the action range's
    centre, as in PETS and iCEM) or repeat (a copy of the last step)"""


def shift(seq: Tensor, fill: str) -> Tensor:
    """The sequence advanced by one step, the freed last step zero or a copy of the old last step.

    seq (..., H, A) -> new (..., H, A).
    """
    last = seq[..., -1:, :] if fill == "repeat" else torch.zeros_like(seq[..., -1:, :])
    return torch.cat([seq[..., 1:, :], last], dim=-2)


def evaluate(cost: TrajectoryCost, samples: Tensor) -> Tensor:
    """cost(samples) checked to be (P,); NaN or +inf become the largest float, so they rank last."""
    costs = cost(samples)
    if costs.shape != samples.shape[:1]:
        raise ValueError(f"the cost returned shape {tuple(costs.shape)}; expected ({samples.shape[0]},)")
    big = torch.finfo(costs.dtype).max
    return torch.nan_to_num(costs.float(), nan=big, posinf=big)


PlanSteps = Generator[Tensor, Tensor, np.ndarray]
"""A plan as a generator (ICEM.steps): yields samples (N, H, A), is sent their costs (N,), returns (H, A)."""


@torch.no_grad()
def drive(steps: PlanSteps, cost: TrajectoryCost) -> np.ndarray:
    """Run one planner's steps to the end against `cost`: the plan (H, A)."""
    samples = next(steps)
    while True:
        try:
            samples = steps.send(evaluate(cost, samples))
        except StopIteration as done:
            return done.value


@torch.no_grad()
def plan_together(steps: list[PlanSteps], cost: Callable[[Tensor, Tensor], Tensor]) -> np.ndarray:
    """The plans of E planners whose iterations go in lockstep, each iteration's samples of all of them
    scored in one call cost(samples (N, H, A), env (N,) int) -> (N,), env[n] the planner sample n came
    from (world_models.cost.make_batched_cost). -> plans (E, H, A)."""
    plans: list[np.ndarray | None] = [None] * len(steps)
    pending = {e: next(s) for e, s in enumerate(steps)}
    while pending:
        order = list(pending)
        sizes = [len(pending[e]) for e in order]
        samples = torch.cat([pending[e] for e in order])
        env = torch.repeat_interleave(torch.tensor(order), torch.tensor(sizes))
        costs = evaluate(lambda x, env=env: cost(x, env), samples).split(sizes)
        for e, c in zip(order, costs):
            try:
                pending[e] = steps[e].send(c)
            except StopIteration as done:
                plans[e] = done.value
                del pending[e]
    return np.stack(plans)


class SamplingPlanner:
    """State common to the sampling planners: the config, the action size, a seeded generator and
    the warm start. A subclass keeps in `_warm` the (H, A) sequence the next plan should start from
    (before shifting), or None after `reset`."""

    failures = 0
    """plans that fell back to an earlier one (a solver that did not converge): a sampling plan always stands"""

    def __init__(self, cfg: SamplingConfig, act_dim: int, seed: int = 0) -> None:
        if act_dim < 1:
            raise ValueError(f"act_dim must be >= 1, not {act_dim}")
        self.cfg = cfg
        self.act_dim = act_dim
        self.generator = torch.Generator().manual_seed(seed)
        self._warm: Tensor | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """(H, A) of a plan."""
        return self.cfg.horizon, self.act_dim

    def reset(self, seed: int | None = None) -> None:
        """Forget the warm start (call at an episode start); reseed the generator when seed is given."""
        self._warm = None
        if seed is not None:
            self.generator.manual_seed(seed)

    def initial_mean(self) -> Tensor:
        """(H, A): where the next plan starts: the last plan's sequence shifted by one step, or zeros."""
        if self._warm is None:
            return torch.zeros(self.shape)
        return shift(self._warm, self.cfg.shift_fill)

    @staticmethod
    def _out(seq: Tensor) -> np.ndarray:
        return seq.clamp(-1.0, 1.0).numpy().astype(np.float32, copy=True)
