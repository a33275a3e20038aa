"""PPO for goal tasks: Gaussian policy on normalised (obs, goal), GAE, clipped surrogate.

Timeouts are truncations: the last step of every episode bootstraps from V(s_T).
An epoch has n_cycles x (rollouts_per_cycle rollouts of every env + update_epochs passes).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated, Any

import numpy as np
import torch
from torch import nn

from agents.nets import ACTIVATIONS, INIT_NORMS
from agents.onpolicy import ActorCritic, gae, sample_rollouts
from testbed.collect import Collector
from testbed.config import FRACTION, LAYERS, STEP_SIZE, UNITS, above, at_least, between, config_class, one_of
from testbed.errors import UserError
from testbed.normalizer import Normalizer
from testbed.tasks import Task
from testbed.types import Budget, EpochStats, Obs


@config_class
class PPOConfig:
    """Hyper-parameters of PPO."""

    n_cycles: Annotated[int, at_least(0, 100_000)] = 0
    """cycles per epoch; 0 = as many env steps per epoch as ddpg_her (2 on FetchReach, 10 elsewhere)"""
    rollouts_per_cycle: Annotated[int, between(1, 10_000)] = 5
    """rollouts of every env between updates (5 x 2 envs x 50 steps = 500 steps)"""
    update_epochs: Annotated[int, between(1, 10_000)] = 10
    """passes over each cycle's data"""
    minibatch: Annotated[int, between(1, 1_000_000)] = 100
    """transitions per gradient step"""
    gamma: Annotated[float, above(0, 1)] = 0.98
    """discount"""
    gae_lambda: Annotated[float, FRACTION] = 0.95
    """GAE lambda"""
    clip: Annotated[float, above(0)] = 0.2
    """clip range of the probability ratio"""
    lr: Annotated[float, STEP_SIZE] = 3e-4
    """Adam learning rate (policy and value)"""
    hidden: Annotated[int, UNITS] = 64
    """units per hidden layer"""
    layers: Annotated[int, LAYERS] = 2
    """hidden layers"""
    vf_coef: Annotated[float, above(0)] = 0.5
    """weight of the value loss"""
    ent_coef: Annotated[float, at_least(0)] = 0.0
    """weight of the entropy bonus"""
    max_grad_norm: Annotated[float, above(0)] = 0.5
    """gradient norm clip (a negative clip would flip every gradient)"""
    init_log_std: Annotated[float, between(-20, 2)] = -0.5
    """initial log std of the action noise (at most 2: a std of e^2 ~ 7 for actions in [-1, 1])"""
    activation: Annotated[str, one_of(*ACTIVATIONS)] = "tanh"
    """tanh or relu between hidden layers"""
    squash: bool = False
    """tanh on the policy mean, as a bc network has (set by --init-from a bc run)"""
    init_norm: Annotated[str, one_of(*INIT_NORMS)] = "keep"
    """after --init-from: keep (the observation and goal normalisers stay the bc run's, so the policy's
    inputs keep their meaning) or update (they go on tracking the new data, as from scratch)"""


def cycles(task: Task, cfg: PPOConfig) -> int:
    """Cycles per epoch: n_cycles, or 2 on FetchReach and 10 elsewhere."""
    return cfg.n_cycles or (2 if task.name.startswith("FetchReach") else 10)


def epoch_steps(task: Task, cfg: PPOConfig, n_envs: int) -> int:
    """Env steps per epoch: rollouts_per_cycle rollouts of every env per cycle."""
    return cycles(task, cfg) * cfg.rollouts_per_cycle * n_envs * task.horizon


