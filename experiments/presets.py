"""Grids for `testbed compare`: tasks x rows x seeds under one protocol, written as data (TOML).

The shipped presets are the files in experiments/grids/ (`testbed compare --list`); a user's grid is a
file of the same form (`--grid FILE`) or command-line lists (`--tasks ... --agents ... --seeds 0-4`):

    summary = "what the grid answers"
    tasks = ["FetchPush", "FetchPickAndPlace"]
    agents = ["ddpg_her@tuned", "her_bc", "bc>ddpg_her@finetune"]   # rows: experiments/rows.py
    seeds = "0-4"                 # or a list [0, 1, 2]
    steps = 300000                # env steps per run, or per task: {FetchPush = 300000, "Hand*" = 1000000}
    eval_every = 10000            # test every this many env steps (per task too); default: every row's epoch
    n_test = 20                   # test episodes per evaluation, every row alike
    overrides = ["n_step=3"]      # field=value for every run
    demo_episodes = 100           # scripted demos collected per task for the rows that take --demos
    until = 1.0                   # optional: a run stops at its first test with this success
    order = "listed"              # or "longest" (the default): which cells start first
    [agent_overrides]
    her_bc = ["demo_batch_size=128"]
    [stop_early]                  # rows too slow for the budget: they stop here, and the report says so
    mpc_ensemble = 50000          # or per task: {"*" = 30000, FetchPush = 50000}

The protocol is the grid's, the same for every row of a task: the budget in env steps, the evaluation
points, the test episodes, the plain start states (a row that trains from other starts says so in its name).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from fnmatch import fnmatchcase
from pathlib import Path
from typing import Any

from testbed.errors import UserError, why
from testbed.types import Budget

GRIDS = Path(__file__).parent / "grids"
"""The shipped presets, one TOML file each, named by its stem."""


@dataclass(frozen=True)
class Preset:
    """A comparison grid. overrides apply to every run (`field=value`, as on the train command line)."""

    name: str
    summary: str
    tasks: tuple[str, ...]
    agents: tuple[str, ...]
    """the rows, each named as experiments/rows.py parses them"""
    seeds: tuple[int, ...]
    steps: dict[str, int] = field(default_factory=dict)
    """env steps per run, by task pattern (fnmatch, later patterns win); the same for every row of a task"""
    eval_every: dict[str, int] = field(default_factory=dict)
    """env steps between tests, by task pattern; a task not named tests at the least common multiple of its
    rows' epoch sizes"""
    n_test: int = 20
    """test episodes per evaluation, for every row"""
    overrides: tuple[str, ...] = field(default_factory=tuple)
    demo_episodes: int = 0
    """scripted demos per task, collected into the report folder for the agents that take --demos"""
    agent_overrides: dict[str, tuple[str, ...]] = field(default_factory=dict)
    """extra overrides for some rows only, after `overrides` (e.g. how an MPC agent splits its budget)"""
    improvement: tuple[str, ...] = ()
    """two rows X, Y whose probability of improvement P(X > Y) the report gives, or "*", Y for every row
    against Y (default: every row against the grid's first)"""
    until: float | None = None
    """stop each run at its first test with success >= until (1.0: a run stops once solved); the report
    holds a stopped run's last success to the end of the budget"""
    stop_early: dict[str, dict[str, int]] = field(default_factory=dict)
    """rows too slow for the task's budget and the env steps they stop at, by task pattern (fnmatch, later
    patterns win; a task no pattern names trains the full budget); the report marks them"""
    order: str = "longest"
    """which cells start first: longest (the dearest first: the grid ends soonest) or listed (task by task,
    row by row, seed by seed: a grid stopped part way holds whole rows and tasks)"""

    def task_steps(self, task: str) -> int:
        """The task's budget in env steps."""
        return _by_task(self.steps, task, "steps", self.name)

    def task_eval_every(self, task: str) -> int | None:
        """The grid's test interval on the task, or None where it gives none (then the rows' epochs decide)."""
        matched = [v for pattern, v in self.eval_every.items() if fnmatchcase(task, pattern)]
        return matched[-1] if matched else None

    def stops_early(self, task: str, row: str) -> int | None:
        """The env steps at which the row stops on the task, short of the task's budget; None: it trains it all."""
        matched = [v for pattern, v in self.stop_early.get(row, {}).items() if fnmatchcase(task, pattern)]
        return matched[-1] if matched and matched[-1] < self.task_steps(task) else None

    def row_steps(self, task: str, row: str) -> int:
        """The env steps a row trains on the task: the task's budget, or less where the row stops early."""
        return self.stops_early(task, row) or self.task_steps(task)

    def budget(self, task: str, row: str, eval_every: int | None) -> Budget:
        return Budget(env_steps=self.row_steps(task, row), success=self.until, eval_every=eval_every)


