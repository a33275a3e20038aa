"""Frozen-dataclass configs: declared ranges, CLI `field=value` overrides, validation, and JSON round trips.

A config is a `@config_class`: a frozen dataclass whose number and choice fields declare what they accept
where they are declared, `n_batches: Annotated[int, between(1, 100_000)] = 40`, checked for every instance
before the class's own `__post_init__` (which keeps only what relates fields to one another) and shown by
`testbed agents --settings`. Sizes declare a ceiling: past it a run takes the machine down (memory without
end, a segfault at 100,000 threads) before any error would say why.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import math
import textwrap
import typing
from dataclasses import dataclass
from typing import Any

from testbed.errors import UserError


@dataclass(frozen=True)
class Range:
    """A number field's valid values: from lo to hi (None: unbounded), either end open or closed."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def holds(self, value: float) -> bool:
        """Whether value lies inside (never for NaN or an infinity)."""
        if not math.isfinite(value):
            return False
        low = self.lo is None or (value > self.lo if self.lo_open else value >= self.lo)
        return low and (self.hi is None or (value < self.hi if self.hi_open else value <= self.hi))

    def __str__(self) -> str:
        if self.lo is not None and self.hi is not None:
            return f"{'(' if self.lo_open else '['}{_num(self.lo)}, {_num(self.hi)}{')' if self.hi_open else ']'}"
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {_num(self.lo)}"
        return f"{'<' if self.hi_open else '<='} {_num(self.hi)}" if self.hi is not None else "any number"


@dataclass(frozen=True)
class OneOf:
    """A text field's valid values."""

    options: tuple[str, ...]

    def holds(self, value: str) -> bool:
        return value in self.options

    def __str__(self) -> str:
        return ", ".join(self.options)


class Part:
    """A field holding the settings of one part of an agent (its planner, its world model): {field: value}
    for the part's own config class, given on the command line as `PREFIX.FIELD=VALUE` (`planner.elites=20`)
    and in a settings file as a table. The class is `choices[cfg.<by>]` (the part another field names) or
    the only one of `choices`; `defaults` are this agent's values for the part's fields, applied where the
    chosen class has the field, under what the run gives."""

    def __init__(self, prefix: str, choices: dict[str, type], by: str | None = None, **defaults: Any) -> None:
        self.prefix, self.choices, self.by, self.defaults = prefix, choices, by, defaults

    def chosen(self, cfg: Any) -> tuple[str, type]:
        """(name, config class) of the part cfg holds."""
        name = getattr(cfg, self.by) if self.by else next(iter(self.choices))
        return name, self.choices[name]

    def build(self, cfg: Any, given: dict[str, Any]) -> Any:
        """The part's config: its class's defaults, this agent's, then `given`; ValueError naming PREFIX.FIELD."""
        name, cls = self.chosen(cfg)
        own = field_types(cls)
        unknown = sorted(set(given) - set(own))
        if unknown:
            raise ValueError(f"{self.prefix} {name} has no setting {', '.join(unknown)}; its settings: "
                             f"{', '.join(own)}")
        values = {k: v for k, v in self.defaults.items() if k in own} | given
        try:
            return cls(**values)
        except (ValueError, TypeError) as e:
            raise ValueError(f"{self.prefix}.{e}") from None

    def fields(self) -> dict[str, Any]:
        """Every field any choice declares, with its type (a command line value is typed by it)."""
        out: dict[str, Any] = {}
        for cls in self.choices.values():
            out = field_types(cls) | out
        return out

    def __str__(self) -> str:
        return f"{self.prefix}.FIELD=VALUE"


Rule = Range | OneOf | Part


def between(lo: float, hi: float) -> Range:
    """lo <= value <= hi."""
    return Range(lo, hi)


def at_least(lo: float, most: float | None = None) -> Range:
    """lo <= value (<= most: a size's ceiling)."""
    return Range(lo, most)


def above(lo: float, most: float | None = None) -> Range:
    """lo < value (<= most)."""
    return Range(lo, most, lo_open=True)


def below(lo: float, hi: float) -> Range:
    """lo <= value < hi."""
    return Range(lo, hi, hi_open=True)


def one_of(*options: str) -> OneOf:
    return OneOf(tuple(options))