class PPOAgent:
    def __init__(self, task: Task, cfg: PPOConfig, seed: int = 0) -> None:
        self.task, self.cfg = task, cfg
        self.n_cycles = cycles(task, cfg)
        self.obs_norm = Normalizer(task.obs_dim)
        self.goal_norm = Normalizer(task.goal_dim)
        self.net = ActorCritic(task.obs_dim + task.goal_dim, task.act_dim, cfg)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr)
        self.gen = torch.Generator().manual_seed(seed)
        self.rng = np.random.default_rng([seed, 11])
        self.epoch = 0
        self.norm_frozen = False  # after --init-from with init_norm=keep
        self.device = torch.device("cpu")

    def to_device(self, device: str) -> None:
        """Put the network and its updates on `device` (testbed.loop.place decides which); the random
        draws stay on the CPU generator, so a seed gives the same draws on every device."""
        self.device = torch.device(device)
        self.net.to(self.device)

    def _inputs(self, obs: Obs) -> torch.Tensor:
        """(B, D+G) normalised input."""
        return torch.from_numpy(
            np.concatenate([self.obs_norm(obs["observation"]), self.goal_norm(obs["desired_goal"])], -1)
        ).to(self.device)

    def act(self, obs: Obs, *, explore: bool) -> np.ndarray:
        return self.net.act(self._inputs(obs), explore, self.gen).cpu().numpy()

    def _collect(self, collector: Collector) -> tuple[dict[str, torch.Tensor], list[Any]]:
        """Rollouts with the inputs and raw actions the policy used. Tensors are (N, ...) flattened."""
        x, a, r, eps = sample_rollouts(collector, self.net, self._inputs, self.gen, self.cfg.rollouts_per_cycle)
        with torch.no_grad():
            v = self.net.value(x)  # (N, T+1)
            logp = self.net.dist(x[:, :-1]).log_prob(a).sum(-1)
        adv = gae(r, v, self.cfg.gamma, self.cfg.gae_lambda)
        ret = adv + v[:, :-1]
        flat = {"x": x[:, :-1].reshape(-1, x.shape[-1]), "a": a.reshape(-1, a.shape[-1]),
                "logp": logp.reshape(-1), "adv": adv.reshape(-1), "ret": ret.reshape(-1)}
        return flat, eps

    def _update(self, data: dict[str, torch.Tensor]) -> dict[str, float]:
        n, cfg = data["x"].shape[0], self.cfg
        adv = (data["adv"] - data["adv"].mean()) / (data["adv"].std() + 1e-8)
        stats = {"policy_loss": 0.0, "value_loss": 0.0, "approx_kl": 0.0}
        steps = 0
        for _ in range(cfg.update_epochs):
            for idx in torch.randperm(n, generator=self.gen).to(self.device).split(cfg.minibatch):
                d = self.net.dist(data["x"][idx])
                logp = d.log_prob(data["a"][idx]).sum(-1)
                ratio = (logp - data["logp"][idx]).exp()
                pg = -torch.min(ratio * adv[idx], ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * adv[idx]).mean()
                vl = ((self.net.value(data["x"][idx]) - data["ret"][idx]) ** 2).mean()
                loss = pg + cfg.vf_coef * vl - cfg.ent_coef * d.entropy().sum(-1).mean()
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(self.net.parameters(), cfg.max_grad_norm)
                self.opt.step()
                stats["policy_loss"] += pg.detach().item()
                stats["value_loss"] += vl.detach().item()
                stats["approx_kl"] += (data["logp"][idx] - logp.detach()).mean().item()
                steps += 1
        return {k: v / steps for k, v in stats.items()}

    def learn(self, collector: Collector, budget: Budget) -> Iterator[EpochStats]:
        while not budget.reached(self.epoch, collector.env_steps):
            success, returns, losses = [], [], []
            for _ in range(self.n_cycles):
                data, eps = self._collect(collector)
                for e in eps:
                    if not self.norm_frozen:
                        self.obs_norm.update(e.obs)
                        self.goal_norm.update(e.desired)
                    success.append(e.success[:, -1])
                    returns.append(e.rewards.sum(1))
                losses.append(self._update(data))
            self.epoch += 1
            yield EpochStats(self.epoch, collector.env_steps, float(np.mean(np.concatenate(success))),
                             float(np.mean(np.concatenate(returns))),
                             {k: float(np.mean([lo[k] for lo in losses])) for k in losses[0]})

    def init_policy(self, source: str, state: dict[str, Any]) -> None:
        """Start from an imitation policy (`testbed train --init-from RUN`): copy a bc run's network into
        the policy mean (the Gaussian head's mean half), and its normalisers."""
        if source != "bc":
            raise UserError(f"--init-from: ppo starts from a bc run, not {source!r}")
        net = {k.removeprefix("net."): v.clone() for k, v in state["policy"].items()}
        last = max(int(k.split(".")[0]) for k in net)
        a = self.task.act_dim
        net[f"{last}.weight"], net[f"{last}.bias"] = net[f"{last}.weight"][:a], net[f"{last}.bias"][:a]
        mine = self.net.pi.state_dict()
        if {k: tuple(v.shape) for k, v in net.items()} != {k: tuple(v.shape) for k, v in mine.items()}:
            raise UserError(f"--init-from: the bc network has other layer sizes than ppo's policy "
                            f"(hidden={self.cfg.hidden}, layers={self.cfg.layers})")
        self.net.pi.load_state_dict(net)
        self.obs_norm.load_state_dict(state["obs_norm"])
        self.goal_norm.load_state_dict(state["goal_norm"])
        self.norm_frozen = self.cfg.init_norm == "keep"

    def state_dict(self) -> dict[str, Any]:
        return {"net": self.net.state_dict(), "opt": self.opt.state_dict(), "obs_norm": self.obs_norm.state_dict(),
                "goal_norm": self.goal_norm.state_dict(), "gen": self.gen.get_state(),
                "rng": self.rng.bit_generator.state, "epoch": self.epoch, "norm_frozen": self.norm_frozen}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        self.opt.load_state_dict(state["opt"])
        self.obs_norm.load_state_dict(state["obs_norm"])
        self.goal_norm.load_state_dict(state["goal_norm"])
        self.gen.set_state(state["gen"])
        self.rng.bit_generator.state = state["rng"]
        self.epoch = int(state["epoch"])
        self.norm_frozen = bool(state.get("norm_frozen", False))
