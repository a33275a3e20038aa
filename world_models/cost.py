"""The goal-aware planning cost: a closure over the model, the current observation and the goal.

cost(actions (P, H, A)) -> (P,) = minus the mean over particles of the summed task reward between
model.achieved(predicted obs after each action) and the goal. Each sequence is repeated
`particles` times (rows p * particles + k), so B = P * particles rows go through the model; with
tsinf propagation (row i uses elite i mod n_elites) a sequence's particles are spread over elites.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
import torch
from torch import Tensor

from testbed.config import at_least, between, config_class, one_of
from testbed.protocols import WorldModel
from testbed.tasks import Task, make_gym_env
from world_models import reward as R
from world_models.common import model_device
from world_models.rollout import rollout

SHAPINGS = ("none", "dense", "reach")
PARTICLES = between(1, 1_000)
"""model rollouts per action sequence: every one of them goes through the model"""
RISK = at_least(0)
"""the pessimism weight on the particles' spread"""


@config_class
class CostConfig:
    """How the planning cost scores predicted trajectories."""

    particles: Annotated[int, PARTICLES] = 20
    """model rollouts per action sequence (PETS: 20); deterministic models need 1"""
    shaping: Annotated[str, one_of(*SHAPINGS)] = "reach"
    """none: the task's own reward; dense: on a sparse task, also subtract the goal distance every
    step (Fetch: the Euclidean distance, Hand: 10 * position + rotation distance), so planners get
    a signal before any sample reaches the goal; a dense task is unchanged; reach: dense, and on the
    tasks with an object (Push, Slide, PickAndPlace) also subtract the gripper's distance to where
    it should be (see reach_target) every step, so the planner goes to the object before any
    sampled sequence has moved it"""

    risk: Annotated[float, RISK] = 0.0
    """pessimism: every step also pays risk x the spread (std over a sequence's particles, in metres)
    of the predicted achieved goal, so plans keep away from where the ensemble's members disagree;
    0 is plain PETS"""


CLEARANCE = 0.01
"""metres of air between the shut fingers and the object at the reach target"""
HOVER = 0.06
"""metres above the object's centre at which the gripper travels until it is behind the object"""
DESCEND_WITHIN = 0.02
"""horizontal metres from the spot behind the object inside which the target comes down to the object's height"""


