"""Run every cell of a preset grid, one process per cell, resuming cells that already ran."""

from __future__ import annotations

import fcntl
import json
import math
import multiprocessing as mp
import os
import shutil
import signal
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

from experiments.presets import Preset
from experiments.progress import GridProgress
from experiments.rows import parse_row, protocol_overrides
from testbed import runs
from testbed.errors import UserError
from testbed.loop import INHERITED, Run, TrainConfig, from_run_dir, inherited_overrides, resolve, train
from testbed.registry import get_agent
from testbed.tasks import TASKS
from testbed.types import Budget


def cell_dir(report_dir: Path, task: str, row: str, seed: int) -> Path:
    return report_dir / "runs" / f"{task}__{parse_row(row).slug}__{seed}"


def pretrain_dir(report_dir: Path, task: str, row: str, seed: int) -> Path:
    """Where a row's pretraining run (the `bc` of `bc>ddpg_her`) lives, beside the row's own run."""
    own = cell_dir(report_dir, task, row, seed)
    return own.with_name(own.name + "__pretrain")


def cells(preset: Preset) -> list[tuple[str, str, int]]:
    """(task, row, seed) in the listed order: task by task, row by row, seed by seed."""
    return [(t, a, s) for t in preset.tasks for a in preset.agents for s in preset.seeds]


def demo_expert(task: str) -> str:
    """Who demonstrates `task` in a grid: its scripted expert where it has one, else mpc_oracle (planning on
    the simulator itself)."""
    from demos.experts import EXPERTS

    return "scripted" if task.removesuffix("-dense") in EXPERTS else "mpc_oracle"


def demo_id(task: str) -> str:
    """The id of the demos a preset collects for `task`."""
    from demos.dataset import default_id

    return default_id(TASKS[task], demo_expert(task))


ORACLE_EXPERT = ("rollouts_per_epoch=1", "planner.population=16", "planner.horizon=8", "planner.iterations=2",
                 "n_test=10", "n_workers=0")
"""the mpc_oracle planner that demonstrates tasks without a scripted expert (the Hand tasks: 0.80-0.90
success at ~6.5 env steps/s, bench/RESULTS.md, chapter 3); one epoch of it makes the expert's run folder"""


def _takes_demos(agent: str) -> bool:
    return get_agent(agent).takes_demos


def _overrides(preset: Preset, jobs: int, task: str, name: str, pretrain: bool = False) -> list[str]:
    """A row's settings in the order they apply: the grid's, the row's own, then the protocol's (the test
    episodes; the plain start states unless the row's name sets an aid). pretrain: those of the row's
    pretraining run instead (the grid's overrides are the row's own run's)."""
    row = parse_row(name)
    part = row.pretrain if pretrain and row.pretrain is not None else row
    # with one run per core, each run steps its envs in its own process and uses one torch thread
    per_run = ["n_workers=0", "torch_threads=1"] if jobs > 1 else []
    demos = [f"demos={demo_id(task)}"] if _takes_demos(part.agent) and preset.demo_episodes else []
    grid = [] if part is not row else [*preset.overrides, *preset.agent_overrides.get(name, ())]
    declared = {f.name for f in fields(get_agent(part.agent).config_cls)} | {f.name for f in fields(TrainConfig)}
    return per_run + demos + grid + part.own_overrides() + protocol_overrides(part, preset.n_test, declared)


def _resolve(preset: Preset, task: str, name: str, seed: int, run_dir: Path, jobs: int,
             eval_every: int | None = None, pretrain: bool = False) -> Run:
    """The run of one cell (or of its pretraining); a bad setting is a UserError that names the row."""
    row = parse_row(name)
    agent = row.pretrain.agent if pretrain and row.pretrain is not None else row.agent
    try:
        return resolve(task, agent, seed, _overrides(preset, jobs, task, name, pretrain),
                       preset.budget(task, name, eval_every), run_dir)
    except UserError as e:
        raise UserError(f"row {name!r} on {task}: {e}") from None


