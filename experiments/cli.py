"""`testbed compare` and `testbed report`: command functions the CLI mounts from SUBCOMMANDS (as demos mounts
`testbed demos`), so their options live beside the grid code they drive."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from testbed.errors import UserError
from testbed.fmt import make_console
from testbed.registry import PRESETS

console = make_console()


def compare_command(
    ctx: typer.Context,
    preset: str | None = typer.Option(None, help="grid preset, see `testbed compare --list` (default: families)"),
    grid: Path | None = typer.Option(None, help="a grid file (TOML: tasks, agents, seeds, steps or epochs, "
                                     "overrides, agent_overrides, demo_episodes, improvement, until) instead "
                                     "of a preset"),
    tasks: str | None = typer.Option(None, help="a grid from the command line: comma-separated tasks"),
    agents: str | None = typer.Option(None, help="with --tasks: comma-separated agents"),
    seeds: str = typer.Option("0", help="with --tasks: seeds, e.g. 0-4 or 0,3,7"),
    steps: int | None = typer.Option(None, help="with --tasks: env steps per run, the same for every row "
                                     "(default 100,000)"),
    epochs: int | None = typer.Option(None, help="not taken: a grid's budget is env steps (--steps)"),
    out: Path | None = typer.Option(None, help="report folder (default reports/<grid>); an existing one is resumed"),
    jobs: int = typer.Option(0, help="runs in parallel (0 = one per core; with --address the cluster decides)"),
    backend: str = typer.Option("local", help="local (one process per cell) or ray (pip install -e '.[ray]')"),
    address: str | None = typer.Option(None, help="with --backend ray: HOST:PORT of a running Ray cluster "
                                       "(`ray start --head`); --out must then be on a filesystem every node sees"),
    dry_run: bool = typer.Option(False, "--dry-run", help="print the cells and an estimate of CPU-hours; run nothing"),
    list_presets: bool = typer.Option(False, "--list", help="list the presets and exit"),
) -> None:
    """Train a grid (tasks x agents x seeds) and write report.md, success.png and results.csv. The grid is a
    preset, a --grid file, or --tasks/--agents/--seeds lists; extra `field=value` arguments apply to every run."""
    if list_presets:
        for p in PRESETS.values():
            console.print(f"{p.name}: {p.summary}")
        return
    if jobs < 0:
        raise UserError(f"--jobs must be >= 0, got {jobs}")
    from experiments import compare as run_compare

    run_compare(preset=preset, grid=grid, tasks=tasks, agents=agents, seeds=seeds, steps=steps, epochs=epochs,
                overrides=list(ctx.args), out=out, jobs=jobs or os.cpu_count() or 1, dry_run=dry_run,
                console=console, backend=backend, address=address)


def report_command(
    report_dir: Path = typer.Argument(..., help="a folder `testbed compare` wrote (with its preset.json)"),
) -> None:
    """Write a comparison's report.md, results.csv and figures again from its files alone (preset.json, and
    each run's config.json and metrics.csv): e.g. bench/manipulation after more cells finished."""
    from experiments import report as write_again

    write_again(report_dir, console)
