"""`testbed demos ...`: collect, list, show and verify demonstration datasets."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import typer
from rich.progress import Progress
from rich.table import Table

from demos import dataset as ds
from demos.experts import scripted_expert
from testbed.collect import Collector
from testbed.config import check_seed
from testbed.errors import UserError
from testbed.fmt import make_console
from testbed.tasks import TASKS, Task, get_task
from testbed.types import Episodes, Obs

app = typer.Typer(help="Demonstration datasets (Minari): collect, list, show, verify.", no_args_is_help=True)
console = make_console()


def _expert(task: Task, expert: str) -> tuple[Callable[[Obs], np.ndarray], str]:
    """The policy behind --expert: `scripted`, or a run directory of `testbed train`."""
    if expert == "scripted":
        return scripted_expert(task.name), "scripted"
    from testbed.loop import from_run_dir, load_agent, make_agent
    from testbed.runs import load_checkpoint

    run = from_run_dir(Path(expert))
    if run.task.name.removesuffix("-dense") != task.name.removesuffix("-dense"):
        raise UserError(f"--expert {expert} was trained on {run.task.name}, not {task.name}")
    agent = make_agent(run)
    load_agent(run, agent, load_checkpoint(Path(expert)), f"--expert {expert}")
    return (lambda o: agent.act(o, explore=False)), f"{run.spec.name}"


@app.command()
def collect(
    task: str = typer.Option(..., help="task name, see `testbed tasks`"),
    expert: str = typer.Option("scripted", help="`scripted`, or a run directory of `testbed train`"),
    episodes: int = typer.Option(100, help="episodes to store"),
    noise: float = typer.Option(0.0, help="std of Gaussian noise added to the expert's actions"),
    only_success: bool = typer.Option(False, "--only-success", help="keep successful episodes only"),
    dataset_id: str = typer.Option("", "--id", help="dataset id (default e.g. fetch-push/scripted-v0)"),
    seed: int = typer.Option(0, help="seed of the reset and noise streams"),
) -> None:
    """Record an expert into a new Minari dataset, with reset seeds and simulator states."""
    t = get_task(task)
    if episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {episodes}")
    if not noise >= 0 or noise == float("inf"):  # NaN fails >= too
        raise UserError(f"--noise must be a finite number >= 0, got {noise}")
    check_seed(seed)
    policy, name = _expert(t, expert)
    dataset_id = dataset_id or ds.default_id(t, name)
    ds.check_store()  # before collecting, not after
    ds.drop_leftovers()  # of a killed collect, even one killed after its dataset was moved into place
    ds.refuse_existing(dataset_id)
    rng = np.random.default_rng([seed, 3])
    clean: list[np.ndarray] = []  # the expert's own actions of the rollout under way: with noise, the labels

    def act(o: Obs) -> np.ndarray:
        a = np.clip(np.asarray(policy(o), np.float32), -1.0, 1.0)
        clean.append(a)
        return a + noise * rng.standard_normal(a.shape) if noise else a

    kept: list[Episodes] = []
    n_kept = tried = 0
    start = time.perf_counter()
    with Collector(t, n_envs=min(episodes, 8), n_workers=1, seed=seed, record_states=True) as c, \
            Progress(console=console) as progress:
        bar = progress.add_task(f"collecting {dataset_id}", total=episodes)
        while n_kept < episodes:
            if only_success and tried >= 20 * episodes:
                raise UserError(f"only {n_kept} successful episodes in {tried}; lower --episodes or --noise")
            clean.clear()
            ep = c.rollout(act)
            if noise:  # executed actions carry the noise; bc learns the expert's (DART, Laskey et al. 2017)
                ep = ep._replace(labels=np.stack(clean, axis=1))
            tried += ep.actions.shape[0]
            keep = ep.success[:, -1] > 0 if only_success else np.ones(ep.actions.shape[0], bool)
            keep &= np.cumsum(keep) <= episodes - n_kept
            if keep.any():
                kept.append(Episodes(*(None if f is None else f[keep] for f in ep)))
                n_kept += int(keep.sum())
            progress.update(bar, completed=n_kept)
        rate = c.env_steps / (time.perf_counter() - start)
    data = ds.write(dataset_id, t, kept, name, noise)
    success = data.storage.metadata["testbed_success_rate"]
    tried_note = f" ({tried} tried)" if only_success else ""  # else only the last batch's surplus was dropped
    console.print(f"wrote {dataset_id}: {n_kept} episodes{tried_note}, success {success:.2f}, "
                  f"{rate:.0f} env steps/s, in {ds.datasets_path()}")


@app.command(name="list")
def list_cmd() -> None:
    """The local datasets, with their task, expert and success rate."""
    import minari

    for left in ds.leftovers():
        console.print(f"warning: {left} is the leftover of a killed `demos collect`, not a dataset; delete it")
    table = Table("id", "task", "episodes", "steps", "expert", "success")
    for dataset_id, meta in sorted(minari.list_local_datasets().items()):
        table.add_row(dataset_id, str(meta.get("testbed_task", "-")),
                      str(meta.get("total_episodes")), str(meta.get("total_steps")),
                      str(meta.get("algorithm_name", "-")), _fmt(meta.get("testbed_success_rate")))
    console.print(table)


@app.command()
def check(clean: bool = typer.Option(False, "--clean", help="delete the leftovers of killed writes")) -> None:
    """The store's health: every dataset read whole and checked against its checksums, and leftovers of
    killed `demos collect` runs. Exit 1 when something is wrong (after --clean: when a dataset is)."""
    import minari

    bad = 0
    for left in ds.leftovers():
        if clean:
            shutil.rmtree(left, ignore_errors=True)
            console.print(f"deleted {left}, the leftover of a killed `demos collect`")
        else:
            bad += 1
            console.print(f"leftover: {left} (a killed `demos collect`; `testbed demos check --clean` deletes it)")
    unlisted = ds.unlisted()
    for dataset_id in unlisted:
        bad += 1
        console.print(f"unreadable: {dataset_id} (its data/metadata.json is empty, cut short or missing, so Minari "
                      f"does not list it); `rm -r {Path(ds.datasets_path()) / dataset_id}` removes it")
    ids = sorted(minari.list_local_datasets())
    for dataset_id in ids:
        try:
            data = ds.load(dataset_id)
            ds.check_digests(data, ds.read_episodes(data))
        except UserError as e:
            bad += 1
            console.print(f"{e}; `minari delete {dataset_id}` removes it")
        else:
            sums = "checksums match" if data.storage.metadata.get("testbed_sha256") else "no checksums to check"
            console.print(f"ok: {dataset_id} ({data.total_episodes} episodes, {sums})")
    n = len(ids) + len(unlisted)
    console.print(f"{n} dataset{'s' * (n != 1)} in {ds.datasets_path()}, {bad} problem{'s' * (bad != 1)}")
    if bad:
        raise typer.Exit(1)


def _fmt(x: Any) -> str:
    return "-" if x is None else f"{x:.2f}"


@app.command()
def show(dataset_id: str = typer.Argument(..., help="dataset id")) -> None:
    """Episodes, steps, success rate and mean return of a dataset."""
    data = ds.load(dataset_id)
    eps = ds.read_episodes(data)
    returns = [float(np.sum(e.rewards)) for e in eps]
    success = [float(np.asarray((e.infos or {}).get("is_success", [0.0]))[-1]) for e in eps]
    spec = data.spec.env_spec
    labelled = bool(eps) and all("expert_action" in (e.infos or {}) for e in eps)
    noise = data.storage.metadata.get("testbed_noise")
    console.print(f"{dataset_id}: env {spec.id if spec else '?'}, {data.total_episodes} episodes, "
                  f"{data.total_steps} steps, success {np.mean(success):.2f}, return {np.mean(returns):.2f}"
                  + (f", action noise {noise}" if noise else "")
                  + (", the expert's own actions kept (bc clones them)" if labelled else ""))


@app.command()
def verify(dataset_id: str = typer.Argument(..., help="dataset id")) -> None:
    """Replay every episode from its reset seed and check the observations and states match."""
    data = ds.load(dataset_id)
    spec = data.spec.env_spec
    task = next((t for t in TASKS.values() if spec and t.env_id == spec.id), None)
    if task is None:
        raise UserError(f"dataset {dataset_id!r} is for {spec.id if spec else 'an unknown env'}, not a testbed task")
    good, total, failing = ds.verify(data, task)
    shown = ", ".join(map(str, failing[:10])) + (", ..." if len(failing) > 10 else "")
    console.print(f"{dataset_id}: {good}/{total} episodes replay exactly"
                  + (f"; not: episode {shown}" if failing else ""))
    if good != total:
        raise typer.Exit(1)
