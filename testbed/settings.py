"""Tuned settings shipped as data, per agent and task, as rl-zoo ships its hyper-parameter files.

An agent's file (`AgentSpec.settings_file`, TOML) holds named sets of settings; each set maps task
patterns (fnmatch: "FetchPush", "Fetch*", "*") to `field = value` pairs of the run's and the agent's
configs. Patterns apply in file order, so a later, narrower table wins over an earlier one:

    [baselines]              # a set with nothing in it: the config defaults as they stand
    [tuned."Fetch*"]
    n_test = 20
    [tuned.FetchPush]
    batch_size = 1024
    planner.population = 64  # a part's field (testbed.config.Part): planner.population=64

`settings=NAME` on the command line picks a set (default `tuned`; `defaults` applies none);
`settings=FILE.toml` the one set of a file of the same form (as `testbed tune` writes), and
`settings=FILE.toml:NAME` a set of it. The command line's own `field=value` overrides win over every set.
"""

from __future__ import annotations

import tomllib
from fnmatch import fnmatchcase
from pathlib import Path
from typing import Any

from testbed.errors import UserError

DEFAULT = "tuned"
"""The set a run uses unless `settings=NAME` says otherwise."""
NONE = "defaults"
"""The set every agent has: no settings applied, the config classes' defaults."""


def load(path: Path | None) -> dict[str, dict[str, dict[str, Any]]]:
    """set name -> task pattern -> {field: value}; {} when the agent ships no file."""
    if path is None or not path.exists():
        return {}
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"settings file {path} is malformed: {e}") from None
    for name, patterns in data.items():
        if not isinstance(patterns, dict) or not all(isinstance(v, dict) for v in patterns.values()):
            raise UserError(f"settings file {path}: [{name}] must hold tables of task patterns")
    return data


def names(path: Path | None) -> list[str]:
    """The set names an agent accepts."""
    return [NONE, *[n for n in load(path) if n != NONE]]


def locate(own: Path | None, choice: str) -> tuple[Path | None, str]:
    """The file and the set a `settings=` choice names: NAME (a set of the agent's own file `own`),
    FILE.toml (the file's one set) or FILE.toml:NAME. A missing file, or FILE.toml of several sets: UserError."""
    stem, dot, name = choice.partition(".toml")
    if not dot or (name and not name.startswith(":")):
        return own, choice
    path, name = Path(stem + dot), name.removeprefix(":")
    if not path.is_file():
        raise UserError(f"settings={choice}: no settings file {path}")
    sets = load(path)
    if not name:
        if len(sets) != 1:
            raise UserError(f"settings={choice}: {path} holds {len(sets)} sets ({', '.join(sets) or 'none'}); "
                            f"name one as settings={path}:NAME")
        name = next(iter(sets))
    if name not in sets:
        raise UserError(f"settings={choice}: {path} has no set {name!r}; its sets: {', '.join(sets)}")
    return path, name


def pick(path: Path | None, task: str, name: str = DEFAULT) -> dict[str, Any]:
    """The fields set `name` gives on `task`, later patterns over earlier ones; `name` may name a file
    (locate). Unknown set: UserError (except `tuned`, which an agent without tuned settings simply lacks)."""
    path, name = locate(path, name)
    sets = load(path)
    if name == NONE or (name == DEFAULT and name not in sets):
        return {}
    if name not in sets:
        raise UserError(f"unknown settings {name!r}; valid: {', '.join(names(path))}")
    out: dict[str, Any] = {}
    for pattern, values in sets[name].items():
        if fnmatchcase(task, pattern):
            out.update(flat(values))
    return out


def flat(values: dict[str, Any]) -> dict[str, Any]:
    """A part's table as dotted fields: {"planner": {"population": 64}} -> {"planner.population": 64}."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, dict):
            out.update({f"{key}.{k}": v for k, v in value.items()})
        else:
            out[key] = value
    return out


def as_overrides(values: dict[str, Any]) -> list[str]:
    """{field: value} as the command line's `field=value` strings."""
    return [f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in values.items()]


def split_choice(overrides: list[str]) -> tuple[str, list[str]]:
    """Take `settings=NAME` out of a list of overrides: (NAME or the default, the rest)."""
    chosen = [o for o in overrides if o.startswith("settings=")]
    rest = [o for o in overrides if not o.startswith("settings=")]
    return (chosen[-1].split("=", 1)[1] if chosen else DEFAULT), rest
