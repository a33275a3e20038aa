"""DDPG + HER with demonstrations, as Nair et al. (2018) "Overcoming exploration with demonstrations"
(or TD3 under the same demo terms: `rule=td3`).

Every update draws a batch from the agent's replay and a second batch from a replay that holds the
demos; the critic learns on both. The actor loss adds a behaviour-cloning term on the demo batch,
and the Q-filter keeps it only where the critic rates the demo action above the actor's own action,
so the policy can outgrow imperfect demos. The paper's third idea, resets to demo states, is
`demo_resets=p`: that fraction of training episodes starts from a recorded demo state (restored
exactly, with the demo's goal); test episodes never do. `settings=reference` is the paper's recipe as
openai/baselines runs it (agents/settings/her_bc.toml).
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
import torch

from agents.cloning import cloning_loss
from agents.offpolicy import OffPolicyAgent
from agents.offpolicy_config import OffPolicyConfig
from agents.samples import Sample, joined
from demos.replay import concat, demo_replay, load_demos
from testbed.config import FRACTION, at_least, between, config_class, one_of
from testbed.errors import UserError
from testbed.replay import HER_STRATEGIES, HerConfig
from testbed.tasks import Task
from testbed.types import Starts


@config_class
class HerBCConfig(OffPolicyConfig):
    """DDPG+HER settings plus the demonstration terms."""

    rule: Annotated[str, one_of("ddpg", "td3")] = "ddpg"
    """the learner under the demo terms: ddpg (Nair et al.) or td3 (twin critics, or an ensemble with
    n_critics and min_over, REDQ-style; the BC term acts on TD3's delayed actor updates, every policy_delay
    updates)"""
    demos: str = ""
    """Minari dataset id of the demonstrations (required), e.g. fetch-pick-and-place/scripted-v0"""
    demo_batch_size: Annotated[int, between(1, 1_000_000)] = 128
    """demo transitions in every update, beside batch_size agent transitions"""
    bc_weight: Annotated[float, at_least(0)] = 1.0
    """weight of the BC loss (squared action error summed over action dims, mean over the demo batch)"""
    rl_weight: Annotated[float, at_least(0)] = 0.001
    """weight of the learner's actor loss (-Q + action_l2 term); Nair et al. keep it 1000x below the BC term,
    so the actor clones the demos where the Q-filter passes and moves by the critic elsewhere"""
    q_filter: bool = True
    """clone a demo action only where Q(s, a_demo) > Q(s, pi(s))"""
    demo_her: Annotated[str, one_of(*HER_STRATEGIES)] = "none"
    """relabelling of demo goals: none keeps the goal the demo pursued (future, final, episode: as her)"""
    demo_resets: Annotated[float, FRACTION] = 0.0
    """fraction of training episodes that start from a state of a recorded demo (a uniform step of a uniform
    demo, restored with mj_setState) pursuing that demo's goal (Nair et al.); test episodes never do"""

    def __post_init__(self) -> None:
        if not self.demos:
            raise ValueError(f"{type(self).__name__} needs a dataset: --demos ID (see `testbed demos list`)")
        if self.workers != 1:
            raise ValueError("her_bc draws its own batch composition: workers must be 1")
        if self.n_step != 1:
            raise ValueError("her_bc learns from one-step targets: n_step must be 1")


class HerBCAgent(OffPolicyAgent):
    """DDPG (or TD3) + HER + BC loss with Q-filter on a demo batch."""

    def __init__(self, task: Task, cfg: HerBCConfig, seed: int = 0) -> None:
        super().__init__(task, cfg, cfg.rule, seed)
        episodes = load_demos(task, cfg.demos)  # fails here, before any training, on a bad dataset
        if cfg.demo_resets and episodes.states is None:
            raise UserError(f"demo_resets needs demos with recorded MuJoCo states; {cfg.demos!r} has none "
                            "(collect them with `testbed demos collect`)")
        self.demos = demo_replay(task, episodes)
        self.demo_states = episodes.states  # (N, T+1, S) or None
        self.demo_her = HerConfig(cfg.demo_her, cfg.her_k)
        self.update_normalisers(episodes)  # the demos count; restored from the checkpoint on resume

    def starts(self, n_envs: int) -> Starts | None:
        """With probability demo_resets per env, a demo's state at a uniform step and that demo's goal."""
        if not self.cfg.demo_resets:
            return None
        on = self.rng.random(n_envs) < self.cfg.demo_resets
        ep = self.rng.integers(0, self.demo_states.shape[0], n_envs)
        t = self.rng.integers(0, self.task.horizon, n_envs)
        return Starts(on, self.demo_states[ep, t], self.demos.desired[ep, t].astype(np.float64))

    def sample_batch(self) -> Sample:
        """batch_size agent transitions (HER-relabelled) followed by demo_batch_size demo transitions (their
        goals relabelled only as demo_her says); one-step targets."""
        cfg = self.cfg
        rl, rl_floor = self.rows(self.replay, cfg.batch_size, self.her)
        demo, demo_floor = self.rows(self.demos, cfg.demo_batch_size, self.demo_her)
        return Sample(concat(rl, demo), self.gamma, floor=joined(rl_floor, demo_floor))

    def actor_terms(self, x: torch.Tensor, a: torch.Tensor,
                    loss: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """rl_weight x the learner's actor loss + bc_weight x the squared error to the demo actions (the batch's
        last demo_batch_size rows), kept only where the critic rates the demo action above the actor's
        (the Q-filter)."""
        cfg, n = self.cfg, self.cfg.batch_size
        demos = torch.ones(cfg.demo_batch_size, device=x.device)
        bc_loss, keep = cloning_loss(self.nets, x[n:], self.nets.actor(x[n:]), a[n:], demos, cfg.q_filter)
        return cfg.rl_weight * loss + cfg.bc_weight * bc_loss, {"bc_loss": bc_loss.detach().item(),
                                                                 "q_filter_pass": keep.mean().item()}
