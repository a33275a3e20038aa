"""Run every cell of a preset grid, one process per cell, resuming cells that already ran."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import MISSING, asdict, fields
from pathlib import Path

from experiments.presets import Preset
from experiments.progress import GridProgress
from testbed.errors import UserError
from testbed.registry import get_agent
from testbed.tasks import TASKS
from testbed.train import resolve, train


def cell_dir(report_dir: Path, task: str, agent: str, seed: int) -> Path:
    return report_dir / "runs" / f"{task}__{agent}__{seed}"


def cells(preset: Preset) -> list[tuple[str, str, int]]:
    return [(t, a, s) for t in preset.tasks for a in preset.agents for s in preset.seeds]


def demo_id(task: str) -> str:
    """The id of the scripted demos a preset collects for `task`."""
    from demos.dataset import default_id

    return default_id(TASKS[task], "scripted")


def _overrides(preset: Preset, jobs: int, task: str, agent: str) -> list[str]:
    # with one run per core, each run steps its envs in its own process and uses one torch thread
    per_run = ["n_workers=0", "torch_threads=1"] if jobs > 1 else []
    takes_demos = "demos" in {f.name for f in fields(get_agent(agent).config_cls)}
    demos = [f"demos={demo_id(task)}"] if takes_demos and preset.demo_episodes else []
    return per_run + demos + list(preset.overrides) + list(preset.agent_overrides.get(agent, ()))


def _run_cell(task: str, agent: str, seed: int, preset: Preset, run_dir: Path, jobs: int) -> tuple[str, str, int]:
    run = resolve(task, agent, seed, _overrides(preset, jobs, task, agent), preset.budget(), run_dir)
    train(run, resume=(run_dir / "config.json").exists())
    return task, agent, seed


def check_cells(preset: Preset) -> None:
    """Resolve every cell: a bad name or number anywhere in the grid is a UserError before anything runs."""
    for task, agent, seed in cells(preset):
        resolve(task, agent, seed, _overrides(preset, 2, task, agent), preset.budget(), Path("unused"))


def prepare(preset: Preset, report_dir: Path) -> None:
    """Check every cell resolves and claim the report folder (or check it belongs to this preset)."""
    check_cells(preset)
    if report_dir.exists() and not report_dir.is_dir():
        raise UserError(f"--out {report_dir} is a file, not a folder; choose another")
    marker = report_dir / "preset.json"
    if report_dir.exists() and any(report_dir.iterdir()):
        if not marker.exists():
            raise UserError(f"--out {report_dir} exists and is not a compare report; choose another folder")
        try:
            recorded = json.loads(marker.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError, OSError):
            raise UserError(f"--out {report_dir}: its preset.json is corrupt; choose another folder") from None
        defaults = {f.name: f.default for f in fields(Preset) if f.default is not MISSING}  # fields added later
        recorded = {**json.loads(json.dumps(defaults)), **recorded} if isinstance(recorded, dict) else recorded
        if recorded != json.loads(json.dumps(asdict(preset))):
            raise UserError(f"--out {report_dir} holds a report of another grid; choose another folder")
        return
    report_dir.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps(asdict(preset), indent=2))


def collect_demos(preset: Preset, report_dir: Path) -> None:
    """Scripted demos for every task of the preset, in the report's own Minari folder (kept for resumes)."""
    if not preset.demo_episodes:
        return
    os.environ["MINARI_DATASETS_PATH"] = str((report_dir / "minari").resolve())  # the runs' processes inherit it
    from demos.cli import collect
    from demos.dataset import local_ids

    for task in preset.tasks:
        if demo_id(task) not in local_ids():
            collect(task=task, expert="scripted", episodes=preset.demo_episodes, noise=0.0, only_success=False,
                    dataset_id=demo_id(task), seed=0)


def run_grid(preset: Preset, report_dir: Path, jobs: int, progress: GridProgress) -> None:
    """Train every cell with `jobs` local processes in parallel; a killed grid resumes where it stopped.
    A cell that fails does not stop the others; the failures are raised together at the end."""
    todo = progress.longest_first(cells(preset))
    if jobs <= 1:
        for c in todo:
            progress.update(running={c})
            try:
                _run_cell(*c, preset, cell_dir(report_dir, *c), jobs)
                progress.update(done=c)
            except Exception as e:
                progress.update(failed=(c, one_line(e)))
        raise_failures(progress)
        return
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"), initializer=die_with_parent)
    try:
        futures = {pool.submit(_run_cell, *c, preset, cell_dir(report_dir, *c), jobs): c for c in todo}
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)
            for f in finished:
                if f.exception() is None:
                    progress.update(done=futures[f])
                else:
                    progress.update(failed=(futures[f], one_line(f.exception())))
            # the pool marks a future running once it is queued for a worker (up to jobs + 1 of them); the
            # workers take them in submission order, so the first `jobs` of those are the ones at work
            running = [futures[f] for f in futures if f in pending and f.running()][:jobs]
            progress.update(running=set(running))
    except BaseException:  # Ctrl-C, SIGTERM: stop the running cells now (each resumes later)
        for proc in list(getattr(pool, "_processes", {}).values()):
            proc.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    raise_failures(progress)


POLL_S = 2.0
"""seconds between looks at the running cells"""


def one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[-1] if text else ''}"


def raise_failures(progress: GridProgress) -> None:
    """One line naming the failed cells (the finished ones stay; a rerun retries only what is missing)."""
    if progress.failed:
        (task, agent, seed), why = next(iter(progress.failed.items()))
        raise UserError(f"{len(progress.failed)} of {progress.total} cells failed, the first {task}/{agent}/seed "
                        f"{seed} with {why}; the rest finished; rerun the same command to retry the failed ones")


def die_with_parent() -> None:
    """In a grid worker: the kernel sends it SIGTERM when the driver dies, even by SIGKILL (Linux
    PR_SET_PDEATHSIG), so no orphan keeps training a cell that a rerun of `compare` also trains."""
    import ctypes
    import signal

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: no such call; the driver's own shutdown still applies
        return
    if os.getppid() == 1:  # the driver died before the call took effect
        os._exit(1)