FRACTION = Range(0.0, 1.0)
"""[0, 1]: a probability or a share"""
STEP_SIZE = Range(0.0, 1.0, lo_open=True)
"""(0, 1]: a learning rate, which every optimiser here takes"""
UNITS = Range(1, 16_384)
"""units per hidden layer of a network (64 layers of 16,384 float32 units hold ~69 GB of weights)"""
LAYERS = Range(1, 64)
"""hidden layers of a network"""


def _num(x: float) -> str:
    return f"{int(x):,}" if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


@functools.cache
def declared(cls: type) -> dict[str, Rule]:
    """The Range or OneOf each field of a dataclass declares (a subclass that only gives a field a new
    default keeps its base's rule)."""
    rules: dict[str, Rule] = {}
    for klass in reversed([k for k in cls.__mro__ if dataclasses.is_dataclass(k)]):
        for name, hint in typing.get_type_hints(klass, include_extras=True).items():
            found = [m for m in getattr(hint, "__metadata__", ()) if isinstance(m, Range | OneOf | Part)]
            if found:
                rules[name] = found[0]
    return rules


def check_declared(cfg: Any) -> None:
    """ValueError naming the first field of cfg outside its declared Range or OneOf, or a part (Part) whose
    settings its own config refuses."""
    for name, rule in declared(type(cfg)).items():
        value = getattr(cfg, name)
        if isinstance(rule, Part):
            if not isinstance(value, dict):
                raise ValueError(f"{name} is given setting by setting, as {rule}; got {value!r}")
            rule.build(cfg, value)
            continue
        if isinstance(rule, Range) and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise ValueError(f"{name} must be a number in {rule}, got {value!r}")
        if isinstance(rule, OneOf) and not isinstance(value, str):
            raise ValueError(f"{name} must be one of {rule}, got {value!r}")
        if not rule.holds(value):
            shown = _num(value) if isinstance(value, int | float) and math.isfinite(value) else repr(value)
            if isinstance(rule, OneOf):
                raise ValueError(f"{name} must be one of {rule}, got {shown}")
            finite = "a finite number " if isinstance(value, float) and not math.isfinite(value) else ""
            where = "in " if rule.lo is not None and rule.hi is not None else ""
            raise ValueError(f"{name} must be {finite}{where}{rule}, got {shown}")


def part(cfg: Any, name: str) -> Any:
    """The built config of cfg's Part field `name` (e.g. the planner's ICEMConfig)."""
    rule = declared(type(cfg))[name]
    assert isinstance(rule, Part), f"{name} is not a part"
    return rule.build(cfg, getattr(cfg, name))


def parts(cls: type) -> dict[str, tuple[str, Part]]:
    """prefix -> (field name, Part) of every Part field of cls."""
    return {r.prefix: (name, r) for name, r in declared(cls).items() if isinstance(r, Part)}


def config_class(cls: type) -> type:
    """@dataclass(frozen=True) whose instances check every declared rule (check_declared) once, then run the
    relations between fields: the `__post_init__` each class of the config's MRO defines itself, base first
    (a subclass's does not call its base's)."""
    own = cls.__dict__.get("__post_init__")
    if own is not None:
        cls._relations = own  # type: ignore[attr-defined]

    def __post_init__(self: Any) -> None:
        check_declared(self)
        for klass in reversed(type(self).__mro__):
            relations = klass.__dict__.get("_relations")
            if relations is not None:
                relations(self)

    cls.__post_init__ = __post_init__  # type: ignore[attr-defined]
    return dataclass(frozen=True)(cls)


def _coerce(text: str, kind: Any, name: str) -> Any:
    kind = typing.get_origin(kind) or kind
    try:
        if kind is bool:
            if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return text.lower() in ("true", "1", "yes")
        if kind is int:
            return int(float(text)) if float(text).is_integer() else int(text)
        if kind is float:
            return float(text)
        return text
    except ValueError:
        kind_name = getattr(kind, "__name__", str(kind))
        raise UserError(f"override {name}={text!r}: expected {'an' if kind_name[0] in 'aeiou' else 'a'} "
                        f"{kind_name}") from None


