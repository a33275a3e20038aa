"""mpc_value: MPC on a learned dynamics model with a learned terminal value (TD-MPC / LOOP style).

An off-policy actor-critic with HER (DDPG or TD3, agents/offpolicy.py, its cycles and updates unchanged)
learns from the real transitions; a world model (ensemble by default) is refitted on the same replay
every `refit_every` cycles. Once the model is fitted, every action comes from an iCEM plan per env: a
sequence is scored by its H-step model rollout's (shaped) task reward plus gamma^H times the critic's
value Q(s_H, pi(s_H), g) at the end (world_models.cost.make_batched_cost with a terminal: the plans of all
envs share each model rollout, planners.base.plan_together), and every plan also
scores `proposals` sequences of the actor rolled out in the model (one clean, the rest with noise). While
exploring, the planned action gets the actor's exploration (Gaussian noise_eps, random_eps uniform
actions). Before the first fit the actor acts, as in ddpg_her. The test episodes act with the plans, or
with the actor alone (`test_policy=actor`: the plans then only collect the data it learns from). Deterministic
plans may search near the actor (`test_search`: many lightly perturbed actor rollouts, iCEM from a small std)
while the training plans search widely. A few episodes per epoch test the other one of plans and actor too
(`side_test`), so every run shows both.
Shapes: D observation, G goal, A action, H planning horizon, M proposals.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import field, replace
from typing import Annotated, Any

import numpy as np
import torch
from torch import Tensor

from agents.offpolicy import OffPolicyAgent
from agents.offpolicy_config import OffPolicyConfig
from planners.base import plan_together
from planners.icem import ICEM, ICEMConfig
from testbed.collect import Collector
from testbed.config import Part, at_least, between, config_class, one_of, part
from testbed.errors import UserError
from testbed.protocols import Transitions
from testbed.tasks import Task
from testbed.types import Budget, EpochStats, Obs
from world_models.common import episode_transitions, part_errors
from world_models.cost import PARTICLES, SHAPINGS, CostConfig, make_batched_cost
from world_models.registry import MODEL_CONFIGS, make_model

RULES = ("ddpg", "td3")
"""critics with a deterministic actor, whose value at the horizon is Q(s, pi(s))"""
TEST_POLICIES = ("plan", "actor")
"""what the deterministic policy acts with: the value-scored plans, or the HER actor alone"""


@config_class
class MPCValueConfig(OffPolicyConfig):
    """ddpg_her's settings for the actor-critic, plus the model and the planner."""

    rule: Annotated[str, one_of(*RULES)] = "ddpg"
    """the actor-critic learning the terminal value: ddpg or td3"""
    model: Annotated[str, one_of("ensemble", "mlp")] = "ensemble"
    """world model planned on: ensemble (PETS) or mlp"""
    model_settings: Annotated[dict, Part("model", MODEL_CONFIGS, by="model", members=5, elites=3,
                                         max_epochs=25)] = field(default_factory=dict)
    """the world model's own settings, model.FIELD=VALUE; this agent's ensemble has 5 members (3 elites)
    fitted for at most 25 epochs at every refit unless told otherwise"""
    refit_every: Annotated[int, between(1, 100_000)] = 25
    """cycles between refits of the model on the whole replay (a cycle is one rollout of every env)"""
    planner_settings: Annotated[dict, Part("planner", {"icem": ICEMConfig}, horizon=5, population=32, iterations=3,
                                           elites=8)] = field(default_factory=dict)
    """iCEM's settings, planner.FIELD=VALUE; this agent plans 5 steps ahead (the critic scores what lies
    beyond) with a first population of 32, 3 iterations and 8 elites unless told otherwise"""
    proposals: Annotated[int, between(1, 100_000)] = 8
    """actor rollouts in the model scored in every plan (one without noise)"""
    proposal_noise: Annotated[float, at_least(0)] = 0.2
    """std of the Gaussian noise on the noisy proposals' actions"""
    particles: Annotated[int, PARTICLES] = 1
    """model rollouts per sequence (a stochastic model's spread); 1 is fastest"""
    shaping: Annotated[str, one_of(*SHAPINGS)] = "reach"
    """the planning reward: none, dense or reach (world_models.cost.CostConfig)"""
    value_weight: Annotated[float, at_least(0)] = 1.0
    """weight of the critic's value at the horizon (0: plain MPC on the shaped reward)"""
    value_ramp: Annotated[int, at_least(0)] = 0
    """env steps over which that weight rises linearly from 0 to value_weight (0: full weight from the start):
    an untrained critic steers plans away from the object (bench/RESULTS.md, chapter 2)"""
    test_policy: Annotated[str, one_of(*TEST_POLICIES)] = "plan"
    """what the deterministic policy (test episodes, `testbed eval`, `demos collect --expert`) acts with:
    plan (MPC on the model, scored by the critic) or actor (the HER actor alone, as ddpg_her tests; the
    plans still collect the training data)"""
    test_search: Annotated[float, at_least(0)] = 0.0
    """std of the deterministic plans' search around the actor (test episodes, `testbed eval`, expert demos):
    > 0 scores test_proposals actor rollouts with this noise and starts iCEM at this std, so those plans refine
    the actor's sequence, where training plans explore (bench/RESULTS.md, chapter 2); 0: they search as the
    training plans do"""
    test_proposals: Annotated[int, between(1, 100_000)] = 64
    """actor rollouts scored in every deterministic plan when test_search > 0"""
    side_test: Annotated[int, between(0, 100_000)] = 10
    """episodes per epoch that test the policy test_policy does not name, on reset seeds of their own (the
    main test's episodes stay the same), logged as test_success_actor or test_success_plan; 0 = none"""

    def __post_init__(self) -> None:
        CostConfig(self.particles, self.shaping)  # the cost's own checks of its settings
        if self.workers != 1:  # narrows OffPolicyConfig's workers for this agent alone
            raise ValueError(f"mpc_value plans for one replay: workers must be 1, got {self.workers}")
        if self.guide:  # its plans act once the model is fitted: a guide would steer only the first cycles
            raise ValueError("guide steers the actor's exploration; mpc_value's plans explore: drop guide")


