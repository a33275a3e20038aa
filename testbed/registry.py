"""Registries that name the testbed's parts, and the plugin hook that fills them.

testbed imports none of the other packages; they register here when the CLI loads the modules
named in the `testbed.plugins` entry-point group (pyproject.toml), so imports stay one-way.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from testbed.errors import UserError
from testbed.tasks import Task


@dataclass(frozen=True)
class AgentSpec:
    """How to build one agent: `make(task, config, seed) -> Agent`; `config_cls` is its frozen config."""

    name: str
    family: str
    summary: str
    config_cls: type
    make: Callable[[Task, Any, int], Any]
    supports: Callable[[Task], bool] = lambda task: task.goal_dim > 0
    """which tasks the agent can learn; by default the goal tasks (dm-control tasks have no goals)"""
    needs_states: bool = False
    """the agent acts on MuJoCo states: the collector records them and passes them as obs["state"]"""
    settings_file: Path | None = None
    """the agent's tuned settings per task (TOML, testbed/settings.py), or None"""
    epoch_steps: Callable[[Task, Any, int], int] | None = None
    """env steps one epoch spends, from the task, the agent's config and the run's n_envs (0: none, as bc);
    None where it is not fixed. A grid's evaluation points must be multiples of it"""
    memory: Callable[[Task, Any, int], int] | None = None
    """bytes its agents hold at their largest (a full replay, the networks), from the task, the config and
    the run's n_envs; checked against the machine's free memory before a run starts. None: small"""
    movable: bool = False
    """its agents can put their networks and updates on another device (testbed.protocols.Movable)"""
    starts_from_run: bool = False
    """its agents can start from another run's policy, `--init-from` (testbed.protocols.StartsFromRun)"""
    check: Callable[[Any, Task], None] = lambda cfg, task: None
    """refuses (UserError) a config this agent could not honour on the task for a reason its config class
    cannot see (a setting only another learning rule reads, one the task's success ignores); run on every
    resolve, so a grid's dry run finds it"""

    @property
    def takes_demos(self) -> bool:
        """It learns from a demonstration dataset: its config has a `demos` field (a Minari id)."""
        return "demos" in {f.name for f in dataclasses.fields(self.config_cls)}


AGENTS: dict[str, AgentSpec] = {}
PRESETS: dict[str, Any] = {}
COMMANDS: dict[str, Callable[..., Any]] = {}
"""Extra CLI actions registered by plugins (e.g. "compare"), looked up by the CLI by name."""
SUBCOMMANDS: dict[str, Any] = {}
"""Typer apps (or single command functions) registered by plugins, mounted by the CLI as `testbed <name> ...`
(e.g. "demos", "tune")."""


def register_agent(spec: AgentSpec) -> None:
    AGENTS[spec.name] = spec


def get_agent(name: str) -> AgentSpec:
    load_plugins()
    if name not in AGENTS:
        raise UserError(f"unknown agent {name!r}; valid agents: {', '.join(AGENTS)}")
    return AGENTS[name]


_loaded = False


def load_plugins() -> None:
    """Import every module of the `testbed.plugins` entry-point group once."""
    global _loaded
    if _loaded:
        return
    _loaded = True
    for ep in entry_points(group="testbed.plugins"):
        importlib.import_module(ep.value)
