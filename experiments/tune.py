"""`testbed tune`: an Optuna study over an agent's settings on one task, scored as the benchmark scores a run.

A study lives in one folder: study.db (Optuna's storage, SQLite unless --storage names another), tune.json
(what the study is: task, agent, space, budget, objective; a rerun must match it), trials/<n>/ (each trial
is a run folder, as `testbed train` writes), trials.csv and best.toml (the best trial as a settings set
that `settings=<folder>/best.toml` applies). Killed anywhere, a rerun with the same --out goes on: finished
trials stay, and a trial that was running is asked again with the same values and resumes from its
checkpoint (so its env steps are not spent twice).

The objective is the benchmark's figure (experiments/stats.py): `final`, the mean test success of the last
three evaluations (maximised), or `steps:X`, the env steps to a sustained X (three evaluations averaging
>= X; minimised). A trial that never sustains X scores budget x (2 - final): behind every trial that does,
and ranked among the rest by its final success. Trials report the same score of their last three
evaluations after each one, and the median pruner stops a trial below the median of the earlier trials at
the same env steps (not before a quarter of the budget, and not before two trials have finished).
"""

from __future__ import annotations

import csv
import fcntl
import json
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from experiments.grid import WHERE
from experiments.space import Dist
from experiments.stats import SUSTAIN, final_success, steps_to
from testbed.errors import UserError
from testbed.runs import atomic
from testbed.settings import as_overrides
from testbed.stopping import unwinding

STATE = "tune.json"
ASK_LOCK = ".ask.lock"


@dataclass(frozen=True)
class Study:
    """What a study is; the same for every trial, recorded in tune.json."""

    task: str
    agent: str
    space: tuple[Dist, ...]
    steps: int
    """env steps per trial"""
    eval_every: int | None
    objective: str
    """final, or steps:X"""
    trials: int
    """trials to finish (complete or pruned)"""
    seed: int = 0
    overrides: tuple[str, ...] = ()
    """field=value every trial takes (a settings=NAME among them picks the set the space varies)"""
    name: str = "best"
    """the set name best.toml holds"""
    storage: str | None = None
    prune: bool = True
    jobs: int = 1

    @property
    def target(self) -> float | None:
        return float(self.objective.split(":", 1)[1]) if self.objective.startswith("steps:") else None

    @property
    def direction(self) -> str:
        return "maximize" if self.target is None else "minimize"

    def same_as(self) -> dict[str, Any]:
        """The fields a rerun must repeat to go on with a study (not how many trials, nor how many jobs)."""
        d = asdict(self)
        return {k: v for k, v in json.loads(json.dumps(d)).items() if k not in ("trials", "jobs")}


def check_objective(objective: str) -> str:
    if objective == "final":
        return objective
    head, _, level = objective.partition(":")
    try:
        ok = head == "steps" and 0 < float(level) <= 1
    except ValueError:
        ok = False
    if not ok:
        raise UserError(f"--objective {objective!r}: valid are final (success of the last three evaluations) "
                        "or steps:X with X in (0, 1] (env steps to a sustained X), e.g. steps:0.9")
    return objective


def reached(study: Study, rows: list[dict[str, Any]]) -> float | None:
    """The env steps to the study's sustained level in these rows; None if not there (or no level)."""
    if study.target is None:
        return None
    success = np.array([r["test_success_rate"] for r in rows], np.float64)
    return steps_to(study.target, np.array([r["env_steps"] for r in rows], np.float64), success)


def score(study: Study, rows: list[dict[str, Any]]) -> float:
    """The objective of a trial's metric rows (at least one)."""
    final = final_success(np.array([r["test_success_rate"] for r in rows], np.float64))
    if study.target is None:
        return final
    steps = reached(study, rows)
    return steps if steps is not None else study.steps * (2.0 - final)


class _Reached(Exception):
    """A steps:X trial sustained X: its figure is fixed, the rest of its budget would not change it."""


def trial_dir(out: Path, number: int) -> Path:
    return out / "trials" / f"{number:04d}"


