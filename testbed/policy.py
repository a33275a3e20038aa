"""A trained run's policy from Python, as Stable-Baselines3 users expect a model:

    policy = testbed.load_policy("runs/FetchReach__ddpg_her__0__...")   # a run folder or an exported file
    action = policy.predict(obs, deterministic=True)                    # one gymnasium observation dict

Every run folder holds `policy.pt` beside its checkpoint (written with it after every epoch): the run's
resolved config and the agent's state without what only learning needs (replays, optimisers, target
networks, collected data, random streams), so loading it reads megabytes where a checkpoint may hold a
GB-sized replay. `testbed export RUN --out FILE` writes the same into one file to hand on. Agents that learn
from demos are rebuilt from their config, so their dataset must be in the local Minari store.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from testbed import runs
from testbed.errors import MISFIT, UserError, why
from testbed.tasks import Task

LEARNING_ONLY = frozenset({"replay", "data", "actor_opt", "critic_opt", "extra_opt", "opt", "targets", "rng",
                           "gen", "demo_replay", "demos"})
"""agent-state keys acting does not read: left out of policy files, taken from a fresh agent on loading"""
FORMAT = 1
KEYS = ("observation", "achieved_goal", "desired_goal")


def policy_state(run_config: dict[str, Any], agent_state: dict[str, Any]) -> dict[str, Any]:
    """What a policy file holds: the run's config and the agent state acting needs."""
    return {"format": FORMAT, "config": run_config,
            "agent": {k: v for k, v in agent_state.items() if k not in LEARNING_ONLY}}


def save_policy(path: Path, run_config: dict[str, Any], agent_state: dict[str, Any]) -> None:
    """The policy file at `path`, written atomically."""
    runs.save_torch(runs.to_storage(policy_state(run_config, agent_state)), path)


@dataclass
class Policy:
    """A trained agent that acts: `predict` takes one observation dict of its task's gymnasium env (or a batch
    with a leading axis) and returns the action (A,) (or (B, A))."""

    task: Task
    agent_name: str
    agent: Any
    config: dict[str, Any]

    def predict(self, obs: Mapping[str, Any], deterministic: bool = True, episode_start: bool = False) -> np.ndarray:
        """episode_start: this observation is an episode's first (a planning agent forgets its last plan)."""
        missing = [k for k in KEYS if k not in obs]
        if missing:
            raise UserError(f"predict takes a goal observation with {', '.join(KEYS)}; missing {', '.join(missing)}")
        single = np.ndim(obs["observation"]) == 1
        batch = {k: np.asarray(obs[k], np.float64)[None] if single else np.asarray(obs[k], np.float64) for k in KEYS}
        if episode_start:
            batch["step"] = np.zeros(len(batch["observation"]), np.int64)
        action = np.asarray(self.agent.act(batch, explore=not deterministic), np.float32)
        return action[0] if single else action


def load_policy(path: str | Path) -> Policy:
    """The policy of a run folder (its policy.pt, else its checkpoint) or of a file `testbed export` wrote."""
    from testbed.loop import make_agent, run_from_config

    path = Path(path)
    if path.is_dir():
        state = _read(path / "policy.pt") if (path / "policy.pt").exists() else _from_checkpoint(path)
    elif path.exists():
        state = _read(path)
    else:
        raise UserError(f"no run folder or policy file at {path}")
    run = run_from_config(state["config"], path)
    agent = make_agent(run)
    if getattr(agent, "on_states", False):
        raise UserError(f"{path}: {run.spec.name} plans on the simulator's own state, which a gymnasium "
                        "observation does not carry; it cannot act from predict(obs)")
    try:
        agent.load_state_dict({**agent.state_dict(), **state["agent"]})
    except (KeyError, RuntimeError, ValueError, TypeError):
        raise UserError(f"{path}: the policy does not fit agent {run.spec.name!r}" + MISFIT) from None
    return Policy(run.task, run.spec.name, agent, state["config"])


def export(run_dir: Path, out: Path) -> Path:
    """Write run_dir's policy into one file `out` (which must not exist); load_policy reads it."""
    if out.exists():
        raise UserError(f"--out {out} exists; choose another file (nothing was overwritten)")
    if not out.parent.is_dir():
        raise UserError(f"--out {out}: folder {out.parent} does not exist")
    state = _read(run_dir / "policy.pt") if (run_dir / "policy.pt").exists() else _from_checkpoint(run_dir)
    runs.save_torch(runs.to_storage(state), out)
    return out


def _from_checkpoint(run_dir: Path) -> dict[str, Any]:
    """A policy state from a run folder without policy.pt (runs from before it existed): its checkpoint."""
    if not (run_dir / "config.json").exists():
        raise UserError(f"{run_dir} holds no run (no config.json)")
    return policy_state(runs.read_config(run_dir), runs.load_checkpoint(run_dir)["agent"])


def _read(path: Path) -> dict[str, Any]:
    try:
        state = runs.from_storage(torch.load(path, map_location="cpu", weights_only=False))
    except Exception as e:  # a damaged or foreign file: torch raises many kinds
        raise UserError(f"{path} is not a readable policy file ({why(e)})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT or "config" not in state or "agent" not in state:
        raise UserError(f"{path} is not a testbed policy file (export one with `testbed export RUN --out FILE`)")
    return state
