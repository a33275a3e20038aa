"""Presets, the grid runner and the report. Importing this registers presets and `compare` in testbed."""

from dataclasses import replace
from pathlib import Path
from typing import Any

from experiments.cli import compare_command, report_command
from experiments.estimate import hours_left, print_estimate
from experiments.grid import _takes_demos, cell_dir, cells, check_cells, collect_demos, prepare, run_grid
from experiments.presets import PRESETS, Preset, load_grid, make_grid
from experiments.progress import GridProgress
from experiments.report import write_report
from experiments.rows import parse_row
from experiments.tune_cli import tune
from testbed import runs
from testbed.errors import UserError
from testbed.registry import COMMANDS, SUBCOMMANDS
from testbed.registry import PRESETS as REGISTERED
from testbed.stopping import unwinding

CLI_STEPS = 100_000
"""env steps per run of a command-line grid without --steps"""
DEMO_EPISODES = 100
"""scripted demos a command-line grid collects per task when one of its agents learns from demos"""


DEFAULT_PRESET = "families"


def choose_grid(preset: str | None, grid: Path | None, tasks: str | None, agents: str | None, seeds: str,
                steps: int | None, epochs: int | None, overrides: list[str]) -> Preset:
    """The grid the command line names: --grid FILE, --tasks/--agents lists, or a preset (default families);
    plus overrides. Two of them at once is bad input, not a silent choice."""
    if grid is not None and tasks is not None:
        raise UserError("give either --grid FILE or --tasks/--agents, not both")
    if preset is not None and (grid is not None or tasks is not None or agents is not None):
        raise UserError(f"--preset {preset} and {'--grid' if grid is not None else '--tasks/--agents'} name two "
                        "grids; give one")
    preset = DEFAULT_PRESET if preset is None else preset
    if grid is not None:
        chosen = load_grid(grid)
    elif tasks is not None or agents is not None:
        if not tasks or not agents:
            raise UserError("a command-line grid needs both --tasks and --agents")
        if epochs is not None:
            raise UserError("a grid's budget is env steps, the same for every row whatever its epoch size: give "
                            "--steps N instead of --epochs")
        steps = CLI_STEPS if steps is None else steps
        if steps < 1:
            raise UserError(f"--steps must be >= 1 (env steps per run), got {steps}")
        names = [parse_row(a) for a in agents.split(",") if a]
        takes_demos = any(_takes_demos(p.agent) for r in names for p in (r, r.pretrain) if p is not None)
        chosen = make_grid("custom", {"summary": "a grid from the command line", "tasks": tasks, "agents": agents,
                                      "seeds": seeds, "steps": steps,
                                      "demo_episodes": DEMO_EPISODES if takes_demos else 0})
    elif preset in PRESETS:
        chosen = PRESETS[preset]
    else:
        raise UserError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)} (or --grid FILE)")
    tests = [o for o in overrides if o.startswith("n_test=")]
    if tests:  # the command line's n_test=N is the grid's, for every row alike
        try:
            chosen = replace(chosen, n_test=int(tests[-1].split("=", 1)[1]))
        except ValueError:
            raise UserError(f"{tests[-1]}: n_test is a number of test episodes >= 1") from None
        if chosen.n_test < 1:
            raise UserError(f"{tests[-1]}: n_test is a number of test episodes >= 1")
    rest = tuple(o for o in overrides if not o.startswith("n_test="))
    if rest:
        chosen = replace(chosen, overrides=chosen.overrides + rest)
    return chosen