def _run_trial(study: Study, out: Path, trial: Any) -> float:
    """Train one trial's run (resuming the folder of the killed trial it repeats, if any); its score."""
    import optuna

    from testbed.loop import resolve, train
    from testbed.runs import read_metrics
    from testbed.types import Budget

    values = {d.name: d.suggest(trial) for d in study.space}
    run_dir, repeats = trial_dir(out, trial.number), trial.user_attrs.get("repeats")
    resume = repeats is not None and (trial_dir(out, repeats) / "config.json").exists() and not run_dir.exists()
    if resume:
        trial_dir(out, repeats).rename(run_dir)  # the killed trial's epochs are this one's
    run = resolve(study.task, study.agent, study.seed, trial_overrides(study, values),
                  Budget(None, study.steps, None, study.eval_every), run_dir)
    rows: list[dict[str, Any]] = read_metrics(run_dir) if resume else []

    def on_epoch(row: dict[str, Any]) -> None:
        rows[:] = [r for r in rows if r["env_steps"] < row["env_steps"]] + [row]  # a resume drops later rows
        if reached(study, rows) is not None:
            raise _Reached
        if study.prune and len(rows) >= SUSTAIN:
            trial.report(score(study, rows), int(row["env_steps"]))
            if study.steps // 4 <= row["env_steps"] < study.steps and trial.should_prune():
                raise optuna.TrialPruned(f"pruned at {row['env_steps']} env steps")

    try:
        rows = train(run, resume=resume, on_epoch=on_epoch)
    except _Reached:
        pass
    return score(study, rows)


def trial_overrides(study: Study, values: dict[str, Any]) -> list[str]:
    """A trial's field=value list: one process and one torch thread per trial when trials run side by side
    (as a grid's cells do), then the study's fixed fields, then the trial's values."""
    per_trial = ["n_workers=0", "torch_threads=1"] if study.jobs > 1 else []
    return [*per_trial, *study.overrides, *as_overrides(values)]


def _load(study: Study, out: Path, worker_index: int = 0) -> Any:
    """The study from its storage, with a sampler of its own for each worker: seeded from the study's seed,
    the worker's index and the trials already there, so neither workers side by side nor a rerun draw again
    the values of the first random trials."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    started = len(optuna.load_study(study_name=study_name(out), storage=storage_url(study, out)).trials)
    sampler_seed = int(np.random.SeedSequence([study.seed, worker_index, started]).generate_state(1)[0])
    pruner = (optuna.pruners.MedianPruner(n_startup_trials=2, n_warmup_steps=0) if study.prune
              else optuna.pruners.NopPruner())
    return optuna.load_study(study_name=study_name(out), storage=storage_url(study, out),
                             sampler=optuna.samplers.TPESampler(seed=sampler_seed), pruner=pruner)


def study_name(out: Path) -> str:
    """The study's name in its storage: its folder's absolute path, so folders may share one --storage."""
    return str(out.resolve())


def storage_url(study: Study, out: Path) -> str:
    return study.storage or f"sqlite:///{(out / 'study.db').resolve()}"


def worker(study: Study, out: Path, index: int = 0) -> None:
    """Ask, train and tell trials until the study has `study.trials` finished ones (or as many failed);
    index: the worker's number among those side by side."""
    import optuna
    from optuna.trial import TrialState

    from testbed.registry import load_plugins

    load_plugins()  # in a spawned process or a Ray worker the agents are not registered yet
    s = _load(study, out, index)
    while True:
        with open(out / ASK_LOCK, "a") as lock:  # one asker at a time: the count and the ask agree
            fcntl.flock(lock, fcntl.LOCK_EX)
            states = [t.state for t in s.get_trials(deepcopy=False)]
            done = sum(st in (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING) for st in states)
            failed = sum("error" in t.user_attrs for t in s.get_trials(deepcopy=False))
            if done >= study.trials or failed > study.trials:
                return
            trial = s.ask()
        try:
            value = _run_trial(study, out, trial)
        except optuna.TrialPruned as e:
            s.tell(trial, state=TrialState.PRUNED)
            print(f"trial {trial.number}: {e} ({_values(trial.params)})", flush=True)
        except UserError as e:
            trial.set_user_attr("error", str(e))
            s.tell(trial, state=TrialState.FAIL)
            print(f"trial {trial.number}: failed: {e}", flush=True)
        else:  # a kill (any other exception) leaves the trial RUNNING: the next driver repeats it
            s.tell(trial, value)
            print(f"trial {trial.number}: score {value:.4g} ({_values(trial.params)})", flush=True)
        write_results(study, out, s)


def _values(params: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())


def prepare(study: Study, out: Path) -> None:
    """Create the study, or check a rerun's against tune.json and queue again the trials a kill left running."""
    import optuna
    from optuna.trial import TrialState

    state = out / STATE
    if state.exists():
        try:
            held = json.loads(state.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise UserError(f"--out {out}: {STATE} is damaged; it cannot say which study the folder holds") from None
        mine = study.same_as()
        differ = sorted(k for k in set(held) | set(mine) if held.get(k) != mine.get(k))
        if differ:
            raise UserError(f"--out {out} holds another study (it differs in {', '.join(differ)}); "
                            "choose another folder, or repeat that study's options to go on with it")
    out.mkdir(parents=True, exist_ok=True)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    s = optuna.create_study(study_name=study_name(out), storage=storage_url(study, out), direction=study.direction,
                            load_if_exists=True)
    if not state.exists():
        with atomic(state) as tmp:
            tmp.write_text(json.dumps(study.same_as(), indent=2))
    for t in s.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):  # a killed driver's trials
        s.tell(t.number, state=TrialState.FAIL)
        s.enqueue_trial(t.params, user_attrs={"repeats": t.number})


