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

from agents.offpolicy import OffPolicyAgent
from agents.offpolicy_config import OffPolicyConfig
from agents.samples import Sample, TDTerm, Updated
from demos.replay import concat, demo_replay, load_demos
from testbed.config import FRACTION, at_least, config_class, one_of
from testbed.per import SumTree, importance_weights, sample_slots
from testbed.tasks import Task
from testbed.types import Episodes


@config_class
class DDPGfDConfig(OffPolicyConfig):
    """DDPG+HER settings plus DDPGfD's replay and losses."""

    demos: str = ""
    """Minari dataset id of the demonstrations (required)"""
    n_step: int = 3
    """steps of the second, n-step TD loss (1 turns it into a second 1-step loss)"""
    n_step_weight: Annotated[float, at_least(0)] = 1.0
    """weight of the n-step TD loss beside the 1-step one"""
    weight_decay: float = 1e-5
    """L2 weight decay of the actor's and the critic's Adam optimisers"""
    replay_priority: Annotated[str, one_of("uniform")] = "uniform"
    """uniform only: ddpgfd draws transitions by its own TD priorities (alpha, beta, eps, eps_demo, lambda_grad)"""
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
        if not self.demos:
            raise ValueError("ddpgfd needs a dataset: --demos ID (see `testbed demos list`)")
        if self.workers != 1:
            raise ValueError("ddpgfd keeps one prioritised replay: workers must be 1")


class DDPGfDAgent(OffPolicyAgent):
    """DDPG + HER + prioritised replay with permanent demos, n-step loss, L2, demo pretraining."""

    rule_name = "ddpg"
    """its learning rule (agents/rules.py)"""

    wants_action_grad = True

    def __init__(self, task: Task, cfg: DDPGfDConfig, seed: int = 0) -> None:
        super().__init__(task, cfg, self.rule_name, seed)
        episodes = load_demos(task, cfg.demos)
        self.demos = demo_replay(task, episodes)
        self.n_demo = self.demos.n_transitions
        self.tree = SumTree(self.n_demo + self.replay.capacity * task.horizon)
        self.max_priority = 1.0
        self.tree.set(np.arange(self.n_demo), np.full(self.n_demo, self.max_priority))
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

    def sample_batch(self) -> Sample:
        """batch_size slots by priority (demo rows first, then the agent's), HER-relabelled, with their
        importance weights and the n-step target towards the same goals, weighted n_step_weight."""
        cfg, horizon = self.cfg, self.task.horizon
        slots = sample_slots(self.tree, cfg.batch_size, self.rng)
        slots = np.minimum(slots, self._held() - 1)  # a zero-priority leaf is never drawn; this is a guard
        is_demo = slots < self.n_demo
        parts, floors = [], []
        for store, idx in ((self.demos, slots[is_demo]), (self.replay, slots[~is_demo] - self.n_demo)):
            if idx.size:
                ep, t = idx // horizon, idx % horizon
                b = store.gather(ep, t, self.her, self.task.reward, self.rng)
                parts.append((b, *store.n_step(ep, t, b.goal, cfg.n_step, self.gamma, self.task.reward)))
                if cfg.conservative_floor:
                    floors.append(store.returns(ep, t, b.goal, self.gamma, self.task.reward))
        order = np.concatenate([slots[is_demo], slots[~is_demo]])
        batch = parts[0][0] if len(parts) == 1 else concat(parts[0][0], parts[1][0])
        ret_n, obs_n, disc_n = (np.concatenate([p[i] for p in parts]) for i in (1, 2, 3))
        weights = importance_weights(self.tree, order, self._held(), cfg.beta)
        return Sample(batch, self.gamma, weights, (TDTerm(ret_n, obs_n, disc_n, cfg.n_step_weight),), order,
                      floor=np.concatenate(floors) if floors else None)

    def after_update(self, done: Updated) -> dict[str, float]:
        """The rows' new priorities (td^2 + lambda_grad |dQ/da|^2 + eps (+ eps_demo for demo rows))^alpha."""
        cfg, demo = self.cfg, done.slots < self.n_demo
        p = done.td**2 + cfg.lambda_grad * (done.action_grad**2).sum(-1) + cfg.eps
        p = (p.cpu().numpy().astype(np.float64) + cfg.eps_demo * demo) ** cfg.alpha
        self.max_priority = max(self.max_priority, float(p.max()))
        self.tree.set(done.slots, p)
        return {"demo_fraction": float(demo.mean())}

    def pretrain(self) -> None:
        """Updates on the demos alone (the agent's replay is still empty), targets moved every polyak_every
        updates, or every n_batches."""
        every = self.cfg.polyak_every or self.cfg.n_batches
        for i in range(self.cfg.pretrain_steps):
            self.update()
            if (i + 1) % every == 0:
                self.rule.move_targets(self.nets, self.targets, self.cfg.polyak)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "tree": self.tree.state_dict(), "max_priority": self.max_priority}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.tree.load_state_dict(state["tree"])
        self.max_priority = float(state["max_priority"])