class MPCValueAgent(OffPolicyAgent):
    """An actor-critic with HER whose actions, once its model is fitted, come from value-scored plans."""

    def __init__(self, task: Task, cfg: MPCValueConfig, seed: int = 0) -> None:
        if task.goal_dim == 0:
            raise UserError(f"mpc_value plans towards goals; {task.name} has none")
        super().__init__(task, cfg, cfg.rule, seed)
        self.cfg: MPCValueConfig = cfg
        self.model = make_model(cfg.model, task, part(cfg, "model_settings"), seed)
        self.planner_cfg: ICEMConfig = part(cfg, "planner_settings")
        self.planners: dict[bool, list[ICEM]] = {False: [], True: []}  # by whether they search near the actor
        self.gen = torch.Generator().manual_seed(seed + 1)
        self.fitted = False
        self.cycles = 0
        self.seed = seed

    def to_device(self, device: str) -> None:
        """The actor-critic's networks and the world model on `device`; replay, plans and normalisers on the CPU."""
        super().to_device(device)
        self.model.to_device(device)

    # acting -----------------------------------------------------------------------------------
    def act(self, obs: Obs, *, explore: bool) -> np.ndarray:
        """Planned actions (with exploration while exploring); the actor's before the first fit, and in
        deterministic episodes when test_policy is actor."""
        return self.act_with(obs, explore, plan=explore or self.cfg.test_policy == "plan")

    def act_with(self, obs: Obs, explore: bool, plan: bool) -> np.ndarray:
        b = obs["desired_goal"].shape[0]
        episode_start = bool(obs["step"][0] == 0) if "step" in obs else False
        if not self.fitted or not plan:
            return super().act(obs, explore=explore)
        search = not explore and self.cfg.test_search > 0
        planners = self.planners_for(b, search, episode_start)
        m, noise = (self.cfg.test_proposals, self.cfg.test_search) if search else \
            (self.cfg.proposals, self.cfg.proposal_noise)
        for planner, seqs in zip(planners, self.proposals(obs["observation"], obs["desired_goal"], m, noise)):
            planner.propose(seqs)
        cost = make_batched_cost(self.model, self.task, obs["observation"], obs["desired_goal"], self.cfg.particles,
                                 self.cfg.shaping, self.gen, gamma=self.gamma,
                                 terminal=lambda s, g: self.value_scale(b) * self.value(s, g))
        actions = plan_together([p.steps() for p in planners], cost)[:, 0]
        if explore:
            actions = self.explore(actions, obs)
        return actions.astype(np.float32)

    def planners_for(self, n_envs: int, search: bool, episode_start: bool) -> list[ICEM]:
        """One iCEM per env, warm-started along its episode (reset at an episode's start); the plans that search
        near the actor (test_search) have their own, whose std starts at test_search."""
        planners = self.planners[search]
        if len(planners) != n_envs:
            cfg = replace(self.planner_cfg, init_std=self.cfg.test_search) if search else self.planner_cfg
            planners[:] = [ICEM(cfg, self.task.act_dim, self.seed_of(i)) for i in range(n_envs)]
        elif episode_start:
            for p in planners:
                p.reset()
        return planners

    def value_scale(self, n_envs: int) -> float:
        """The critic's weight now: value_weight, ramped up over the first value_ramp env steps of training."""
        if not self.cfg.value_ramp:
            return self.cfg.value_weight
        steps = self.cycles * n_envs * self.task.horizon
        return self.cfg.value_weight * min(1.0, steps / self.cfg.value_ramp)

    def seed_of(self, env: int) -> int:
        return int(self.rng.integers(2**31)) + env

    def _inputs_t(self, obs: Tensor, goal: np.ndarray | Tensor) -> Tensor:
        """Normalised actor/critic inputs for predicted observations (B, D) and a goal (G,) or goals (B, G)
        -> (B, D+G)."""
        g = goal.detach().cpu().numpy() if isinstance(goal, Tensor) else np.asarray(goal)  # the cost's: on its device
        o = obs.detach().cpu().numpy()
        return self._inputs(o, np.broadcast_to(g, (o.shape[0], g.shape[-1])))

    @torch.no_grad()
    def value(self, obs: Tensor, goal: np.ndarray | Tensor) -> Tensor:
        """The critic's value of predicted observations under the actor: min over critics of Q(s, pi(s), g), (B,)."""
        x = self._inputs_t(obs, goal)
        return self.nets.critic(x, self.nets.actor(x)).min(0).values.cpu()

    @torch.no_grad()
    def proposals(self, starts: np.ndarray, goals: np.ndarray, m: int, noise_std: float) -> Tensor:
        """The actor rolled out in the model for H steps, m times from each of the starts (B, D) towards its
        goal (B, G), all envs in one batch: (B, m, H, A); proposal 0 of each without noise, the others with
        Gaussian noise of noise_std on every action."""
        h, b = self.planner_cfg.horizon, starts.shape[0]
        s = torch.as_tensor(starts, dtype=torch.float32).repeat_interleave(m, dim=0)  # (B * M, D)
        g = np.repeat(goals, m, axis=0)
        clean = torch.arange(b * m) % m == 0
        seq = []
        for _ in range(h):
            a = self.nets.actor(self._inputs_t(s, g)).cpu()
            noise = noise_std * torch.randn(a.shape, generator=self.gen)
            a = (a + noise * ~clean[:, None]).clamp(-1.0, 1.0)
            seq.append(a)
            s = self.model.step(s, a, self.gen).float()
        return torch.stack(seq, dim=1).view(b, m, h, -1)

    # learning ---------------------------------------------------------------------------------
    def learn(self, collector: Collector, budget: Budget) -> Iterator[EpochStats]:
        """The actor-critic's epochs; after each, once the model is fitted, side_test episodes of the other
        policy than test_policy."""
        for stats in super().learn(collector, budget):
            if self.cfg.side_test and self.fitted:
                plan = self.cfg.test_policy == "actor"
                stats.losses["test_success_plan" if plan else "test_success_actor"] = self.side_success(
                    collector, plan)
            yield stats

    def side_success(self, collector: Collector, plan: bool) -> float:
        """Success at the final step of side_test deterministic episodes acting with the plans or the actor,
        reset from seeds of their own per epoch (the collector's test stream is not drawn from)."""
        rng = np.random.default_rng([self.seed, 3, self.epoch])
        success: list[float] = []
        while len(success) < self.cfg.side_test:
            seeds = rng.integers(0, 2**31 - 1, size=collector.n_envs)
            ep = collector.rollout(lambda o: self.act_with(o, False, plan), stream="test", seeds=seeds)
            success.extend(ep.success[:, -1].tolist())
        return float(np.mean(success[:self.cfg.side_test]))

    def after_cycle(self, sums: dict[str, float], counts: dict[str, int]) -> None:
        """Refit the model on the whole replay every refit_every cycles (and at the first cycle)."""
        self.cycles += 1
        if self.fitted and self.cycles % self.cfg.refit_every:
            return
        stats = self.model.fit(self.transitions())
        self.fitted = True
        for k, v in (("model_val_mse", stats.val_mse), ("model_epochs", float(stats.epochs)),
                     *part_errors(self.task, stats).items()):
            sums[k] = sums.get(k, 0.0) + v
            counts[k] = counts.get(k, 0) + 1

    def transitions(self) -> Transitions:
        """Every stored transition, with its episode's replay slot as the id of the held-out split."""
        obs, _, _, act = self.replay.all_episodes()
        return episode_transitions(obs, act)

    # checkpoints ------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "model": self.model.state_dict(), "fitted": self.fitted,
                "cycles": self.cycles, "gen": self.gen.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.model.load_state_dict(state["model"])
        self.fitted, self.cycles = bool(state["fitted"]), int(state["cycles"])
        self.gen.set_state(state["gen"])