def _by_task(table: dict[str, int], task: str, what: str, grid: str) -> int:
    value = None
    for pattern, v in table.items():
        if fnmatchcase(task, pattern):
            value = v
    if value is None:
        raise UserError(f"grid {grid}: {what} names no value for task {task!r} (patterns: {', '.join(table)})")
    return value


ORDERS = ("longest", "listed")


MAX_SEEDS = 1_000
"""seeds one grid may name (a range of 10^8 took gigabytes before anything was checked)"""


def parse_seeds(spec: Any) -> tuple[int, ...]:
    """Seeds from "0-4", "0,3,7", an int or a list of ints; each in [0, 2**32)."""
    try:
        if isinstance(spec, list):
            seeds = [int(s) for s in spec if not isinstance(s, bool)]
            if len(seeds) != len(spec):
                raise ValueError
        elif isinstance(spec, int) and not isinstance(spec, bool):
            seeds = [spec]
        else:
            seeds = []
            for part in str(spec).split(","):
                lo, _, hi = part.strip().partition("-")
                a, b = int(lo), int(hi) if hi else int(lo)
                if b < a:
                    raise UserError(f"seeds {part.strip()!r}: the range runs backwards; write low-high, e.g. 0-4")
                if b - a + 1 + len(seeds) > MAX_SEEDS:
                    raise UserError(f"seeds {spec!r}: at most {MAX_SEEDS:,} seeds in one grid")
                seeds += range(a, b + 1)
    except ValueError:
        raise UserError(f"seeds {spec!r}: expected a range like 0-4, a list like 0,3,7, or ints") from None
    if not seeds or any(not 0 <= s < 2**32 for s in seeds) or len(set(seeds)) != len(seeds):
        raise UserError(f"seeds {spec!r}: expected distinct seeds in [0, 2**32)")
    return tuple(seeds)