def run_study(study: Study, out: Path, backend: str = "local") -> Any:
    """Prepare and run the study with study.jobs workers: this process alone when 1, else local processes
    or (backend ray) Ray tasks of one CPU each; the Optuna study when it is done."""
    from experiments.grid import die_with_parent
    from testbed import runs

    if out.exists() and not (out / STATE).exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"--out {out} already exists and holds no study; choose another folder")
    with runs.hold(out, "study folder"), unwinding():
        prepare(study, out)
        if backend == "ray":
            from experiments.ray_grid import import_ray

            ray = import_ray()
            if not ray.is_initialized():
                ray.init(num_cpus=study.jobs, include_dashboard=False, log_to_driver=True)
            task = ray.remote(num_cpus=1, max_retries=0)(worker)
            ray.get([task.remote(study, out.resolve(), i) for i in range(study.jobs)])
        elif study.jobs <= 1:
            worker(study, out)
        else:
            pool = ProcessPoolExecutor(max_workers=study.jobs, mp_context=mp.get_context("spawn"),
                                       initializer=die_with_parent)
            try:
                futures = [pool.submit(worker, study, out, i) for i in range(study.jobs)]
                wait(futures)
                for f in futures:
                    f.result()
                pool.shutdown()  # inside: a signal while the workers are told to stop must still stop them
            except BaseException:
                for proc in list((getattr(pool, "_processes", None) or {}).values()):  # None once shut down
                    proc.terminate()
                pool.shutdown(wait=False, cancel_futures=True)
                raise
        s = _load(study, out)
        write_results(study, out, s)
        return s


def write_results(study: Study, out: Path, s: Any) -> None:
    """trials.csv (every trial: number, state, score, values) and best.toml (the best so far)."""
    from optuna.trial import TrialState

    names = [d.name for d in study.space]
    trials = s.get_trials(deepcopy=False)
    repeated = {t.user_attrs["repeats"]: t.number for t in trials if "repeats" in t.user_attrs}
    with atomic(out / "trials.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["trial", "state", "score", *names, "note"])
        for t in trials:
            note = t.user_attrs.get("error") or (f"killed; repeated as trial {repeated[t.number]}"
                                                 if t.number in repeated else "")
            w.writerow([t.number, t.state.name.lower(), "" if t.value is None else t.value,
                        *(t.params.get(n, "") for n in names), note])
    complete = s.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if complete:
        best = s.best_trial
        write_best(study, out, best.number, best.value, best.params)


def write_best(study: Study, out: Path, number: int, value: float, params: dict[str, Any]) -> None:
    """best.toml: the settings set the best trial trained with, whole (its base set's fields for the task,
    the study's fixed fields, the drawn values), so `settings=<out>/best.toml` alone repeats it."""
    from testbed import settings as settings_mod
    from testbed.registry import get_agent

    choice, fixed = settings_mod.split_choice(list(study.overrides))
    baked = settings_mod.pick(get_agent(study.agent).settings_file, study.task, choice)
    baked.update(o.split("=", 1) for o in fixed)
    baked.update(params)
    what = (f"final success {value:.2f}" if study.target is None else
            f"{value:,.0f} env steps to a sustained {study.target}" if value < study.steps else
            f"no sustained {study.target} within the budget (score {value:,.0f})")
    lines = [
        f"# testbed tune: {study.agent} on {study.task}, {study.steps:,} env steps per trial, seed {study.seed},",
        f"# objective {study.objective}; best trial {number} of {out}: {what}.",
        f"# Set {choice} with the study's fixed fields and the trial's values. One seed per trial: confirm it",
        "# with more seeds before citing it. Apply with",
        f"#   testbed train --task {study.task} --agent {study.agent} settings={out / 'best.toml'}",
        f'[{study.name}."{study.task}"]',
        *(f"{k} = {_toml(v)}" for k, v in baked.items() if k not in WHERE),  # where it ran is not how it learnt
    ]
    with atomic(out / "best.toml") as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int | float):
        return repr(value)
    text = str(value)
    for kind in (int, float):
        try:
            return repr(kind(text))
        except ValueError:
            pass
    return "true" if text.lower() == "true" else "false" if text.lower() == "false" else json.dumps(text)
