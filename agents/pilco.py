"""PILCO (Deisenroth & Rasmussen 2011): GP dynamics, analytic policy evaluation, gradient policy search.

One epoch is one trial: run the current controller (a random one in epoch 1) for an episode in every
env of the collector, add the transitions to the data set, fit one GP per state dimension
(world_models.gp) on all data so far, then optimise the RBF controller against the expected
saturating cost of the moment-matched state distribution over the planning horizon (planners.pilco).
Run it with n_envs=1 for the paper's protocol of one trial per epoch.

Each supported task has a `Wiring`: how a modelled state is read from the observation, which parts
the controller and the GP see, and the cost. States, per task:

  dm-control cart-pole: x = (cart position, cart velocity, phi, phi velocity), phi the pole angle from
      its reset pose (swing-up: hanging down; balance: upright), read as atan2 of the observation's
      sin/cos and unwrapped along each episode, so a swing through +-pi stays continuous. The
      controller sees (x, x_dot, phi_dot, sin phi, cos phi); the GP sees (x_dot, phi_dot, sin phi,
      cos phi, action): the dynamics do not depend on the cart position away from the rail ends
      (+-1.8 m), and leaving it out lets the GP generalise along the rail instead of learning a short
      lengthscale from random trials that hit an end. The cost is the saturating cost of the pole
      tip's distance to its upright pose above the rail centre (pole length 1 m, width 0.5 m), as in
      PILCO's cart-pole.
  FetchReach: x = gripper position - goal (3,); the controller drives the three position actions (the
      gripper action stays 0); the cost is the saturating cost of |x| with width 0.1 m. The goal moves
      from episode to episode, so the initial distribution of x is broad (std 0.05 m added per axis).

The initial-state distribution is the mean and covariance of the first states of all trials so far,
plus init_std^2 on the diagonal (PILCO assumes a known N(mu_0, S_0)).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
import torch

from planners.pilco import GPParams, PilcoModel, RBFController, augment_points, optimise_policy, prepare
from testbed.collect import Collector
from testbed.config import STEP_SIZE, at_least, between, config_class, one_of
from testbed.registry import AgentSpec
from testbed.tasks import Task
from testbed.types import Budget, EpochStats, Obs
from world_models.gp import SUBSETS, GPConfig, GPRegressor


@config_class
class PilcoConfig:
    """Hyper-parameters of PILCO."""

    n_basis: Annotated[int, between(1, 1_000)] = 50
    """RBF basis functions of the controller (PILCO's cart-pole: 50)"""
    random_trials: Annotated[int, between(1, 10_000)] = 1
    """rollouts of uniformly random actions in epoch 1, before the first model is fitted"""
    plan_horizon: Annotated[int, at_least(0, 1_000)] = 0
    """steps of the expected-cost rollout; 0 = the task's default (cart-pole: its 40-step horizon; FetchReach:
    15 of its 50 steps, reaching takes fewer than 10)"""
    policy_iters: Annotated[int, between(1, 100_000)] = 100
    """L-BFGS iterations (or Adam steps) of the policy search per trial (PILCO's code: 150 line searches;
    40 left the cart-pole swing-up in a spinning local optimum in bench/pilco_cartpole.py)"""
    policy_optimizer: Annotated[str, one_of("lbfgs", "adam")] = "lbfgs"
    """lbfgs or adam"""
    policy_lr: Annotated[float, STEP_SIZE] = 0.01
    """Adam step size (L-BFGS uses its line search)"""
    gp_iters: Annotated[int, between(1, 100_000)] = 100
    """L-BFGS iterations of the GP marginal-likelihood fit"""
    gp_max_points: Annotated[int, between(1, 10_000)] = 400
    """training points of the GP at most; beyond it a subset (moment matching costs N^2 per step)"""
    gp_subset: Annotated[str, one_of(*SUBSETS)] = "random"
    """which gp_max_points points the GP keeps when there are more: random, or recent (the latest trials')"""
    gp_inducing: Annotated[int, at_least(0, 1_000)] = 0
    """inducing points of a sparse FITC GP; 0 = exact GP on up to gp_max_points points"""
    cost_width: Annotated[float, at_least(0)] = 0.0
    """sigma_c of the saturating cost; 0 = the task's default (cart-pole 0.5 m, FetchReach 0.1 m)"""
    init_std: Annotated[float, at_least(0)] = 0.0
    """std added to every dimension of the initial-state distribution fitted to the trials' first states;
    0 = the task's default (cart-pole 0.1; FetchReach 0.05, about the spread of its goals)"""


@dataclass(frozen=True)
class Wiring:
    """How PILCO sees one task: `states` maps observations (B, T, D) and goals (B, T, G) to modelled
    states (B, T, S); the controller drives the env's action dims `act_idx`; `model` wires the state
    through the controller, GP and cost (planners.pilco.PilcoModel); `init_std` is added to the initial
    state's std; `plan_horizon` is the default length of the expected-cost rollout (0 = the task horizon)."""

    states: Callable[[np.ndarray, np.ndarray], np.ndarray]
    act_idx: tuple[int, ...]
    model: PilcoModel
    init_std: float
    plan_horizon: int = 0


def _cartpole(ref: float, length: float = 1.0, width: float = 0.5) -> Wiring:
    """dm-control cart-pole: obs (x, cos t, sin t, x_dot, t_dot), t = 0 upright; phi = t - ref."""

    def states(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        phi = np.arctan2(obs[..., 2], obs[..., 1]) - ref
        phi = np.unwrap((phi + np.pi) % (2 * np.pi) - np.pi, axis=-1)
        return np.stack([obs[..., 0], obs[..., 3], phi, obs[..., 4]], -1)

    # tip error (x + l sin t, l cos t - l) is affine in z = (x, sin phi, cos phi): e = C z - C target
    cr, sr = np.cos(ref), np.sin(ref)
    c = np.array([[1.0, length * cr, length * sr], [0.0, -length * sr, length * cr]])
    target = np.linalg.lstsq(c, np.array([0.0, length]), rcond=None)[0]
    model = PilcoModel(state_dim=4, angle_idx=(2,), policy_idx=(0, 1, 3, 4, 5), dyn_idx=(1, 3, 4, 5),
                       cost_idx=(0, 4, 5), cost_target=tuple(target.tolist()),
                       cost_weight=tuple(map(tuple, (c.T @ c).tolist())), cost_width=width)
    return Wiring(states, (0,), model, 0.1)


def _reach_states(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    return obs[..., :3] - goal


_REACH = Wiring(_reach_states, (0, 1, 2), PilcoModel(3, (), (0, 1, 2), (0, 1, 2), (0, 1, 2), (0.0, 0.0, 0.0),
                                                      ((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)), 0.1), 0.05, 15)

WIRINGS: dict[str, Wiring] = {
    "dmc:cartpole-swingup": _cartpole(np.pi),
    "dmc:cartpole-balance": _cartpole(0.0),
    "FetchReach": _REACH,
    "FetchReach-dense": _REACH,
}
"""The tasks PILCO serves, by task name."""


def supports(task: Task) -> bool:
    return task.name in WIRINGS


class PilcoAgent:
    """PILCO in the epoch protocol; see the module docstring. `act` runs the RBF controller."""

    def __init__(self, task: Task, cfg: PilcoConfig, seed: int = 0) -> None:
        if not supports(task):
            raise ValueError(f"PILCO has no state wiring for task {task.name!r}; it serves {', '.join(WIRINGS)}")
        self.task, self.cfg = task, cfg
        w = WIRINGS[task.name]
        self.model = w.model if not cfg.cost_width else PilcoModel(**{**w.model.__dict__, "cost_width": cfg.cost_width})
        self.wiring, self.init_std = w, cfg.init_std or w.init_std
        self.horizon = cfg.plan_horizon or w.plan_horizon or task.horizon
        self.gen = torch.Generator().manual_seed(seed)
        self.rng = np.random.default_rng([seed, 17])
        self.seed = seed
        n_in = len(self.model.policy_idx)
        self.policy = RBFController(cfg.n_basis, n_in, torch.ones(len(w.act_idx), dtype=torch.float64), self.gen)
        self.policy_ready = False
        self.states: list[np.ndarray] = []  # per trial batch: (B, T+1, S)
        self.actions: list[np.ndarray] = []  # (B, T, A_controlled)
        self.epoch = 0

    # acting -------------------------------------------------------------------------------------
    def _policy_input(self, x: torch.Tensor) -> torch.Tensor:
        return augment_points(x, self.model.angle_idx)[..., list(self.model.policy_idx)]

    def act(self, obs: Obs, *, explore: bool) -> np.ndarray:
        """Controller actions (B, act_dim); dims the controller does not drive are 0. explore is ignored:
        PILCO explores through its model's uncertainty, not through action noise."""
        o = np.asarray(obs["observation"], np.float64)
        x = self.wiring.states(o[:, None], np.asarray(obs["desired_goal"], np.float64)[:, None])[:, 0]
        out = np.zeros((o.shape[0], self.task.act_dim), np.float32)
        with torch.no_grad():
            u = self.policy(self._policy_input(torch.from_numpy(x))).numpy()
        out[:, list(self.wiring.act_idx)] = u
        return out

    def _random(self, obs: Obs) -> np.ndarray:
        b = obs["observation"].shape[0]
        out = np.zeros((b, self.task.act_dim), np.float32)
        out[:, list(self.wiring.act_idx)] = self.rng.uniform(-1, 1, (b, len(self.wiring.act_idx)))
        return out

    # learning -----------------------------------------------------------------------------------
    def _record(self, collector: Collector, policy: Callable[[Obs], np.ndarray]) -> tuple[float, float]:
        ep = collector.rollout(policy)
        goals = np.concatenate([ep.desired, ep.desired[:, -1:]], 1)  # goals are constant in an episode
        self.states.append(self.wiring.states(ep.obs.astype(np.float64), goals.astype(np.float64)))
        self.actions.append(ep.actions[..., list(self.wiring.act_idx)].astype(np.float64))
        return float(ep.success[:, -1].mean()), float(ep.rewards.sum(1).mean())

    def _dataset(self) -> tuple[np.ndarray, np.ndarray]:
        """GP inputs (N, |dyn_idx| + A) and targets, the state deltas (N, S), over all trials."""
        s = np.concatenate(self.states)
        a = np.concatenate(self.actions)
        z = augment_points(torch.from_numpy(s[:, :-1]), self.model.angle_idx).numpy()[..., list(self.model.dyn_idx)]
        x = np.concatenate([z, a], -1).reshape(-1, z.shape[-1] + a.shape[-1])
        return x, (s[:, 1:] - s[:, :-1]).reshape(-1, s.shape[-1])

    def _fit(self) -> tuple[GPParams, dict[str, float]]:
        cfg = self.cfg
        gp = GPRegressor(GPConfig(inducing=cfg.gp_inducing, max_points=cfg.gp_max_points, subset=cfg.gp_subset,
                                  iters=cfg.gp_iters, val_fraction=0.1), seed=self.seed + self.epoch)
        stats = gp.fit_xy(*self._dataset())
        params = GPParams(gp.X, gp.beta, gp.iK, gp.lengthscales, gp.signal_var, gp.y_mean)
        return prepare(params), {"gp_nll": stats.train_loss, "gp_val_mse": stats.val_mse,
                                 "gp_points": float(gp.X.shape[0])}

    def _initial_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        x0 = np.concatenate([s[:, 0] for s in self.states])  # (n_trials, S)
        m0 = x0.mean(0)
        s0 = np.cov(x0.T).reshape(len(m0), len(m0)) if len(x0) > 1 else np.zeros((len(m0), len(m0)))
        s0 = s0 + np.diag(np.full(len(m0), self.init_std**2))
        return torch.from_numpy(m0), torch.from_numpy(s0)

    def _init_policy(self) -> None:
        """Centres on observed controller inputs, lengthscales at their spread (PILCO draws them near x_0)."""
        s = np.concatenate(self.states).reshape(-1, self.model.state_dim)
        inputs = self._policy_input(torch.from_numpy(s))
        idx = torch.from_numpy(self.rng.choice(len(inputs), self.cfg.n_basis, replace=len(inputs) < self.cfg.n_basis))
        std = inputs.std(0).clamp_min(1e-3)
        with torch.no_grad():
            self.policy.centers.copy_(inputs[idx])
            self.policy.log_lengthscales.copy_(std.log().expand_as(self.policy.log_lengthscales))
        self.policy_ready = True

    def learn(self, collector: Collector, budget: Budget) -> Iterator[EpochStats]:
        while not budget.reached(self.epoch, collector.env_steps):
            results = [self._record(collector, self._random) for _ in range(self.cfg.random_trials)] \
                if self.epoch == 0 else [self._record(collector, lambda o: self.act(o, explore=True))]
            start = time.perf_counter()
            dynamics, losses = self._fit()
            gp_s = time.perf_counter() - start
            if not self.policy_ready:
                self._init_policy()
            m0, s0 = self._initial_state()
            res = optimise_policy(self.policy, m0, s0, dynamics, self.model, self.horizon, self.cfg.policy_iters,
                                  self.cfg.policy_lr, self.cfg.policy_optimizer)
            self.epoch += 1
            losses.update({"expected_cost_before": res.cost_before, "expected_cost": res.cost_after,
                           "policy_evals": float(res.evaluations), "gp_s": gp_s, "policy_s": res.seconds})
            yield EpochStats(self.epoch, collector.env_steps, float(np.mean([r[0] for r in results])),
                             float(np.mean([r[1] for r in results])), losses)

    # checkpoints --------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.state_dict(), "policy_ready": self.policy_ready,
                "states": [s.copy() for s in self.states], "actions": [a.copy() for a in self.actions],
                "gen": self.gen.get_state(), "rng": self.rng.bit_generator.state, "epoch": self.epoch}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.policy_ready = bool(state["policy_ready"])
        self.states = [np.asarray(s) for s in state["states"]]
        self.actions = [np.asarray(a) for a in state["actions"]]
        self.gen.set_state(state["gen"])
        self.rng.bit_generator.state = state["rng"]
        self.epoch = int(state["epoch"])


PILCO_SPEC = AgentSpec("pilco", "model-based", "PILCO: GP dynamics, moment matching, RBF policy search "
                       "(dmc cart-pole, FetchReach)", PilcoConfig,
                       lambda task, cfg, seed: PilcoAgent(task, cfg, seed), supports=supports)
"""The registry entry; agents/__init__.py registers it."""
