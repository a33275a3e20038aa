"""Named grids for `testbed compare`: tasks x agents x seeds under one budget."""

from __future__ import annotations

from dataclasses import dataclass, field

from testbed.tasks import TASKS
from testbed.types import Budget


@dataclass(frozen=True)
class Preset:
    """A comparison grid. overrides apply to every run (`field=value`, as on the train command line)."""

    name: str
    summary: str
    tasks: tuple[str, ...]
    agents: tuple[str, ...]
    seeds: tuple[int, ...]
    epochs: int
    overrides: tuple[str, ...] = field(default_factory=tuple)
    steps: int | None = None
    """budget in env steps for every run instead of epochs (epochs differ in size between families)"""
    demo_episodes: int = 0
    """scripted demos per task, collected into the report folder for the agents that take --demos"""
    agent_overrides: dict[str, tuple[str, ...]] = field(default_factory=dict)
    """extra overrides for some agents only, after `overrides` (e.g. how an MPC agent splits its budget)"""

    def budget(self) -> Budget:
        return Budget(env_steps=self.steps) if self.steps else Budget(epochs=self.epochs)


MODEL_FREE = ("ddpg", "ddpg_her", "td3_her", "sac_her", "ppo")
THESIS_AGENTS = ("ddpg", "ddpg_her", "ppo")
FAMILIES = ("ddpg", "ddpg_her", "ppo", "mpc_mlp", "mpc_ensemble", "bc", "her_bc", "ddpgfd")

PRESETS: dict[str, Preset] = {
    p.name: p
    for p in [
        Preset("smoke", "one short epoch of ddpg_her and ppo on FetchReach: checks an install in about a minute",
               ("FetchReach",), ("ddpg_her", "ppo"), (0,), 1, ("n_cycles=2",)),
        Preset("quick", "FetchReach sparse+dense, the five model-free agents, 2 seeds, 5 epochs (~5-10 min on 2 cores)",
               ("FetchReach", "FetchReach-dense"), MODEL_FREE, (0, 1), 5),
        Preset("families", "FetchReach: the four families side by side (model-free, model-based, imitation, "
               "RL+demos with 100 scripted demos), 1 seed, 3,000 env steps each",
               ("FetchReach",), FAMILIES, (0,), 0, ("n_test=5",), steps=3000, demo_episodes=100,
               agent_overrides={a: ("rollouts_per_epoch=5",) for a in ("mpc_mlp", "mpc_ensemble")}),
        Preset("push", "FetchPush sparse+dense, ddpg / ddpg_her / ppo, 2 seeds, 20 epochs (~2 h on 2 cores)",
               ("FetchPush", "FetchPush-dense"), THESIS_AGENTS, (0, 1), 20),
        Preset("thesis", "the seed thesis grid: 6 tasks x sparse/dense x ddpg / ddpg_her / ppo, 350 epochs",
               tuple(t for t, task in TASKS.items() if task.goal_dim > 0), THESIS_AGENTS, (0,), 350),
    ]
}
