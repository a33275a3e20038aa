"""The search space of `testbed tune`: a TOML file with one table per setting field of the run or the agent.

    [lr_actor]               # a float field: a range, sampled on a log scale
    low = 1e-4
    high = 3e-3
    log = true
    [n_step]                 # an int field: low and high are ints; step (default 1) spaces the values
    low = 1
    high = 5
    [batch_size]             # any field: a list of choices
    choices = [256, 512, 1024]

Every value a trial could draw is checked the way a run checks it (the range ends and every choice are
resolved as `field=value`), so a space that would fail mid-study is refused before the first trial.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from experiments.rows import AIDS, PROTOCOL_FIELDS
from testbed.config import field_types
from testbed.errors import UserError

KEYS = ("low", "high", "log", "step", "choices")
FIXED = (*PROTOCOL_FIELDS, *AIDS, "n_workers", "torch_threads", "device")
"""fields a study holds the same for every trial: the evaluation, the task's start states, where it runs"""


@dataclass(frozen=True)
class Dist:
    """One field's distribution: a range [low, high] (int or float, optionally log-spaced) or choices."""

    name: str
    kind: str
    """int, float or choice"""
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: int | None = None
    choices: tuple[Any, ...] = ()

    def suggest(self, trial: Any) -> Any:
        """The value an Optuna trial draws."""
        if self.kind == "choice":
            return trial.suggest_categorical(self.name, list(self.choices))
        if self.kind == "int":
            return trial.suggest_int(self.name, int(self.low), int(self.high), step=self.step or 1, log=self.log)
        return trial.suggest_float(self.name, self.low, self.high, log=self.log)

    def samples(self) -> list[Any]:
        """The values that bound what it can draw: the range ends, or every choice."""
        return list(self.choices) if self.kind == "choice" else [self.low, self.high]


def load_space(path: Path, declared: dict[str, type]) -> list[Dist]:
    """The distributions of a space file, checked against the fields `declared` (name -> type). UserError
    naming the file and the table for an unknown field, an empty range, a wrong type or a stray key."""
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"--space {path}: no such file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"--space {path} is not valid TOML: {e}") from None
    if not data:
        raise UserError(f"--space {path} names no setting; give one table per field, e.g. [lr_actor] low = 1e-4 "
                        "high = 1e-2 log = true")
    return [_dist(path, name, table, declared) for name, table in data.items()]


def _dist(path: Path, name: str, table: Any, declared: dict[str, type]) -> Dist:
    where = f"--space {path}: [{name}]"
    if name not in declared:
        raise UserError(f"{where} is not a setting of this run; valid: {', '.join(sorted(declared))}")
    if name in FIXED:
        raise UserError(f"{where}: {name} is held the same for every trial (the evaluation, the start states "
                        "or where it runs); give it as a fixed field=value instead")
    if not isinstance(table, dict):
        raise UserError(f"{where} must be a table: low and high, or choices")
    stray = sorted(set(table) - set(KEYS))
    if stray:
        raise UserError(f"{where} has unknown keys {', '.join(stray)}; valid: {', '.join(KEYS)}")
    kind = declared[name]
    if "choices" in table:
        return _choices(where, name, table, kind)
    if "low" not in table or "high" not in table:
        raise UserError(f"{where} needs low and high, or choices")
    if kind not in (int, float):
        raise UserError(f"{where}: {name} is a {kind.__name__} setting; give it choices, not a range")
    low, high, log, step = table["low"], table["high"], table.get("log", False), table.get("step")
    number = (int,) if kind is int else (int, float)
    if any(isinstance(v, bool) or not isinstance(v, number) for v in (low, high)):
        article = "an" if kind is int else "a"
        raise UserError(f"{where}: {name} is {article} {kind.__name__} setting; low and high must be {kind.__name__}s, "
                        f"got {low!r} and {high!r}")
    if not low < high:
        raise UserError(f"{where}: the range is empty (low {low} must be below high {high})")
    if not isinstance(log, bool):
        raise UserError(f"{where}: log must be true or false, got {log!r}")
    if log and low <= 0:
        raise UserError(f"{where}: a log range needs low > 0, got {low}")
    if step is not None and (kind is not int or isinstance(step, bool) or not isinstance(step, int) or step < 1
                             or log):
        raise UserError(f"{where}: step is for int ranges without log, an int >= 1; got {step!r}")
    return Dist(name, kind.__name__, low, high, log, step)


def _choices(where: str, name: str, table: dict[str, Any], kind: type) -> Dist:
    choices = table["choices"]
    if set(table) != {"choices"}:
        raise UserError(f"{where}: choices go alone, without {', '.join(sorted(set(table) - {'choices'}))}")
    if not isinstance(choices, list) or not choices:
        raise UserError(f"{where}: choices must be a list of at least one value, got {choices!r}")
    if len(set(map(repr, choices))) != len(choices):
        raise UserError(f"{where}: choices repeat a value: {choices!r}")
    for c in choices:
        fits = isinstance(c, kind) and not (kind is not bool and isinstance(c, bool))
        if not (fits or (kind is float and isinstance(c, int) and not isinstance(c, bool))):
            raise UserError(f"{where}: {name} is a {kind.__name__} setting; choice {c!r} is not")
    return Dist(name, "choice", choices=tuple(choices))


def declared_fields(*classes: type) -> dict[str, type]:
    """name -> type (int, float, bool or str: the configs declare no other) of every field of the classes;
    a name two classes declare takes the first's, as `field=value` does."""
    out: dict[str, type] = {}
    for cls in classes:
        for name, kind in field_types(cls).items():
            out.setdefault(name, kind)
    return out


def check_values(dists: list[Dist], task: str, agent: str, seed: int, fixed: list[str], budget: Any,
                 path: Path) -> None:
    """Every value the space can draw passes the run's own checks with the study's fixed fields (the range
    ends, every choice), before the first trial: a UserError naming the table and the value if not."""
    from testbed.loop import resolve
    from testbed.settings import as_overrides

    for d in dists:
        for value in d.samples():
            try:
                resolve(task, agent, seed, [*fixed, *as_overrides({d.name: value})], budget, Path("unused"))
            except UserError as e:
                raise UserError(f"--space {path}: [{d.name}] {value!r}: {e}") from None
