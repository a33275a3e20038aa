"""DDPGfD (Vecerik et al. 2017): DDPG + HER whose replay keeps the demonstrations forever.

Transitions are drawn by priority p = (delta^2 + lambda_a |grad_a Q|^2 + eps (+ eps_demo for demos))^alpha
with importance weights; the critic learns from a 1-step and an n-step TD error (both towards the
same, possibly relabelled, goal); actor and critic have L2 weight decay; before the first rollout the
agent pretrains on the demos alone. Slots 0..D-1 of the priority tree are the demo transitions,
the agent's ring of episodes follows.
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
import torch

from agents.her_bc import concat, demo_replay, load_demos
from agents.offpolicy import OffPolicyAgent, OffPolicyConfig
from testbed.config import FRACTION, at_least, config_class
from testbed.per import SumTree, importance_weights, sample_slots
from testbed.tasks import Task
from testbed.types import Episodes


@config_class
class DDPGfDConfig(OffPolicyConfig):
    """DDPG+HER settings plus DDPGfD's replay and losses."""

    demos: str = ""
    """Minari dataset id of the demonstrations (required)"""
    n_step: int = 3
    """steps of the n-step return (1 turns the n-step loss into a second 1-step loss)"""
    n_step_weight: Annotated[float, at_least(0)] = 1.0
    """weight of the n-step TD loss beside the 1-step one"""
    weight_decay: Annotated[float, at_least(0)] = 1e-5
    """L2 weight decay of actor and critic"""
    pretrain_steps: Annotated[int, at_least(0, 1_000_000)] = 1000
    """updates on the demos alone before the first rollout"""
    alpha: Annotated[float, FRACTION] = 0.6
    """priority exponent (0 = uniform sampling)"""
    beta: Annotated[float, FRACTION] = 0.6
    """importance-weight exponent (1 = full correction)"""
    eps: Annotated[float, at_least(0)] = 1e-3
    """priority floor of every transition"""
    eps_demo: Annotated[float, at_least(0)] = 1.0
    """priority bonus of demo transitions"""
    lambda_grad: Annotated[float, at_least(0)] = 1.0
    """weight of the actor-gradient term |grad_a Q|^2 in the priority"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.demos:
            raise ValueError("ddpgfd needs a dataset: --demos ID (see `testbed demos list`)")
        if self.workers != 1:
            raise ValueError("ddpgfd keeps one prioritised replay: workers must be 1")


class DDPGfDAgent(OffPolicyAgent):
    """DDPG + HER + prioritised replay with permanent demos, n-step loss, L2, demo pretraining."""

    def __init__(self, task: Task, cfg: DDPGfDConfig, seed: int = 0) -> None:
        super().__init__(task, cfg, "ddpg", seed)
        episodes = load_demos(task, cfg.demos)
        self.demos = demo_replay(task, episodes)
        self.n_demo = self.demos.n_transitions
        self.tree = SumTree(self.n_demo + self.replay.capacity * task.horizon)
        self.max_priority = 1.0
        self.tree.set(np.arange(self.n_demo), np.full(self.n_demo, self.max_priority))
        self.actor_opt = torch.optim.Adam(self.nets.actor.parameters(), lr=cfg.lr_actor,
                                          weight_decay=cfg.weight_decay)
        self.critic_opt = torch.optim.Adam(self.nets.critic.parameters(), lr=cfg.lr_critic,
                                           weight_decay=cfg.weight_decay)
        self.update_normalisers(episodes)  # the demos count; restored from the checkpoint on resume

    def observe(self, episodes: Episodes, worker: int = 0) -> None:
        """New episodes enter at the highest priority seen so far (one replay: workers=1)."""
        b, t = episodes.actions.shape[:2]
        ring = (self.replay.n_episodes + np.arange(b)) % self.replay.capacity
        super().observe(episodes)
        slots = self.n_demo + (ring[:, None] * t + np.arange(t)).reshape(-1)
        self.tree.set(slots, np.full(slots.shape, self.max_priority))

    def _held(self) -> int:
        return self.n_demo + self.replay.n_transitions

    def update(self) -> dict[str, float]:
        cfg, horizon = self.cfg, self.task.horizon
        slots = sample_slots(self.tree, cfg.batch_size, self.rng)
        slots = np.minimum(slots, self._held() - 1)  # a zero-priority leaf is never drawn; this is a guard
        is_demo = slots < self.n_demo
        parts = []
        for store, idx in ((self.demos, slots[is_demo]), (self.replay, slots[~is_demo] - self.n_demo)):
            if idx.size:
                ep, t = idx // horizon, idx % horizon
                b = store.gather(ep, t, self.her, self.task.reward, self.rng)
                parts.append((b, *store.n_step(ep, t, b.goal, cfg.n_step, self.gamma, self.task.reward)))
        order = np.concatenate([slots[is_demo], slots[~is_demo]])
        batch = parts[0][0] if len(parts) == 1 else concat(parts[0][0], parts[1][0])
        ret_n, obs_n, disc_n = (np.concatenate([p[i] for p in parts]) for i in (1, 2, 3))
        x, x2, a, r = self.tensors(batch)
        xn = self._inputs(obs_n, batch.goal)
        y1 = self.td_target(x2, r, self.gamma)
        yn = self.td_target(xn, torch.from_numpy(ret_n).to(x.device), torch.from_numpy(disc_n).to(x.device))
        w = torch.from_numpy(importance_weights(self.tree, order, self._held(), cfg.beta)).to(x.device)
        q = self.nets.critic(x, a)[0]
        td1 = q - y1
        critic_loss = (w * (td1**2 + cfg.n_step_weight * (q - yn) ** 2)).mean()
        self.critic_step(critic_loss)
        losses = {"critic_loss": critic_loss.detach().item(), "q_mean": q.detach().mean().item(),
                  "demo_fraction": float(is_demo.mean())}
        # the priority's actor-gradient term on every update (also those where the actor waits: critic_warmup)
        pi = self.nets.actor(x)
        pi_leaf = pi.detach().requires_grad_(True)
        grad_a = torch.autograd.grad(self.nets.critic(x, pi_leaf)[0].sum(), pi_leaf)[0]
        grad_sq = (grad_a**2).sum(-1)
        if self.actor_due():
            actor_loss = -self.nets.critic(x, pi)[0].mean() + cfg.action_l2 * (pi**2).mean()
            self.actor_step(actor_loss)
            losses["actor_loss"] = actor_loss.detach().item()
        p = td1.detach() ** 2 + cfg.lambda_grad * grad_sq + cfg.eps
        p = (p.cpu().numpy().astype(np.float64) + cfg.eps_demo * (order < self.n_demo)) ** cfg.alpha
        self.max_priority = max(self.max_priority, float(p.max()))
        self.tree.set(order, p)
        return losses

    def pretrain(self) -> None:
        """Updates on the demos alone (the agent's replay is still empty), targets moved every n_batches."""
        for i in range(self.cfg.pretrain_steps):
            self.update()
            if (i + 1) % self.cfg.n_batches == 0:
                self.rule.move_targets(self.nets, self.targets, self.cfg.polyak)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "tree": self.tree.state_dict(), "max_priority": self.max_priority}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.tree.load_state_dict(state["tree"])
        self.max_priority = float(state["max_priority"])