def eval_every(preset: Preset, task: str) -> int:
    """The task's env steps between tests: the grid's, or the least common multiple of its rows' epoch
    sizes. Every row's epoch size must divide it, so every row tests at the same env steps; UserError if not."""
    sizes = {}
    for name in preset.agents:
        row = parse_row(name)
        run = _resolve(preset, task, name, preset.seeds[0], Path("unused"), 2)
        size = run.spec.epoch_steps(run.task, run.agent_cfg, run.train_cfg.n_envs) if run.spec.epoch_steps else None
        if size is None:
            raise UserError(f"row {name!r}: agent {row.agent!r} has no fixed epoch size; a grid cannot test it "
                            "at the same env steps as the other rows")
        sizes[name] = size
    every = preset.task_eval_every(task)
    if not every:
        return math.lcm(*[s for s in sizes.values() if s]) if any(sizes.values()) else preset.task_steps(task)
    off = [f"{n} ({s:,})" for n, s in sizes.items() if s and every % s]
    if off:
        raise UserError(f"grid {preset.name}: on {task} eval_every = {every:,} env steps is not a multiple of the "
                        f"epoch of {', '.join(off)}; choose a multiple of every row's epoch, or change their "
                        "n_cycles")
    return every


def _run_cell(task: str, name: str, seed: int, preset: Preset, run_dir: Path, jobs: int) -> tuple[str, str, int]:
    """Train one cell, resuming what its folder holds; a row with pretraining trains that run first (beside
    its own) and starts from its policy, with its network's shape."""
    every = eval_every(preset, task)
    run = _resolve(preset, task, name, seed, run_dir, jobs, every)
    if finished(run_dir, run.config()["budget"]):  # e.g. a committed cell on a fresh clone: no checkpoint needed
        return task, name, seed
    start_over_if_lost(run_dir, f"{task}/{name}/seed {seed}")
    row = parse_row(name)
    needs = _takes_demos(row.agent) or (row.pretrain is not None and _takes_demos(row.pretrain.agent))
    try:  # the first cell of a task makes them
        task_demos(preset, run_dir.parent.parent, task, wait=needs)
    except Exception as e:  # a cell that does not use them trains anyway
        if needs:
            raise
        print(f"cell {task}/{name}/seed {seed}: could not make the task's demos ({one_line(e)}); it trains without "
              "them, and the first cell that needs them tries again", flush=True)
    if row.pretrain is not None:
        source_dir = pretrain_dir(run_dir.parent.parent, task, name, seed)
        start_over_if_lost(source_dir, f"{task}/{name}/seed {seed}'s pretraining")
        source = _resolve(preset, task, name, seed, source_dir, jobs, every, pretrain=True)
        train(source, resume=(source_dir / "config.json").exists())
        given = _overrides(preset, jobs, task, name)
        run = resolve(task, run.spec.name, seed, inherited_overrides(from_run_dir(source_dir), run.spec, given) + given,
                      run.budget, run_dir)
        run.init_from = str(source_dir)
    train(run, resume=(run_dir / "config.json").exists())
    return task, name, seed


def start_over_if_lost(run_dir: Path, cell: str) -> None:
    """An unfinished cell whose folder holds epochs but no checkpoint lost the machine that trained it (only
    finished cells are committed, and never their checkpoints): its epochs cannot be resumed, so the cell
    starts again from nothing, and says so. `train --resume` refuses the same folder, to keep a user's epochs."""
    if (run_dir / "checkpoint.pt").exists() or not (run_dir / "config.json").exists():
        return
    epochs = len(runs.read_metrics(run_dir))
    if epochs:
        print(f"cell {cell} starts again: its folder holds {epochs} epoch{'s' if epochs > 1 else ''} but no "
              "checkpoint (trained on a machine that is gone)", flush=True)
        shutil.rmtree(run_dir)


def finished(run_dir: Path, budget: dict) -> bool:
    """Whether run_dir holds a run that finished the budget asked of it now (its config.json says so)."""
    if not (run_dir / "config.json").exists():
        return False
    held = runs.read_config(run_dir)
    return bool(held.get("finished")) and held.get("budget") == budget


