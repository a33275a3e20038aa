"""Gradient-based MPC: multiple-shooting trajectory optimisation with IPOPT through casadi.

Decision variables are the states X (D, H+1) and actions U (A, H); the constraints are
X[:, 0] = x0, X[:, h+1] = f(X[:, h], U[:, h]) and -1 <= U <= 1; the objective is
sum_h stage_cost(X[:, h], U[:, h], goal) + terminal_cost(X[:, H], goal). The NLP is built once per
planner (model and horizon fixed) with x0 and goal as parameters, and re-solved each step from the
previous solution shifted by one step. When IPOPT does not report success (or raises), the planner
returns its previous plan shifted and counts the failure in `failures`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any

import casadi as ca
import numpy as np

from planners.base import SHIFT_FILLS
from testbed.config import above, at_least, between, config_class, one_of
from testbed.protocols import PlanningProblem

Dynamics = Callable[[ca.MX, ca.MX], ca.MX]
"""f(x (D,), u (A,)) -> next x (D,), a casadi expression (a learned MLP, a linear model, ...)."""
StageCost = Callable[[ca.MX, ca.MX, ca.MX], ca.MX]
"""c(x (D,), u (A,), goal (G,)) -> scalar."""
TerminalCost = Callable[[ca.MX, ca.MX], ca.MX]
"""c_T(x (D,), goal (G,)) -> scalar."""

SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
HESSIANS = ("exact", "limited-memory")


@config_class
class CasadiConfig:
    """IPOPT multiple-shooting MPC over a symbolic dynamics model."""

    horizon: Annotated[int, between(1, 1_000)] = 10
    """planning horizon H, in env steps"""
    max_iter: Annotated[int, between(1, 1_000_000)] = 100
    """IPOPT iterations per solve; a solve that hits it counts as a failure"""
    time_limit: Annotated[float, at_least(0)] = 0.0
    """IPOPT wall-clock limit per solve in seconds (max_wall_time); 0 = none"""
    tol: Annotated[float, above(0)] = 1e-6
    """IPOPT convergence tolerance"""
    hessian: Annotated[str, one_of(*HESSIANS)] = "exact"
    """exact (casadi's second derivatives) or limited-memory (L-BFGS, cheaper per iteration)"""
    shift_fill: Annotated[str, one_of(*SHIFT_FILLS)] = "zero"
    """warm start: the action appended after shifting the last plan: zero or repeat"""


@dataclass(frozen=True)
class SolveInfo:
    """What the last solve did: IPOPT's return status, its iterations, wall seconds, success."""

    status: str
    iterations: int
    seconds: float
    success: bool


class CasadiMPC:
    """solve(x0 (D,), goal (G,)) -> (H, A) in [-1, 1]; `reset()` at an episode start.

    `dynamics`, `stage_cost` and `terminal_cost` are called once, on casadi symbols, when the NLP is
    built. `seed` is accepted for the registry's uniform signature; the solver is deterministic.
    """

    def __init__(self, cfg: CasadiConfig, act_dim: int, seed: int = 0, *, obs_dim: int, goal_dim: int,
                 dynamics: Dynamics, stage_cost: StageCost, terminal_cost: TerminalCost | None = None) -> None:
        if min(act_dim, obs_dim, goal_dim) < 1:
            raise ValueError(f"act_dim, obs_dim and goal_dim must be >= 1, not {act_dim}, {obs_dim}, {goal_dim}")
        self.cfg, self.act_dim, self.obs_dim, self.goal_dim = cfg, act_dim, obs_dim, goal_dim
        self.failures = 0
        """solves that did not succeed (the shifted previous plan was returned instead)"""
        self.solves = 0
        self.last: SolveInfo | None = None
        x, u, g = ca.MX.sym("x", obs_dim), ca.MX.sym("u", act_dim), ca.MX.sym("goal", goal_dim)
        self._f = ca.Function("f", [x, u], [dynamics(x, u)])
        stage = ca.Function("stage", [x, u, g], [stage_cost(x, u, g)])
        final = ca.Function("final", [x, g], [terminal_cost(x, g) if terminal_cost else ca.MX(0)])
        self._rollout = self._f.mapaccum("rollout", cfg.horizon)  # (x0 (D,), U (A, H)) -> X[:, 1:] (D, H)
        self._solver, self._lbx, self._ubx, self._ng = self._build(stage, final)
        self.reset()

    def _build(self, stage: ca.Function, final: ca.Function) -> tuple[ca.Function, np.ndarray, np.ndarray, int]:
        """The NLP over w = [vec(X); vec(U)] with parameters p = [x0; goal], and the bounds on w."""
        cfg, d, a, h = self.cfg, self.obs_dim, self.act_dim, self.cfg.horizon
        xs, us = ca.MX.sym("X", d, h + 1), ca.MX.sym("U", a, h)
        x0, goal = ca.MX.sym("x0", d), ca.MX.sym("goal", self.goal_dim)
        defects = xs[:, 1:] - self._f.map(h)(xs[:, :-1], us)
        constraints = ca.vertcat(xs[:, 0] - x0, ca.vec(defects))
        objective = ca.sum2(stage.map(h)(xs[:, :-1], us, ca.repmat(goal, 1, h))) + final(xs[:, h], goal)
        nlp = {"x": ca.vertcat(ca.vec(xs), ca.vec(us)), "p": ca.vertcat(x0, goal), "f": objective, "g": constraints}
        opts: dict[str, Any] = {
            "print_time": False, "error_on_fail": False, "show_eval_warnings": False, "calc_lam_p": False,
            "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": cfg.max_iter, "ipopt.tol": cfg.tol,
            "ipopt.hessian_approximation": cfg.hessian,
        }
        if cfg.time_limit > 0:
            opts["ipopt.max_wall_time"] = cfg.time_limit
        solver = ca.nlpsol("mpc", "ipopt", nlp, opts)
        n_x = d * (h + 1)
        lbx = np.concatenate([np.full(n_x, -np.inf), np.full(a * h, -1.0)])
        ubx = np.concatenate([np.full(n_x, np.inf), np.full(a * h, 1.0)])
        return solver, lbx, ubx, int(constraints.shape[0])

    def reset(self) -> None:
        """Forget the warm start (call at an episode start); the failure counter is kept."""
        self._X: np.ndarray | None = None  # (D, H+1) predicted states of the last plan
        self._U: np.ndarray | None = None  # (A, H) last plan

    @property
    def states(self) -> np.ndarray | None:
        """(H+1, D): the states the last plan predicts (its initial guess after a failure), or None."""
        return None if self._X is None else self._X.T.copy()

    def rollout(self, x0: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """States the model predicts from x0 (D,) under actions (H, A): (H+1, D)."""
        nxt = np.asarray(self._rollout(np.asarray(x0, float), np.asarray(actions, float).T))
        return np.concatenate([np.asarray(x0, float)[None], nxt.T])

    def initial_guess(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where the next solve starts: states (H+1, D) and actions (H, A).

        After a plan: its actions shifted by one step (the last one zero or repeated), its states
        shifted with the last one predicted by the model and the first one replaced by x0. After a
        reset: zero actions and the states the model predicts under them.
        """
        x0 = np.asarray(x0, float)
        if self._U is None or self._X is None:
            u = np.zeros((self.cfg.horizon, self.act_dim))
            return self.rollout(x0, u), u
        last_u = self._U[:, -1] if self.cfg.shift_fill == "repeat" else np.zeros(self.act_dim)
        u = np.concatenate([self._U[:, 1:], last_u[:, None]], axis=1)
        last_x = np.asarray(self._f(self._X[:, -1], last_u)).reshape(-1)
        xs = np.concatenate([self._X[:, 1:], last_x[:, None]], axis=1)
        xs[:, 0] = x0
        return xs.T, u.T

    def solve(self, x0: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Solve from observation x0 (D,) towards goal (G,): the action sequence (H, A) in [-1, 1]."""
        x0, goal = np.asarray(x0, float).reshape(-1), np.asarray(goal, float).reshape(-1)
        if x0.shape != (self.obs_dim,) or goal.shape != (self.goal_dim,):
            raise ValueError(f"x0 and goal must have shapes ({self.obs_dim},) and ({self.goal_dim},), "
                             f"not {x0.shape} and {goal.shape}")
        xs, us = self.initial_guess(x0)
        w0 = np.concatenate([xs.reshape(-1), us.reshape(-1)])  # vec is column-major: X[:, 0], X[:, 1], ...
        start = time.perf_counter()
        try:
            sol = self._solver(x0=w0, p=np.concatenate([x0, goal]), lbx=self._lbx, ubx=self._ubx, lbg=0.0, ubg=0.0)
            stats = self._solver.stats()
            status, iters = str(stats["return_status"]), int(stats.get("iter_count", 0))
            w = np.asarray(sol["x"]).reshape(-1)
            ok = status in SUCCESS and bool(np.isfinite(w).all())
        except RuntimeError as e:  # casadi raises on evaluation errors it cannot recover from
            status, iters, ok, w = f"exception: {e}".splitlines()[0], 0, False, w0
        self.solves += 1
        self.last = SolveInfo(status, iters, time.perf_counter() - start, ok)
        if ok:
            n_x = self.obs_dim * (self.cfg.horizon + 1)
            xs = w[:n_x].reshape(self.cfg.horizon + 1, self.obs_dim)
            us = np.clip(w[n_x:].reshape(self.cfg.horizon, self.act_dim), -1.0, 1.0)
        else:
            self.failures += 1
        self._X, self._U = xs.T.copy(), us.T.copy()
        return us.astype(np.float32)


EFFORT = 1e-3
"""weight of the squared actions in the goal stage cost"""


def goal_stage_cost(task: Any, shaping: str) -> StageCost:
    """The stage cost of a goal task as a casadi expression: the squared distance of the achieved goal to the
    goal plus EFFORT x the squared actions; with shaping reach on a task with an object (a gripper slice), also
    the squared distance of the gripper to the object. The sampling planners' reach cost steers the gripper
    to a spot behind the object (world_models.cost.reach_target); this one to the object itself."""
    if shaping == "none":
        raise ValueError("planner casadi needs a cost with a gradient: shaping dense or reach, not none (the "
                         "sparse reward)")
    lo, hi = task.achieved_slice
    grip = task.gripper_slice if shaping == "reach" else None

    def stage(x: Any, u: Any, goal: Any) -> Any:
        cost = ca.sumsqr(x[lo:hi] - goal) + EFFORT * ca.sumsqr(u)
        return cost if grip is None else cost + ca.sumsqr(x[grip[0]:grip[1]] - x[lo:hi])

    return stage


class CasadiPlanner:
    """The registry's `casadi` planner, a testbed.protocols.Planner: plan(cost) -> (H, A) for a cost that names
    its problem (a PlanningProblem, as world_models.cost.make_cost gives) on a model with a casadi form
    (`to_casadi`: the mlp). It builds a CasadiMPC from the model and the task's goal stage cost at its first
    plan and again whenever the model's weights changed since (`model.fits`); reset() forgets the warm start.
    `failures` counts the solves over all its NLPs that fell back to the shifted previous plan."""

    def __init__(self, cfg: CasadiConfig, act_dim: int, seed: int = 0) -> None:
        self.cfg, self.act_dim, self.seed = cfg, act_dim, seed
        self.mpc: CasadiMPC | None = None
        self._built_for: tuple[int, int] | None = None
        self._earlier_failures = 0

    @property
    def failures(self) -> int:
        return self._earlier_failures + (self.mpc.failures if self.mpc is not None else 0)

    def reset(self) -> None:
        if self.mpc is not None:
            self.mpc.reset()

    def plan(self, cost: PlanningProblem) -> np.ndarray:
        model = cost.model
        if not hasattr(model, "to_casadi"):
            raise ValueError(f"planner casadi needs a model with a casadi form (mlp), not {type(model).__name__}")
        version = (id(model), model.fits)
        if self.mpc is None or version != self._built_for:
            self._earlier_failures = self.failures
            task = cost.task
            self.mpc = CasadiMPC(self.cfg, self.act_dim, self.seed, obs_dim=task.obs_dim, goal_dim=task.goal_dim,
                                 dynamics=model.to_casadi, stage_cost=goal_stage_cost(task, cost.shaping))
            self._built_for = version
        return self.mpc.solve(np.asarray(cost.start, float), np.asarray(cost.goal, float))
