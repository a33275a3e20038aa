"""`testbed model-check`: fit a world model on random-action data and report its open-loop errors.

A command function mounted by testbed/cli.py from SUBCOMMANDS, so `testbed model-check --task T --model M
[field=value ...]` needs no change to the CLI. Heavy imports stay inside.
"""

from __future__ import annotations

import time
from pathlib import Path

import typer

from testbed.errors import UserError


def model_check(
    ctx: typer.Context,
    task: str = typer.Option(..., help="task name, see `testbed tasks`"),
    model: str = typer.Option("ensemble", help="world model: mlp, ensemble, gp, mujoco"),
    episodes: int = typer.Option(20, help="random-action episodes to fit on"),
    test_episodes: int = typer.Option(5, help="held-out random-action episodes to measure on"),
    horizon: int = typer.Option(10, help="longest open-loop horizon K"),
    out: Path | None = typer.Option(None, help="folder for kstep.csv and kstep.png (default model_checks/...)"),
    seed: int = typer.Option(0, help="seed of the data and the model"),
    settings: list[str] = typer.Option([], "--set", help="model setting field=value (repeatable; or give "
                                       "field=value alone, as train does)"),
) -> None:
    """Fit a world model on random-action episodes of a task; print and save its k-step errors. Extra
    `field=value` arguments are model settings."""
    from rich.console import Console
    from rich.table import Table

    from testbed.config import build, check_seed, split_overrides
    from testbed.tasks import get_task
    from world_models import diagnostics as dg
    from world_models.registry import get_model

    t, spec = get_task(task), get_model(model)
    for name, value in (("--episodes", episodes), ("--test-episodes", test_episodes), ("--horizon", horizon)):
        if value < 1:
            raise UserError(f"{name} must be >= 1, got {value}")
    check_seed(seed)
    if seed + 10_000 >= 2**32:
        raise UserError(f"--seed must be below 2**32 - 10000 (the test data uses seed + 10000), got {seed}")
    if horizon > t.horizon:
        raise UserError(f"--horizon must be <= the task's episode length {t.horizon}, got {horizon}")
    out = out or Path("model_checks") / f"{t.name.replace(':', '_')}__{model}__{seed}"
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"--out {out} already exists and is not empty; choose another folder")
    pairs = [*settings, *ctx.args]
    cfg = build(spec.config_cls, split_overrides(pairs, {"model": spec.config_cls})["model"], model)
    console = Console()
    m = spec.make(t, cfg, seed)
    states = bool(getattr(m, "uses_state", False))
    t0 = time.perf_counter()
    train = dg.collect_random(t, episodes, seed, record_states=states)
    test = dg.collect_random(t, test_episodes, seed + 10_000, record_states=states)
    t1 = time.perf_counter()
    stats = m.fit(dg.transitions(m, train))
    t2 = time.perf_counter()
    errors = dg.kstep_errors(m, test, horizon, seed=seed)
    console.print(f"{t.name} {model}: {train.n_steps} transitions collected in {t1 - t0:.1f} s, fitted in "
                  f"{t2 - t1:.1f} s ({stats.epochs} epochs, val loss {stats.val_loss:.4g}, one-step val MSE "
                  f"{stats.val_mse:.4g}); open-loop errors over {errors.starts} starts:")
    split = errors.contact_goal_err is not None
    extra = (f"goal error, contact ({errors.contact_starts})", f"goal error, free ({errors.free_starts})")
    table = Table("k", "obs MSE", "goal error (m)", *(extra if split else ()))
    for i, k in enumerate(errors.horizon):
        cells = [f"{errors.contact_goal_err[i]:.4g}", f"{errors.free_goal_err[i]:.4g}"] if split else []
        table.add_row(str(int(k)), f"{errors.obs_mse[i]:.4g}", f"{errors.goal_err[i]:.4g}", *cells)
    console.print(table)
    if split:
        console.print(f"contact: windows of the held-out episodes in which the object moves (> {dg.MOVED * 1000:.0f} "
                      "mm in a step); free: the others")
    out.mkdir(parents=True, exist_ok=True)
    dg.write_csv(errors, out / "kstep.csv")
    dg.plot(errors, out / "kstep.png", f"{t.name}, {model}: open-loop error on held-out random episodes")
    console.print(f"wrote {out / 'kstep.csv'} and {out / 'kstep.png'}")
