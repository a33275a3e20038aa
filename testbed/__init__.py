"""The shared kernel of the manipulation testbed, and its Python API:

    import testbed
    run_dir = testbed.train("FetchReach", "ddpg_her", steps=5000)      # the run folder, as `testbed train`
    policy = testbed.load_policy(run_dir)                              # or a file `testbed export` wrote
    action = policy.predict(obs, deterministic=True)                   # obs: one gymnasium observation dict
    table = testbed.compare("families")                                # results.csv's rows, as `testbed compare`
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__version__ = "0.1.0"


def load_policy(path: str | Path) -> Any:
    """The trained policy of a run folder or an exported policy file (testbed/policy.py)."""
    from testbed.policy import load_policy as load

    return load(path)


def train(task: str, agent: str, *, seed: int = 0, steps: int | None = None, epochs: int | None = None,
          eval_every: int | None = None, until: float | None = None, out: str | Path | None = None,
          demos: str | None = None, **settings: Any) -> Path:
    """Train one agent on one task as `testbed train` does (settings are its field=value overrides, e.g.
    n_step=3 or settings="tuned"; a part's fields as a dict, planner_settings={"population": 64}, or by their
    dotted names, **{"model.members": 5}); returns the run folder. The envs step in this process (n_workers=0) unless
    settings say otherwise, so it runs from a notebook or a script without a main guard. Bad input raises
    testbed.errors.UserError."""
    from testbed import runs
    from testbed.config import check_seed, parts
    from testbed.errors import UserError
    from testbed.loop import check_budget, resolve
    from testbed.loop import train as run_training
    from testbed.registry import get_agent, load_plugins
    from testbed.settings import as_overrides, flat
    from testbed.types import Budget

    load_plugins()
    budget = Budget(epochs if epochs is not None or steps is not None else 50, steps, until, eval_every)
    check_budget(budget)
    run_dir = Path(out) if out is not None else runs.default_run_dir(task, agent, check_seed(seed))
    if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        raise UserError(f"out {run_dir} already exists and is not empty; choose another folder")
    prefix = {field: name for name, (field, _) in parts(get_agent(agent).config_cls).items()}  # planner_settings
    plain = {"n_workers": 0, **{k: v for k, v in settings.items() if k not in prefix}}
    overrides = as_overrides(flat(plain) | flat({prefix[k]: v for k, v in settings.items() if k in prefix}))
    run = resolve(task, agent, check_seed(seed), overrides + ([f"demos={demos}"] if demos else []), budget, run_dir)
    run_training(run)
    return run_dir


def compare(preset: str = "families", *, out: str | Path | None = None, jobs: int = 0, **settings: Any
            ) -> list[dict[str, str]]:
    """Run a compare preset as `testbed compare --preset` does (settings: field=value for every run, a part's
    fields by their dotted names) and return the rows of its results.csv (one per run and test policy). Its
    cells run in worker processes: call it under `if __name__ == "__main__":` in a script, as Python's
    multiprocessing asks."""
    import csv
    import os

    from rich.console import Console

    from testbed.registry import COMMANDS, load_plugins
    from testbed.settings import as_overrides, flat

    load_plugins()
    overrides = as_overrides(flat(settings))
    report_dir = COMMANDS["compare"](preset=preset, grid=None, tasks=None, agents=None, seeds="0", steps=None,
                                     epochs=None, overrides=overrides, out=None if out is None else Path(out),
                                     jobs=jobs or os.cpu_count() or 1, dry_run=False, console=Console(quiet=True))
    with open(Path(report_dir) / "results.csv") as f:
        return list(csv.DictReader(f))
