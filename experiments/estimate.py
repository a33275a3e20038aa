"""`testbed compare --dry-run`: the grid's cells and the CPU-hours they would take, from measured rates."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from experiments.grid import cells, parse_row
from experiments.presets import Preset
from testbed import runs
from testbed.errors import UserError
from testbed.tasks import TASKS

RATES = tomllib.loads((Path(__file__).parent / "rates.toml").read_text())["rates"]
"""env steps per CPU-second by agent, measured on the project's 2-vCPU machine (experiments/rates.toml)"""
HAND_FACTOR = 1.3


def cell_steps(preset: Preset, task: str, row: str, seed: int) -> int:
    """The env steps one cell trains: the task's budget, or where the row stops early; none for an agent that
    learns from demos only (bc)."""
    return 0 if parse_row(row).agent in DEMOS_ONLY else preset.row_steps(task, row)


DEMOS_ONLY = {"bc"}
"""agents that spend no env steps: a cell of theirs costs DEMOS_ONLY_HOURS"""
DEMOS_ONLY_HOURS = 0.01


def _rows(run_dir: Path) -> list[dict[str, Any]]:
    """A run folder's metrics rows; none when there are none yet, or they cannot be read (they only weight
    the ETA)."""
    try:
        return runs.read_metrics(run_dir)
    except (OSError, ValueError, UserError):
        return []


def hours_left(preset: Preset, task: str, row: str, seed: int, run_dir: Path) -> float:
    """CPU-hours a cell has left: none once its folder holds an epoch at the preset's `until`, else its
    measured rate times the env steps its metrics.csv has not reached yet (all of them when there is none)."""
    rows = _rows(run_dir)
    if preset.until is not None and any(r.get("test_success_rate", 0.0) >= preset.until for r in rows):
        return 0.0
    done = int(rows[-1].get("env_steps", 0)) if rows else 0
    return cpu_hours(max(0, cell_steps(preset, task, row, seed) - done), task, row)


def cpu_hours(steps: int, task: str, row: str) -> float:
    """CPU-hours to train a row for `steps` env steps of `task`, at its measured rate (the row's own entry
    in rates.toml, else its agent's)."""
    parsed = parse_row(row)
    if parsed.agent in DEMOS_ONLY:
        return DEMOS_ONLY_HOURS
    rate = float(RATES.get(row, RATES.get(parsed.agent, RATES["default"])))
    factor = HAND_FACTOR if TASKS[task].family == "hand" else 1.0
    return steps * factor / rate / 3600.0 + (DEMOS_ONLY_HOURS if parsed.pretrain is not None else 0.0)


def print_estimate(preset: Preset, jobs: int, console: Any) -> float:
    """Print every cell with its env steps and CPU-hours, and the total; returns the total CPU-hours."""
    from rich.table import Table

    table = Table("task", "row", "seed", "env steps", "CPU-h", title=f"grid {preset.name}: dry run")
    total = 0.0
    for task, agent, seed in cells(preset):
        steps = cell_steps(preset, task, agent, seed)
        h = cpu_hours(steps, task, agent)
        total += h
        table.add_row(task, agent, str(seed), f"{steps:,}", f"{h:.2f}")
    console.print(table)
    bound = f" (at most: runs stop at test success {preset.until:g})" if preset.until is not None else ""
    console.print(f"{len(cells(preset))} cells, about {total:.1f} CPU-hours{bound} (measured rates, "
                  f"experiments/rates.toml): about {total / max(1, jobs):.1f} h wall with {jobs} at a time "
                  "here")
    return total
