"""Presets, the grid runner and the report. Importing this registers presets and `compare` in testbed."""

from pathlib import Path
from typing import Any

from experiments.grid import cells, collect_demos, prepare, run_grid
from experiments.presets import PRESETS, Preset
from experiments.report import write_report
from testbed.registry import COMMANDS
from testbed.registry import PRESETS as REGISTERED


def compare(preset: Preset, out: Path | None, jobs: int, console: Any) -> Path:
    """Run the grid of `preset` into `out` (default reports/<name>) and write its report."""
    from rich.progress import Progress

    report_dir = out or Path("reports") / preset.name
    prepare(preset, report_dir)
    collect_demos(preset, report_dir)
    todo = cells(preset)
    console.print(f"compare {preset.name}: {len(todo)} runs, {jobs} at a time, into {report_dir}")
    with Progress(console=console) as progress:
        bar = progress.add_task("runs", total=len(todo))
        run_grid(preset, report_dir, jobs, on_done=lambda c: progress.advance(bar))
    write_report(preset, report_dir)
    console.print(f"wrote {report_dir / 'report.md'}, {report_dir / 'success.png'}, {report_dir / 'results.csv'}")
    return report_dir


REGISTERED.update(PRESETS)
COMMANDS["compare"] = compare
