"""Optimisers over action sequences, by name: `make_planner("cem", cfg, act_dim, seed)`.

Every planner implements testbed.protocols.Planner: `plan(cost)` -> (H, A), `reset()` at an episode start.
The sampling planners (random, cem, icem, mppi) score (P, H, A) action sequences in [-1, 1] with the cost
closure -> (P,) costs; the casadi planner reads the problem the cost names (a PlanningProblem: start, goal,
model, task, shaping) and solves it as an NLP on the model's casadi form (CasadiPlanner; CasadiMPC is its
solver, for any symbolic dynamics and costs).

How an agent uses one: one planner per env (each keeps its own warm start), seeded seed + i;

    cfg = testbed.config.build(PLANNERS[name][0], overrides, "planner")   # ValueError -> UserError
    planners = [make_planner(name, cfg, task.act_dim, seed + i) for i in range(n_envs)]
    at an episode start:  for p in planners: p.reset()
    every env step:       plan = planners[i].plan(cost_i); action_i = plan[0]

where cost_i closes over env i's observation and goal and the model (particles averaged inside).
"""

from __future__ import annotations

from typing import Any

from planners.base import SamplingConfig, SamplingPlanner, shift
from planners.casadi_mpc import CasadiConfig, CasadiMPC, CasadiPlanner
from planners.cem import CEM, CEMConfig
from planners.icem import ICEM, ICEMConfig
from planners.mppi import MPPI, MPPIConfig
from planners.shooting import RandomConfig, RandomShooting
from testbed.errors import UserError

PLANNERS: dict[str, tuple[type, type]] = {
    "random": (RandomConfig, RandomShooting),
    "cem": (CEMConfig, CEM),
    "icem": (ICEMConfig, ICEM),
    "mppi": (MPPIConfig, MPPI),
    "casadi": (CasadiConfig, CasadiPlanner),
}
"""name -> (frozen config class, planner class); the class is called as cls(cfg, act_dim, seed)."""
PLANNER_CONFIGS: dict[str, type] = {name: cfg for name, (cfg, _) in PLANNERS.items()}
"""name -> config class (an agent's `planner.FIELD=VALUE` sets that class's fields)"""


def make_planner(name: str, cfg: Any | None, act_dim: int, seed: int = 0) -> Any:
    """The planner called `name`, with cfg (None = that planner's defaults) for act_dim actions.

    Raises UserError for an unknown name and ValueError for a config of another planner.
    """
    if name not in PLANNERS:
        raise UserError(f"unknown planner {name!r}; valid planners: {', '.join(PLANNERS)}")
    config_cls, planner_cls = PLANNERS[name]
    cfg = config_cls() if cfg is None else cfg
    if not isinstance(cfg, config_cls):
        raise ValueError(f"planner {name!r} takes a {config_cls.__name__}, not a {type(cfg).__name__}")
    return planner_cls(cfg, act_dim, seed)


__all__ = [
    "CEM", "ICEM", "MPPI", "PLANNERS", "PLANNER_CONFIGS", "CEMConfig", "CasadiConfig", "CasadiMPC", "CasadiPlanner",
    "ICEMConfig", "MPPIConfig", "RandomConfig", "RandomShooting", "SamplingConfig", "SamplingPlanner", "make_planner",
    "shift",
]
