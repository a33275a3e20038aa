"""Frozen-dataclass configs: CLI `field=value` overrides, validation, and JSON round trips."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import math
import textwrap
import typing
from typing import Any

from testbed.errors import UserError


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
        raise UserError(f"override {name}={text!r}: expected a {getattr(kind, '__name__', kind)}") from None


def field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def is_learning_rate(name: str) -> bool:
    """lr, lr_actor, bc_lr, policy_lr, ...: a step size, which every optimiser here takes in (0, 1]."""
    return name == "lr" or name.startswith("lr_") or name.endswith("_lr")


def build(cls: type, values: dict[str, Any], what: str) -> Any:
    """cls(**values), turning a validation error into a UserError that names `what`. Every float field must
    be finite (a NaN passes every < and > check) and every learning rate (is_learning_rate) in (0, 1]."""
    types = field_types(cls)
    unknown = sorted(set(values) - set(types))
    if unknown:
        raise UserError(f"bad {what} setting: unknown field{'s' * (len(unknown) > 1)} {', '.join(unknown)}; valid: "
                        f"{', '.join(types)}")
    for name, value in values.items():
        kind = typing.get_origin(types.get(name)) or types.get(name)
        if kind is float and isinstance(value, int | float) and not math.isfinite(value):
            raise UserError(f"bad {what} setting: {name} must be a finite number, got {value}")
        if kind is float and is_learning_rate(name) and isinstance(value, int | float) and not 0 < value <= 1:
            raise UserError(f"bad {what} setting: {name} is a learning rate, in (0, 1]; got {value}")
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


def require_positive(cfg: Any, *names: str) -> None:
    """Raise ValueError naming the first of cfg's integer fields `names` that is below 1."""
    for name in names:
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1")


def require_at_most(cfg: Any, **limits: int) -> None:
    """Raise ValueError naming the first of cfg's fields above its limit: sizes past these take the machine
    down (memory without end, a segfault at 100,000 threads) before any error would say why."""
    for name, limit in limits.items():
        if getattr(cfg, name) > limit:
            raise ValueError(f"{name} must be <= {limit:,}, got {getattr(cfg, name):,}")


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
        else:
            valid = sorted({f for cls in classes.values() for f in field_types(cls)})
            raise UserError(f"unknown setting {name!r}; valid settings: {', '.join(valid)}")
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


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)