def field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def build(cls: type, values: dict[str, Any], what: str) -> Any:
    """cls(**values), turning a validation error (an unknown field, a value of the wrong type, one outside
    its declared rule, or a relation between fields broken) into a UserError that names `what`."""
    types = field_types(cls)
    unknown = sorted(set(values) - set(types))
    if unknown:
        raise UserError(f"bad {what} setting: unknown field{'s' * (len(unknown) > 1)} {', '.join(unknown)}; valid: "
                        f"{', '.join(types)}")
    for name, value in values.items():
        kind = typing.get_origin(types.get(name)) or types.get(name)
        if kind is not None and kind in (int, float, bool, str) and not isinstance(value, kind) and \
                not (kind is float and isinstance(value, int) and not isinstance(value, bool)):
            article = "an" if kind is int else "a"
            raise UserError(f"bad {what} setting: {name} must be {article} {kind.__name__}, got {value!r}")
    try:
        return cls(**values)
    except (ValueError, TypeError) as e:
        raise UserError(f"bad {what} setting: {e}") from None


def check_seed(seed: int) -> int:
    """A seed numpy and torch both take: in [0, 2**32); else a UserError."""
    if not 0 <= seed < 2**32:
        raise UserError(f"--seed must be in [0, 2**32), got {seed}")
    return seed


def split_overrides(pairs: list[str], classes: dict[str, type]) -> dict[str, dict[str, Any]]:
    """Parse `field=value` strings and route each to the config class that declares the field.

    classes maps a label to a dataclass; returns label -> {field: typed value}.
    """
    out: dict[str, dict[str, Any]] = {label: {} for label in classes}
    for pair in pairs:
        if "=" not in pair:
            raise UserError(f"override {pair!r} is not of the form field=value")
        name, text = pair.split("=", 1)
        for label, cls in classes.items():
            types = field_types(cls)
            if name in types:
                out[label][name] = _coerce(text, types[name], name)
                break
            prefix, dot, sub = name.partition(".")
            found = parts(cls).get(prefix) if dot else None
            if found is not None:
                field, rule = found
                sub_types = rule.fields()
                if sub not in sub_types:
                    raise UserError(f"unknown setting {name!r}; {prefix} settings: {', '.join(sorted(sub_types))}")
                out[label].setdefault(field, {})[sub] = _coerce(text, sub_types[sub], name)
                break
        else:
            valid = sorted({f for cls in classes.values() for f in field_types(cls)})
            raise UserError(f"unknown setting {name!r}; valid settings: {', '.join(valid)}")
    return out


def upgraded(cls: type, values: dict[str, Any]) -> dict[str, Any]:
    """Stored settings of cls from an older run folder, in today's form: a part held as one string
    "population=64,horizon=5" (before parts were tables) becomes the table it meant. Other values as given."""
    out = dict(values)
    for prefix, (field, _) in parts(cls).items():
        held = out.get(field)
        if isinstance(held, str):
            pairs = [f"{prefix}.{pair.strip()}" for pair in held.split(",") if pair.strip()]
            out[field] = split_overrides(pairs, {"it": cls})["it"].get(field, {})
    return out


def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of a dataclass (and of its dataclass bases)."""
    docs: dict[str, str] = {}
    for klass in reversed([k for k in cls.__mro__ if dataclasses.is_dataclass(k)]):
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        for field, doc in zip(body, body[1:]):
            if isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name) and \
                    isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant):
                docs[field.target.id] = " ".join(str(doc.value.value).split())
    return docs


def setting_rows(cfg: Any) -> list[tuple[str, Any, str, str]]:
    """(name, value, what is valid, docstring) of every field of cfg, a part's fields (Part) as PREFIX.FIELD
    rows with the values the part is built with."""
    rows = []
    docs, rules = field_docs(type(cfg)), declared(type(cfg))
    for f in dataclasses.fields(cfg):
        rule, value = rules.get(f.name), getattr(cfg, f.name)
        if isinstance(rule, Part):
            name, _ = rule.chosen(cfg)
            rows += [(f"{rule.prefix}.{sub}", v, valid, f"({rule.prefix} {name}) {doc}")
                     for sub, v, valid, doc in setting_rows(rule.build(cfg, value))]
            continue
        valid = str(rule) if rule is not None else "true, false" if isinstance(value, bool) else "text"
        rows.append((f.name, value, valid, docs.get(f.name, "")))
    return rows


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)