@functools.cache
def standoff(env_id: str) -> float:
    """How far behind the object's centre (horizontally) the grip site sits when the shut fingers just clear
    it: the object's horizontal half-size plus the fingers' largest horizontal half-extent about the grip
    site, plus CLEARANCE; read from the MuJoCo model of `env_id` (geom object0 and the finger geoms)."""
    import mujoco

    env = make_gym_env(env_id)
    env.reset(seed=0)
    m, d = env.unwrapped.model, env.unwrapped.data
    grip = d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "robot0:grip")][:2]
    reach = 0.0
    for g in range(m.ngeom):
        if "finger" in (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""):
            corners = np.array(list(itertools.product((-1, 1), repeat=3))) * m.geom_size[g]  # (8, 3)
            world = d.geom_xpos[g] + corners @ d.geom_xmat[g].reshape(3, 3).T
            reach = max(reach, float(np.abs(world[:, :2] - grip).max()))
    obj = m.geom_size[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object0")]
    env.close()
    return float(obj[0]) + reach + CLEARANCE  # box: half side; cylinder (Slide's puck): radius


def reach_target(task: Task, achieved: Tensor, goal: Tensor, gripper: Tensor) -> Tensor:
    """Where reach shaping draws the gripper: the object's centre when it can grasp it (PickAndPlace); else
    behind the object on the horizontal line from the goal, `standoff` from its centre so the fingers sit
    outside it, and until the gripper is within DESCEND_WITHIN of that spot, HOVER above it, so the way
    there passes over the object, never through it (Push, Slide; as the scripted expert moves).
    achieved (..., 3), goal (3,) or broadcastable to achieved, gripper (..., 3) -> (..., 3)."""
    if task.grasps:
        return achieved
    away = (achieved - goal)[..., :2]
    away = away / torch.linalg.vector_norm(away, dim=-1, keepdim=True).clamp(min=1e-6)
    behind = achieved[..., :2] + standoff(task.env_id) * away
    far = torch.linalg.vector_norm(gripper[..., :2] - behind, dim=-1, keepdim=True)
    lift = HOVER * torch.sigmoid((far - DESCEND_WITHIN) / 0.0025)  # ~0 within 1 cm, ~HOVER beyond 3 cm
    return torch.cat([behind, achieved[..., 2:] + lift], dim=-1)


BatchedCost = Callable[[Tensor, Tensor], Tensor]
"""cost(actions (P, H, A), env (P,) int) -> (P,): the cost of each sequence planned from start env[p]."""


def make_cost(model: WorldModel, task: Task, obs: Any, goal: Any, particles: int = CostConfig.particles,
              shaping: str = CostConfig.shaping, generator: torch.Generator | None = None,
              risk: float = CostConfig.risk, gamma: float = 1.0,
              terminal: Callable[[Tensor], Tensor] | None = None) -> GoalCost:
    """The cost closure for planning from `obs` (D,) (a simulator state for the mujoco model)
    towards `goal` (G,); see the module docstring and CostConfig for particles, shaping and risk.
    With `terminal` (predicted obs (B, D) -> value (B,), e.g. a learned critic) the score of a sequence is
    sum_t gamma^t r_t + gamma^H terminal(obs_H), as TD-MPC and LOOP score their plans (gamma 1 and no
    terminal: the plain sum of rewards).

    A model whose `deterministic` attribute is true (mlp, mujoco, gp with step_mode mean, ensemble
    with propagation mean) gives identical particles, so it is rolled out once per sequence."""
    starts, goals = np.asarray(obs)[None], np.asarray(goal)[None]
    value = None if terminal is None else (lambda s, g: terminal(s))
    batched = make_batched_cost(model, task, starts, goals, particles, shaping, generator, risk, gamma, value)
    return GoalCost(lambda actions: batched(actions, torch.zeros(actions.shape[0], dtype=torch.long)),
                    starts[0], goals[0], model, task, shaping)


@dataclass(frozen=True)
class GoalCost:
    """A TrajectoryCost, (P, H, A) sequences -> (P,) costs, that also names the problem it scores, for a
    planner that writes the problem in its own form (casadi's NLP, from the model's casadi expression and the
    goal distance): where planning starts `start` (D,), the goal `goal` (G,), the model, the task and the
    shaping the score was made with."""

    score: Callable[[Tensor], Tensor]
    start: np.ndarray
    goal: np.ndarray
    model: WorldModel
    task: Task
    shaping: str

    def __call__(self, actions: Tensor) -> Tensor:
        return self.score(actions)


def make_batched_cost(model: WorldModel, task: Task, obs: Any, goal: Any, particles: int = CostConfig.particles,
                      shaping: str = CostConfig.shaping, generator: torch.Generator | None = None,
                      risk: float = CostConfig.risk, gamma: float = 1.0,
                      terminal: Callable[[Tensor, Tensor], Tensor] | None = None) -> BatchedCost:
    """make_cost for E planning problems at once, so the plans of E envs share one model rollout:
    starts `obs` (E, D), goals `goal` (E, G); the closure takes the sequences (P, H, A) and the problem
    each belongs to, env (P,), and `terminal` takes the predicted obs (B, D) and their goals (B, G).
    The rollout runs on the model's device; the costs come back on the CPU, where the planners sample."""
    cfg = CostConfig(particles, shaping, risk)  # validates
    R.require_goals(task)
    n_part = 1 if getattr(model, "deterministic", False) else cfg.particles
    dtype, device = getattr(model, "dtype", torch.float32), model_device(model)
    obs_t = torch.as_tensor(np.asarray(obs), dtype=dtype, device=device)
    goal_t = torch.as_tensor(np.asarray(goal), dtype=dtype, device=device)
    if goal_t.ndim != 2 or goal_t.shape[1] != task.goal_dim or obs_t.shape[0] != goal_t.shape[0]:
        raise ValueError(f"goals must be (E, {task.goal_dim}) for {task.name}, one per start; got "
                         f"{tuple(goal_t.shape)} for {obs_t.shape[0]} starts")
    dense = cfg.shaping != "none" and task.reward_type == "sparse"
    reach = cfg.shaping == "reach" and task.gripper_slice is not None

    @torch.no_grad()
    def cost(actions: Tensor, env: Tensor) -> Tensor:
        p = actions.shape[0]
        acts = actions.to(device, dtype).repeat_interleave(n_part, dim=0)  # (P * particles, H, A)
        rows = env.to(device).repeat_interleave(n_part)
        traj = rollout(model, obs_t[rows], acts, generator)
        ach = model.achieved(traj[:, 1:])  # (B, H, G)
        goals = goal_t[rows]
        g = goals[:, None]  # (B, 1, G), against every step
        r = R.reward(task, ach, g)
        if dense:
            r = r - R.goal_distance(task, ach, g)
        if reach:
            grip = model.gripper(traj[:, 1:])
            r = r - torch.linalg.vector_norm(grip - reach_target(task, ach, g, grip), dim=-1)
        h = r.shape[1]
        if gamma != 1.0:
            r = r * gamma ** torch.arange(h, dtype=r.dtype, device=r.device)
        score = r.sum(1)
        if terminal is not None:
            score = score + gamma**h * terminal(traj[:, -1], goals).to(score)
        out = -score.view(p, n_part).mean(1)
        if cfg.risk and n_part > 1:
            spread = ach.reshape(p, n_part, *ach.shape[1:]).std(1)  # (P, H, G)
            out = out + cfg.risk * torch.linalg.vector_norm(spread, dim=-1).sum(1)
        return out.to("cpu", torch.float32)

    return cost