def _strings(value: Any, what: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [v for v in value.split(",") if v]
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise UserError(f"{what} must be a list of strings, got {value!r}")
    return tuple(value)


def _per_task(value: Any, key: str, name: str, tasks: tuple[str, ...]) -> dict[str, int]:
    """An int for every task, or a table of task patterns -> int; each >= 1."""
    table = value if isinstance(value, dict) else {"*": value}
    for pattern, v in table.items():
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise UserError(f"grid {name}: {key} must be an integer >= 1 (or a table of task = integer), "
                            f"got {v!r}" + (f" for {pattern!r}" if pattern != "*" else ""))
    return table


def _stops(value: Any, row: str, name: str, tasks: tuple[str, ...]) -> dict[str, int]:
    """A row's stop_early: env steps, or a table of task patterns -> env steps, each pattern naming a task."""
    table = _per_task(value, f"stop_early.{row}", name, tasks)
    idle = [p for p in table if not any(fnmatchcase(t, p) for t in tasks)]
    if idle:
        raise UserError(f"grid {name}: stop_early.{row} names {', '.join(repr(p) for p in idle)}, which matches "
                        f"none of the grid's tasks ({', '.join(tasks)}); patterns are fnmatch, e.g. \"Hand*\"")
    return table


def make_grid(name: str, data: dict[str, Any]) -> Preset:
    """A Preset from the grid file's (or the command line's) fields; unknown or ill-typed fields: UserError."""
    known = {f.name for f in fields(Preset)} - {"name"}
    if "epochs" in data:
        raise UserError(f"grid {name}: budgets are env steps, the same for every row whatever its epoch size: "
                        "write steps = N instead of epochs")
    unknown = set(data) - known
    if unknown:
        raise UserError(f"grid {name}: unknown field(s) {', '.join(sorted(unknown))}; "
                        f"valid: {', '.join(sorted(known))}")
    for need in ("tasks", "agents"):
        if need not in data:
            raise UserError(f"grid {name}: needs {need} = [...]")
    if "steps" not in data:
        raise UserError(f"grid {name}: give a budget, steps = N (env steps per run)")
    tasks, agents = _strings(data["tasks"], "tasks"), _strings(data["agents"], "agents")
    for what, names in (("tasks", tasks), ("agents", agents)):
        if not names:
            raise UserError(f"grid {name}: {what} is empty; name at least one")
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise UserError(f"grid {name}: {what} names {', '.join(twice)} twice; a row or task is one line")
    ints = {}
    for key in ("demo_episodes", "n_test"):
        value = data.get(key, 0 if key == "demo_episodes" else 20)
        if not isinstance(value, int) or isinstance(value, bool) or value < (key == "n_test"):
            raise UserError(f"grid {name}: {key} must be an integer >= {int(key == 'n_test')}, got {value!r}")
        ints[key] = value
    until = data.get("until")
    if until is not None and (isinstance(until, bool) or not isinstance(until, int | float) or not 0 < until <= 1):
        raise UserError(f"grid {name}: until is a test success rate in (0, 1], got {until!r}")
    order = data.get("order", "longest")
    if order not in ORDERS:
        raise UserError(f"grid {name}: order must be one of {', '.join(ORDERS)}, got {order!r}")
    per_agent = data.get("agent_overrides", {})
    if not isinstance(per_agent, dict):
        raise UserError(f"grid {name}: agent_overrides must be a table of row = [\"field=value\", ...]")
    stop = data.get("stop_early", {})
    if not isinstance(stop, dict):
        raise UserError(f"grid {name}: stop_early must be a table of row = env steps (or row = {{task = env steps}})")
    strays = sorted(set(data.get("improvement", [])) - set(agents) - {"*"}) if isinstance(
        data.get("improvement", []), list) else []
    if strays:
        raise UserError(f"grid {name}: improvement names {', '.join(strays)}, not a row of the grid")
    for table, what in ((per_agent, "agent_overrides"), (stop, "stop_early")):
        strays = sorted(set(table) - set(agents))
        if strays:
            raise UserError(f"grid {name}: {what} names {', '.join(strays)}, not a row of the grid; its rows: "
                            f"{', '.join(agents)}")
    overrides = _strings(data.get("overrides", []), "overrides")
    agent_overrides = {a: _strings(v, f"agent_overrides.{a}") for a, v in per_agent.items()}
    for o in (*overrides, *(o for v in agent_overrides.values() for o in v)):
        if o.split("=", 1)[0] in ("n_test", "side_test"):
            raise UserError(f"grid {name}: {o!r}: the test episodes are the grid's, the same for every row; "
                            "write n_test = N in the grid")
    return Preset(name=name, summary=str(data.get("summary", "")), tasks=tasks, agents=agents,
                  seeds=parse_seeds(data.get("seeds", [0])), steps=_per_task(data["steps"], "steps", name, tasks),
                  eval_every=_per_task(data.get("eval_every", {}), "eval_every", name, tasks),
                  n_test=ints["n_test"], demo_episodes=ints["demo_episodes"], overrides=overrides,
                  agent_overrides=agent_overrides, improvement=_pair(data.get("improvement", []), name),
                  until=None if until is None else float(until),
                  stop_early={row: _stops(v, row, name, tasks) for row, v in stop.items()},
                  order=order)


def _pair(value: Any, name: str) -> tuple[str, ...]:
    pair = _strings(value, "improvement")
    if pair and len(pair) != 2:
        raise UserError(f"grid {name}: improvement names two agents X, Y, got {list(pair)}")
    return pair


def load_grid(path: Path) -> Preset:
    """The grid in a TOML file, named by its stem."""
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"--grid {path}: cannot read it ({why(e)})") from None
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"--grid {path} is not valid TOML: {e}") from None
    return make_grid(path.stem, data)


PRESETS: dict[str, Preset] = {p.stem: load_grid(p) for p in sorted(GRIDS.glob("*.toml"))}
