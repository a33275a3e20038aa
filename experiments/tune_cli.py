"""`testbed tune`: the command line of an Optuna study (experiments/tune.py), a command function the CLI
mounts from SUBCOMMANDS (it takes extra field=value arguments)."""

from __future__ import annotations

from pathlib import Path

import typer

from testbed.errors import UserError

BACKENDS = ("local", "ray")


def tune(
    ctx: typer.Context,
    task: str = typer.Option(..., help="task name, see `testbed tasks`"),
    agent: str = typer.Option(..., help="agent name, see `testbed agents`"),
    space: Path = typer.Option(..., help="search space: TOML, one table per setting (low/high[/log/step] or "
                               "choices)"),
    trials: int = typer.Option(20, help="trials to finish (complete or pruned)"),
    steps: int = typer.Option(20_000, help="env steps per trial"),
    eval_every: int | None = typer.Option(None, help="env steps between tests (default: every epoch)"),
    objective: str = typer.Option("final", help="final (mean success of the last three tests, maximised) or "
                                  "steps:X (env steps to a sustained X, minimised)"),
    seed: int = typer.Option(0, help="seed of every trial's run and of the sampler"),
    out: Path | None = typer.Option(None, help="study folder (default tunes/<task>__<agent>); an existing "
                                    "one of the same study goes on"),
    storage: str | None = typer.Option(None, help="Optuna storage URL (default sqlite:///<out>/study.db)"),
    jobs: int = typer.Option(1, help="trials side by side (one torch thread each when > 1)"),
    backend: str = typer.Option("local", help="local (processes on this machine) or ray (Ray tasks)"),
    name: str = typer.Option("best", help="the name of the settings set best.toml holds"),
    prune: bool = typer.Option(True, help="stop trials below the median of earlier ones at the same env steps"),
) -> None:
    """Search an agent's settings on one task with Optuna; write trials.csv and best.toml (apply it with
    settings=<out>/best.toml). Extra `field=value` arguments are fixed for every trial."""
    from rich.console import Console

    from experiments.space import check_values, declared_fields, load_space
    from experiments.tune import Study, check_objective, run_study
    from testbed.config import check_seed
    from testbed.loop import TrainConfig
    from testbed.registry import get_agent
    from testbed.types import Budget

    try:
        import optuna  # noqa: F401
    except ImportError:
        raise UserError('testbed tune needs optuna: pip install -e ".[tune]"') from None
    for label, value in (("--trials", trials), ("--steps", steps), ("--jobs", jobs)):
        if value < 1:
            raise UserError(f"{label} must be >= 1, got {value}")
    if eval_every is not None and eval_every < 1:
        raise UserError(f"--eval-every must be >= 1, got {eval_every}")
    if backend not in BACKENDS:
        raise UserError(f"unknown --backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if not name.isidentifier():
        raise UserError(f"--name {name!r} must be a plain name (letters, digits, _), e.g. best")
    spec = get_agent(agent)
    dists = load_space(space, declared_fields(TrainConfig, spec.config_cls))
    fixed = list(ctx.args)
    bad = [a for a in fixed if "=" not in a]
    if bad:
        raise UserError(f"unexpected argument {bad[0]!r}; extra arguments are field=value settings")
    out = out or Path("tunes") / f"{task.replace(':', '_')}__{agent}"
    study = Study(task, agent, tuple(dists), steps, eval_every, check_objective(objective), trials,
                  check_seed(seed), tuple(fixed), name, storage, prune, jobs)
    check_values(dists, task, agent, study.seed, fixed, Budget(None, steps, None, eval_every), space)
    result = run_study(study, out, backend)
    console = Console()
    done = [t for t in result.get_trials(deepcopy=False) if t.value is not None]
    if done:
        console.print(f"best trial {result.best_trial.number}: score {result.best_value:.4g}; "
                      f"{len(result.trials)} trials in {out / 'trials.csv'}")
        console.print(f"wrote {out / 'best.toml'}; train with it: testbed train --task {task} --agent {agent} "
                      f"settings={out / 'best.toml'}")
    else:
        console.print(f"no trial completed; see {out / 'trials.csv'}")
