"""What the on-policy learners share (ppo, dapg): a Gaussian actor-critic, rollouts sampled from it, GAE.

x is the normalised (observation, desired goal) input (B, X); actions are (B, A), raw (before the collector's clip).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, Protocol

import numpy as np
import torch
from torch import nn

from agents.nets import ACTIVATIONS, mlp, one_thread
from testbed.collect import Collector
from testbed.types import Episodes, Obs


class NetShape(Protocol):
    """What ActorCritic reads from a config (PPOConfig, DAPGConfig)."""

    hidden: int
    layers: int
    init_log_std: float
    activation: str
    squash: bool


class ActorCritic(nn.Module):
    """Gaussian policy with a learned state-independent log std, and a value head. x (B, X)."""

    def __init__(self, inp: int, act_dim: int, cfg: NetShape) -> None:
        super().__init__()
        hidden = (cfg.hidden,) * cfg.layers
        self.pi = mlp(inp, act_dim, hidden, ACTIVATIONS[cfg.activation])
        self.v = mlp(inp, 1, hidden, ACTIVATIONS[cfg.activation])
        self.squash = cfg.squash
        self.log_std = nn.Parameter(torch.full((act_dim,), cfg.init_log_std))

    def dist(self, x: torch.Tensor) -> torch.distributions.Normal:
        mean = self.pi(x)
        return torch.distributions.Normal(torch.tanh(mean) if self.squash else mean, self.log_std.exp())

    def value(self, x: torch.Tensor) -> torch.Tensor:
        return self.v(x).squeeze(-1)

    def act(self, x: torch.Tensor, explore: bool, gen: torch.Generator) -> torch.Tensor:
        """Actions (B, A) at inputs x (B, X): drawn from N(mean, std) with gen (on the CPU) when exploring,
        else the mean; without gradients, on one torch thread (one env step's batch is small)."""
        with torch.no_grad(), one_thread():
            d = self.dist(x)
            if not explore:
                return d.mean
            return d.mean + d.stddev * torch.randn(d.mean.shape, generator=gen).to(x.device)


class OnPolicyBatch(NamedTuple):
    """Rollouts of a Gaussian policy: inputs x (N, T+1, X) (the last bootstraps), the raw sampled actions
    a (N, T, A) (before the collector's clip to [-1, 1]), rewards r (N, T), and the episodes themselves."""

    x: torch.Tensor
    a: torch.Tensor
    r: torch.Tensor
    episodes: list[Episodes]


def sample_rollouts(collector: Collector, net: ActorCritic, inputs: Callable[[Obs], torch.Tensor],
                    gen: torch.Generator, n_rollouts: int) -> OnPolicyBatch:
    """n_rollouts rollouts of every env, sampling a ~ N(mean, std) of net.dist(inputs(obs))."""
    xs, raw, eps = [], [], []
    for _ in range(n_rollouts):
        x_ep, a_ep = [], []

        def policy(o: Obs, x_ep: list = x_ep, a_ep: list = a_ep) -> np.ndarray:
            x = inputs(o)
            a = net.act(x, True, gen)
            x_ep.append(x)
            a_ep.append(a)
            return a.cpu().numpy()

        ep = collector.rollout(policy)
        x_ep.append(inputs({"observation": ep.obs[:, -1], "desired_goal": ep.desired[:, -1]}))
        xs.append(torch.stack(x_ep, 1))  # (B, T+1, X)
        raw.append(torch.stack(a_ep, 1))  # (B, T, A)
        eps.append(ep)
    x = torch.cat(xs)
    r = torch.from_numpy(np.concatenate([e.rewards for e in eps])).to(x.device)
    return OnPolicyBatch(x, torch.cat(raw), r, eps)


def gae(r: torch.Tensor, v: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """GAE advantages (N, T) of episodes truncated at T (no terminals): r (N, T), v (N, T+1), V(s_T) bootstraps."""
    adv = torch.zeros_like(r)
    running = torch.zeros_like(r[:, 0])
    for t in reversed(range(r.shape[1])):
        delta = r[:, t] + gamma * v[:, t + 1] - v[:, t]
        running = delta + gamma * lam * running
        adv[:, t] = running
    return adv
