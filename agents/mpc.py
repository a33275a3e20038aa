"""Model-predictive control on a world model: mpc_mlp, mpc_ensemble (PETS), mpc_oracle (the simulator).

Each epoch collects `rollouts_per_epoch` rollouts of every env with the planner (the first
`random_rollouts` with uniform random actions, to seed the model), then refits the model on all
transitions so far; the shared loop tests the planner after every epoch. At every env step a
planner per env optimises an action sequence against the goal-aware cost of world_models.cost and
the first action is taken (receding horizon); with iCEM the envs' plans go in lockstep and share each
model rollout (planners.base.plan_together). The oracle plans on MuJoCo states, so its collector
records them and hands them over as obs["state"].
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import field
from typing import Annotated, Any

import numpy as np
import torch

from planners import PLANNER_CONFIGS, make_planner
from planners.base import plan_together
from testbed.collect import Collector
from testbed.config import Part, at_least, between, config_class, one_of, part
from testbed.errors import UserError
from testbed.protocols import Transitions
from testbed.tasks import Task
from testbed.types import Budget, Episodes, EpochStats, Obs
from world_models.common import episode_transitions, part_errors
from world_models.cost import PARTICLES, RISK, SHAPINGS, CostConfig, make_batched_cost, make_cost
from world_models.registry import MODEL_CONFIGS, make_model

SAMPLING = ("random", "cem", "icem", "mppi")
CASADI = "casadi"


@config_class
class MPCConfig:
    """Receding-horizon planning on a world model."""

    planner: Annotated[str, one_of(*SAMPLING, CASADI)] = "icem"
    """planner: random, cem, icem, mppi (sampling), or casadi (IPOPT on the mlp model's exact derivatives).
    Learned models and the simulator (mpc_oracle) plan with the same planner and settings by default"""
    model: Annotated[str, one_of("ensemble", "mlp")] = "ensemble"
    """world model planned on: ensemble (PETS: probabilistic members, trajectory sampling) or mlp"""
    planner_settings: Annotated[dict, Part("planner", PLANNER_CONFIGS, by="planner", horizon=10, population=32,
                                           iterations=3, elites=8)] = field(default_factory=dict)
    """the planner's own settings, planner.FIELD=VALUE (e.g. planner.population=64); this agent plans 10
    steps ahead with a population of 32, 3 iterations and 8 elites unless told otherwise"""
    model_settings: Annotated[dict, Part("model", MODEL_CONFIGS, by="model")] = field(default_factory=dict)
    """the world model's own settings, model.FIELD=VALUE (e.g. model.members=5, model.hidden=128)"""
    particles: Annotated[int, PARTICLES] = 5
    """model rollouts per sequence for a stochastic model (PETS uses 20); deterministic models use 1"""
    shaping: Annotated[str, one_of(*SHAPINGS)] = "reach"
    """planning cost: none (the task's reward), dense (sparse tasks also pay the goal distance), reach
    (dense, and on tasks with an object the gripper also pays its distance to the object); see
    world_models.cost. On FetchReach and the Hand tasks reach is the same as dense"""
    risk: Annotated[float, RISK] = 0.0
    """pessimism of a stochastic model's plans: each step pays risk x the particles' spread of the
    predicted achieved goal (see world_models.cost); 0 is plain PETS"""
    random_rollouts: Annotated[int, at_least(0, 10_000)] = 1
    """rollouts of every env with uniform random actions before planning starts, counted among the first
    epoch's rollouts (so every epoch holds the same env steps while random_rollouts <= rollouts_per_epoch)"""
    rollouts_per_epoch: Annotated[int, between(1, 10_000)] = 2
    """rollouts of every env per epoch (2 x 2 envs x 50 steps = 200 env steps on Fetch)"""
    action_noise: Annotated[float, at_least(0)] = 0.0
    """std of Gaussian noise on the planned action while exploring"""

    def __post_init__(self) -> None:
        CostConfig(self.particles, self.shaping, self.risk)  # the cost's own checks of its settings
        if self.planner == CASADI and self.model != "mlp":
            raise ValueError(f"planner casadi needs the mlp model written as a casadi expression, not {self.model!r}")
        if self.planner == CASADI and self.shaping == "none":
            raise ValueError("planner casadi needs a cost with a gradient: shaping dense or reach, not none")


@config_class
class MLPMPCConfig(MPCConfig):
    """MPC on one deterministic MLP."""

    model: str = "mlp"


@config_class
class OracleMPCConfig(MPCConfig):
    """Planning on the simulator: no model to seed with random data; the same planner as the learned
    models (bench/oracle_mpc.py: 10/10 on Push and PickAndPlace with iCEM 32, 8 elites)."""

    model: Annotated[str, one_of("mujoco")] = "mujoco"
    """the MuJoCo simulator itself, stepped from the recorded states"""
    random_rollouts: int = 0


def epoch_steps(task: Task, cfg: MPCConfig, n_envs: int) -> int:
    """Env steps per epoch: rollouts_per_epoch rollouts of every env (the first epoch holds more only when
    random_rollouts exceeds them)."""
    return max(cfg.rollouts_per_epoch, cfg.random_rollouts) * n_envs * task.horizon


class MPCAgent:
    """A world model (mlp, ensemble or mujoco), refitted every epoch, and one sampling planner per env."""

    def __init__(self, task: Task, cfg: MPCConfig, seed: int = 0) -> None:
        if task.goal_dim == 0:
            raise UserError(f"mpc agents plan towards goals; {task.name} has none")
        self.task, self.cfg, self.seed = task, cfg, seed
        self.model = make_model(cfg.model, task, part(cfg, "model_settings"), seed)
        self.on_states = bool(getattr(self.model, "uses_state", False))  # plans on MuJoCo states
        self.planner_cfg = part(cfg, "planner_settings")
        self.planners: list[Any] = []
        self.gen = torch.Generator().manual_seed(seed)
        self.rng = np.random.default_rng([seed, 17])
        self.data: list[Episodes] = []
        self.fitted = self.on_states  # the simulator needs no fitting
        self.epoch = 0

    @property
    def movable(self) -> bool:
        """Whether the world model can fit and step on another device (mlp, ensemble; gp and mujoco: no)."""
        return hasattr(self.model, "to_device")

    def to_device(self, device: str) -> None:
        """The world model's fits and rollouts on `device`; the planners sample on the CPU."""
        self.model.to_device(device)

    def act(self, obs: Obs, *, explore: bool) -> np.ndarray:
        b = obs["desired_goal"].shape[0]
        episode_start = bool(obs["step"][0] == 0) if "step" in obs else False
        if not self.fitted:
            return self.rng.uniform(-1.0, 1.0, (b, self.task.act_dim)).astype(np.float32)
        if len(self.planners) != b:
            self.planners = [self._planner(i) for i in range(b)]
        elif episode_start:
            for p in self.planners:
                p.reset()
        start = obs["state"] if self.on_states else obs["observation"]
        if all(hasattr(p, "steps") for p in self.planners):  # iCEM: the envs' plans share each model rollout
            cost = make_batched_cost(self.model, self.task, start, obs["desired_goal"], self.cfg.particles,
                                     self.cfg.shaping, self.gen, self.cfg.risk)
            actions = plan_together([p.steps() for p in self.planners], cost)[:, 0]
        else:
            actions = self._plan_each(start, obs["desired_goal"])
        if explore and self.cfg.action_noise:
            actions += self.cfg.action_noise * self.rng.standard_normal(actions.shape).astype(np.float32)
        return np.clip(actions, -1.0, 1.0)

    def _plan_each(self, start: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """One plan per env, each on its own cost (planners that plan alone: random, cem, mppi, casadi)
        -> actions (B, A)."""
        actions = np.zeros((len(self.planners), self.task.act_dim), np.float32)
        for i, planner in enumerate(self.planners):
            cost = make_cost(self.model, self.task, start[i], goals[i], self.cfg.particles, self.cfg.shaping,
                             self.gen, self.cfg.risk)
            actions[i] = planner.plan(cost)[0]
        return actions

    def _planner(self, i: int) -> Any:
        return make_planner(self.cfg.planner, self.planner_cfg, self.task.act_dim, self.seed + i)

    def _transitions(self) -> Transitions:
        # episode ids follow the order of collection, so each keeps its side of the held-out split
        return episode_transitions(np.concatenate([e.obs for e in self.data]),
                                   np.concatenate([e.actions for e in self.data]))

    def learn(self, collector: Collector, budget: Budget) -> Iterator[EpochStats]:
        while not budget.reached(self.epoch, collector.env_steps):
            success, returns = [], []
            n = max(self.cfg.rollouts_per_epoch, self.cfg.random_rollouts if self.epoch == 0 else 0)
            for _ in range(n):
                ep = collector.rollout(lambda o: self.act(o, explore=True))
                self.data.append(Episodes(*(None if f is None else f for f in ep[:7])))
                success.append(ep.success[:, -1])
                returns.append(ep.rewards.sum(1))
                if not self.fitted and len(self.data) >= max(1, self.cfg.random_rollouts):
                    break  # enough random data: fit, then plan for the rest of the epoch
            losses = self._fit()
            while len(success) < n:
                ep = collector.rollout(lambda o: self.act(o, explore=True))
                self.data.append(Episodes(*(None if f is None else f for f in ep[:7])))
                success.append(ep.success[:, -1])
                returns.append(ep.rewards.sum(1))
                losses = self._fit() if len(success) == n else losses
            self.epoch += 1
            yield EpochStats(self.epoch, collector.env_steps, float(np.mean(np.concatenate(success))),
                             float(np.mean(np.concatenate(returns))), losses)

    def _fit(self) -> dict[str, float]:
        if self.on_states:
            return {}
        stats = self.model.fit(self._transitions())
        self.fitted = True
        out = {"model_train_loss": stats.train_loss, "model_val_loss": stats.val_loss,
               "model_val_mse": stats.val_mse, "model_epochs": float(stats.epochs), **part_errors(self.task, stats)}
        out["planner_failures"] = float(sum(p.failures for p in self.planners))
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"model": self.model.state_dict() if hasattr(self.model, "state_dict") else None,
                "data": [tuple(e) for e in self.data], "fitted": self.fitted, "epoch": self.epoch,
                "gen": self.gen.get_state(), "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["model"] is not None:
            self.model.load_state_dict(state["model"])
        self.data = [Episodes(*e) for e in state["data"]]
        self.fitted, self.epoch = bool(state["fitted"]), int(state["epoch"])
        self.gen.set_state(state["gen"])
        self.rng.bit_generator.state = state["rng"]