def compare(*, preset: str | None, grid: Path | None, tasks: str | None, agents: str | None, seeds: str,
            steps: int | None, epochs: int | None, overrides: list[str], out: Path | None, jobs: int,
            dry_run: bool, console: Any, backend: str = "local", address: str | None = None) -> Path | None:
    """Run the chosen grid into `out` (default reports/<name>) and write its report; --dry-run estimates only."""
    if backend not in BACKENDS:
        raise UserError(f"unknown backend {backend!r}; valid backends: {', '.join(BACKENDS)}")
    if address and backend != "ray":
        raise UserError("--address names a Ray cluster: give it with --backend ray")
    chosen = choose_grid(preset, grid, tasks, agents, seeds, steps, epochs, overrides)
    report_dir = out or Path("reports") / chosen.name
    if dry_run:
        check_cells(chosen)
        print_estimate(chosen, jobs, console)
        return None
    if backend == "ray":
        from experiments.ray_grid import check_address, import_ray

        import_ray()
        if address:
            check_address(address)
    prepare(chosen, report_dir)
    with runs.hold(report_dir, "report folder"), unwinding():  # one driver per folder: a second gets one line
        run_chosen(chosen, report_dir, jobs, console, backend, address)
    return report_dir


def run_chosen(chosen: Preset, report_dir: Path, jobs: int, console: Any, backend: str, address: str | None) -> None:
    """Collect the grid's demos, train its cells (locally or through Ray) and write its report."""
    collect_demos(chosen, report_dir)
    todo = cells(chosen)
    where = f"on the Ray cluster at {address}" if address else f"{jobs} at a time"
    where += " on a local Ray instance" if backend == "ray" and not address else ""
    console.print(f"compare {chosen.name}: {len(todo)} runs, {where}, into {report_dir}")
    # what is left of each cell, so a resumed grid's ETA does not count the finished work as fast progress
    weights = {(t, a, s): hours_left(chosen, t, a, s, cell_dir(report_dir, t, a, s)) for t, a, s in todo}
    progress = GridProgress(len(todo), console.print, weights=weights, jobs=jobs)
    if backend == "ray":
        from experiments.ray_grid import run_grid_ray

        run_grid_ray(chosen, report_dir, jobs, progress, address)
    else:
        run_grid(chosen, report_dir, jobs, progress)
    write_report(chosen, report_dir)
    console.print(f"wrote {report_dir / 'report.md'}, {report_dir / 'success.png'} (and .svg, .pdf), "
                  f"{report_dir / 'profiles.png'}, {report_dir / 'results.csv'}, {report_dir / 'leaderboard.md'}")


def report(report_dir: Path, console: Any) -> Path:
    """Write report_dir's report.md, results.csv and figures again from its files alone (preset.json, each run's
    config.json and metrics.csv)."""
    preset = recorded_preset(report_dir)
    write_report(preset, report_dir)
    console.print(f"wrote {report_dir / 'report.md'}, results.csv, leaderboard.md, success.png|svg|pdf, "
                  "profiles.png|svg|pdf")
    return report_dir


def recorded_preset(report_dir: Path) -> Preset:
    """The grid a report folder's preset.json records; a folder without one (or a corrupt one): UserError."""
    import json

    marker = report_dir / "preset.json"
    if not marker.is_file():
        raise UserError(f"{report_dir} is not a compare report (no preset.json); give the folder `compare --out` wrote")
    try:
        data = json.loads(marker.read_text())
        data = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        # a folder written before stop_early went per task holds row = env steps: the same stop on every task
        stops = data.get("stop_early", {})
        data["stop_early"] = {row: v if isinstance(v, dict) else {"*": v} for row, v in stops.items()}
        return Preset(**data)
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError, AttributeError):
        raise UserError(f"{marker} is corrupt or of an older testbed; rerun `testbed compare` into a new "
                        "folder") from None


BACKENDS = {"local": "one process per cell on this machine (the default; no Ray needed)",
            "ray": "one Ray task per cell, on a local instance or a cluster (--address)"}
"""the grid runners `compare --backend` accepts"""

REGISTERED.update(PRESETS)
COMMANDS["compare"] = compare
COMMANDS["report"] = report
SUBCOMMANDS["tune"] = tune
SUBCOMMANDS["compare"] = compare_command
SUBCOMMANDS["report"] = report_command
