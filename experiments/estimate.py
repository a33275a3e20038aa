"""`testbed compare --dry-run`: the grid's cells and the CPU-hours they would take, from measured rates."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from experiments.grid import _overrides, cells
from experiments.presets import Preset
from testbed import runs
from testbed.tasks import TASKS
from testbed.train import resolve

RATES = tomllib.loads((Path(__file__).parent / "rates.toml").read_text())["rates"]
"""env steps per CPU-second by agent, measured on the project's 2-vCPU machine (experiments/rates.toml)"""
HAND_FACTOR = 1.3


def cell_steps(preset: Preset, task: str, agent: str, seed: int) -> int:
    """The env steps one cell trains: its step budget, or its epochs times an off-policy epoch's size
    (n_cycles x n_envs x horizon; other agents' epochs hold the same steps)."""
    if preset.steps:
        return preset.steps
    run = resolve(task, agent, seed, _overrides(preset, 2, task, agent), preset.budget(), Path("unused"))
    t = TASKS[task]
    cycles = getattr(run.agent_cfg, "n_cycles", 0) or (10 if task.startswith("FetchReach") else 50)
    workers = getattr(run.agent_cfg, "workers", 1)
    return preset.epochs * cycles * workers * run.train_cfg.n_envs * t.horizon


def _rows(run_dir: Path) -> list[dict[str, Any]]:
    """A run folder's metrics rows; none when there are none yet, or they cannot be read (they only weight
    the ETA)."""
    try:
        return runs.read_metrics(run_dir)
    except (OSError, ValueError):
        return []


def hours_left(preset: Preset, task: str, agent: str, seed: int, run_dir: Path) -> float:
    """CPU-hours a cell has left: none once its folder holds an epoch at the preset's `until`, else its
    measured rate times the env steps its metrics.csv has not reached yet (all of them when there is none)."""
    rows = _rows(run_dir)
    if preset.until is not None and any(r.get("test_success_rate", 0.0) >= preset.until for r in rows):
        return 0.0
    done = int(rows[-1].get("env_steps", 0)) if rows else 0
    return cpu_hours(max(0, cell_steps(preset, task, agent, seed) - done), task, agent)


def cpu_hours(steps: int, task: str, agent: str) -> float:
    """CPU-hours to train `agent` for `steps` env steps of `task`, at its measured rate."""
    rate = float(RATES.get(agent, RATES["default"]))
    factor = HAND_FACTOR if TASKS[task].family == "hand" else 1.0
    return steps * factor / rate / 3600.0


def print_estimate(preset: Preset, jobs: int, console: Any) -> float:
    """Print every cell with its env steps and CPU-hours, and the total; returns the total CPU-hours."""
    from rich.table import Table

    table = Table("task", "agent", "seed", "env steps", "CPU-h", title=f"grid {preset.name}: dry run")
    total = 0.0
    for task, agent, seed in cells(preset):
        steps = cell_steps(preset, task, agent, seed)
        h = cpu_hours(steps, task, agent)
        total += h
        table.add_row(task, agent, str(seed), f"{steps:,}", f"{h:.2f}")
    console.print(table)
    bound = f" (at most: runs stop at test success {preset.until:g})" if preset.until is not None else ""
    console.print(f"{len(cells(preset))} cells, about {total:.1f} CPU-hours{bound} (measured rates at default "
                  f"settings, experiments/rates.toml): about {total / max(1, jobs):.1f} h wall with {jobs} at a time "
                  "here")
    return total