def check_cells(preset: Preset) -> None:
    """Resolve every cell: a bad row, name or number anywhere in the grid is a UserError before anything runs,
    and so is an evaluation interval that some row's epochs do not divide."""
    for task in preset.tasks:
        every = eval_every(preset, task)
        for name in preset.agents:
            row = parse_row(name)
            for seed in preset.seeds:
                _resolve(preset, task, name, seed, Path("unused"), 2, every)
            if row.pretrain is not None:
                _resolve(preset, task, name, preset.seeds[0], Path("unused"), 2, every, pretrain=True)
                if not _takes_demos(row.pretrain.agent) or not preset.demo_episodes:
                    raise UserError(f"row {name!r}: its pretraining learns from demos; give the grid "
                                    "demo_episodes = N")


def prepare(preset: Preset, report_dir: Path) -> None:
    """Check every cell resolves and claim the report folder, or (a folder that holds a report) check that
    every cell it already holds was trained with the settings this grid gives that cell. A grid may grow
    (new tasks, rows, seeds, a longer budget: its cells resume to it); it may not change a cell's settings."""
    check_cells(preset)
    if report_dir.exists() and not report_dir.is_dir():
        raise UserError(f"--out {report_dir} is a file, not a folder; choose another")
    marker = report_dir / "preset.json"
    # a folder that holds only dotfiles (a committed .gitignore before its first results) is a new one
    if report_dir.exists() and any(not p.name.startswith(".") for p in report_dir.iterdir()):
        if not marker.exists():
            raise UserError(f"--out {report_dir} exists and is not a compare report; choose another folder")
        try:
            json.loads(marker.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError, OSError):
            raise UserError(f"--out {report_dir}: its preset.json is corrupt; choose another folder") from None
        every = {task: eval_every(preset, task) for task in preset.tasks}  # resolves every row: once per task
        for task, name, seed in cells(preset):
            check_held(preset, task, name, seed, cell_dir(report_dir, task, name, seed), every[task])
    report_dir.mkdir(parents=True, exist_ok=True)
    with runs.atomic(marker) as tmp:  # a kill mid-write must not leave a corrupt marker that refuses every rerun
        tmp.write_text(json.dumps(asdict(preset), indent=2))


SAME = ("task", "agent", "seed", "train", "agent_config", "settings")
"""what a cell's config.json must share with the grid's resolved run for the grid to resume it"""
WHERE = ("n_workers", "torch_threads", "device")
"""run settings that say where a cell ran, not what it learned: a cell may resume elsewhere"""


def check_held(preset: Preset, task: str, name: str, seed: int, run_dir: Path, every: int) -> None:
    """UserError unless the cell in run_dir (if any) was trained with what the grid gives it now."""
    if not (run_dir / "config.json").exists():
        return
    held = runs.read_config(run_dir)
    want = _resolve(preset, task, name, seed, run_dir, 2, every).config()
    for key in SAME:
        a, b = held.get(key), want.get(key)
        if isinstance(a, dict) and isinstance(b, dict):  # fields added since the cell ran are not held against it
            shared = (set(a) & set(b)) - set(WHERE)
            if key == "agent_config" and parse_row(name).pretrain is not None:
                shared -= set(INHERITED)  # the shape it took from its pretraining run
            a, b = ({k: d[k] for k in shared} for d in (a, b))
        if json.dumps(a, sort_keys=True) != json.dumps(b, sort_keys=True):
            raise UserError(f"--out {run_dir.parent.parent}: cell {task}/{name}/seed {seed} was trained with other "
                            f"{key} than this grid gives it; choose another folder (or the grid it was run with)")
    if (held.get("budget") or {}).get("eval_every") != every:
        raise UserError(f"--out {run_dir.parent.parent}: cell {task}/{name}/seed {seed} was tested at other env "
                        "steps than this grid's; choose another folder")


def collect_demos(preset: Preset, report_dir: Path) -> None:
    """Demos for every task of the preset that its scripted expert demonstrates (seconds), in the report's own
    Minari folder (kept for resumes). A task demonstrated by mpc_oracle (the Hand tasks: ~30 min of planning)
    is left to its first cell that runs (task_demos), so a grid far from that task does not pay for it yet."""
    for task in preset.tasks:
        if demo_expert(task) == "scripted":
            task_demos(preset, report_dir, task, wait=True)


def task_demos(preset: Preset, report_dir: Path, task: str, wait: bool) -> None:
    """The task's demos in the report's Minari folder, made once: from the scripted expert, or from an mpc_oracle
    run made for the task in report_dir/experts. A cell that needs them (wait) waits while another process makes
    them; one that does not (it only starts them early) goes on to train."""
    if not preset.demo_episodes:
        return
    minari_dir = (report_dir / "minari").resolve()
    os.environ["MINARI_DATASETS_PATH"] = str(minari_dir)
    from demos.cli import collect
    from demos.dataset import local_ids

    if demo_id(task) in local_ids():
        return
    minari_dir.mkdir(parents=True, exist_ok=True)
    with open(minari_dir / f".{task}.lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:  # another cell is making them
            return
        if demo_id(task) in local_ids():  # made while this one waited
            return
        expert = "scripted"
        if demo_expert(task) != "scripted":
            expert_dir = report_dir / "experts" / f"{task}__mpc_oracle"
            if not (expert_dir / "checkpoint.pt").exists():
                train(resolve(task, "mpc_oracle", 0, list(ORACLE_EXPERT), Budget(epochs=1), expert_dir),
                      resume=(expert_dir / "config.json").exists())
            expert = str(expert_dir)
        collect(task=task, expert=expert, episodes=preset.demo_episodes, noise=0.0, only_success=False,
                dataset_id=demo_id(task), seed=0)


def run_grid(preset: Preset, report_dir: Path, jobs: int, progress: GridProgress) -> None:
    """Train every cell with `jobs` local processes in parallel; a killed grid resumes where it stopped.
    A cell that fails does not stop the others; the failures are raised together at the end."""
    todo = progress.longest_first(cells(preset)) if preset.order == "longest" else cells(preset)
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
        workers: dict[int, Any] = {}  # every worker process seen: the pool forgets a dead one
        while pending:
            workers.update(getattr(pool, "_processes", None) or {})
            finished, pending = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)
            if any(isinstance(f.exception(), BrokenProcessPool) for f in finished):
                raise_killed(progress, pool, workers)
            for f in finished:
                if f.exception() is None:
                    progress.update(done=futures[f])
                else:
                    progress.update(failed=(futures[f], one_line(f.exception())))
            # the pool marks a future running once it is queued for a worker (up to jobs + 1 of them); the
            # workers take them in submission order, so the first `jobs` of those are the ones at work
            running = [futures[f] for f in futures if f in pending and f.running()][:jobs]
            progress.update(running=set(running))
        pool.shutdown()  # inside: a signal while the workers are told to stop must still stop them
    except BaseException:  # Ctrl-C, SIGTERM: stop the running cells now (each resumes later)
        for proc in list((getattr(pool, "_processes", None) or {}).values()):  # None once shut down
            proc.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    raise_failures(progress)


POLL_S = 2.0
"""seconds between looks at the running cells"""


def one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[-1] if text else ''}"


def raise_killed(progress: GridProgress, pool: ProcessPoolExecutor, workers: dict[int, Any]) -> None:
    """A cell's process died (a signal, the kernel's out-of-memory killer): the pool cannot go on, so the grid
    stops here with one line saying so. The cells it ran resume from their checkpoints on the rerun. `workers`
    are the pool's processes seen so far; the dead one is named by its signal (the pool sends SIGTERM to
    the others once it breaks, so that signal is named only when it is the only one)."""
    for p in workers.values():
        p.join(timeout=1.0)
    codes = sorted((p.exitcode for p in workers.values() if p.exitcode), key=lambda c: c == -signal.SIGTERM)
    how = f"killed by signal {-codes[0]}" if codes and codes[0] < 0 else "it ended abruptly"
    ran = ", ".join(f"{t}/{a}/seed {s}" for t, a, s in sorted(progress.running)) or "a cell"
    pool.shutdown(wait=False, cancel_futures=True)
    raise UserError(f"a cell's process died ({how}) while {ran} ran; {len(progress.done)} of {progress.total} "
                    "cells are finished; rerun the same command to go on (each cell resumes where it stopped)")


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

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: no such call; the driver's own shutdown still applies
        return
    if os.getppid() == 1:  # the driver died before the call took effect
        os._exit(1)
