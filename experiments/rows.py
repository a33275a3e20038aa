"""The rows of a comparison: an agent, the settings set it runs with, the aids in its name, and what it
starts from. A grid names its rows in one string each:

    ddpg_her                    the agent with its default set (`tuned` where it ships one)
    ddpg_her@baselines          ... with a named set of agents/settings/<agent>.toml
    ddpg_her@study/best.toml    ... with the one set of a settings file of your own (`testbed tune` writes one;
                                FILE.toml:NAME picks a set of a file that holds several)
    ddpg_her@tuned+grasp_starts=0.5     ... and fields of its own (training aids belong here, in the name)
    bc>ddpg_her@finetune        bc trained first on the grid's demos, then ddpg_her from its policy

A run's metrics may hold more than one test policy (mpc_value tests its plans and its actor): such a row
is reported as one row per policy (`views`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from testbed import settings as settings_mod
from testbed.errors import UserError
from testbed.registry import get_agent

PROTOCOL_FIELDS = ("n_test", "side_test")
"""fields the grid sets for every row alike (the evaluation); no row may set them"""
AIDS = {"grasp_starts": 0.0, "demo_resets": 0.0}
"""fields that change the task's training start states, and their plain value: every row runs with the plain
value unless its name gives another"""
FIELD = re.compile(r"^[a-z_][a-z0-9_]*=[^+>@\s]+$")


@dataclass(frozen=True)
class Row:
    """One row of a grid, parsed from its name (see the module docstring)."""

    name: str
    agent: str
    settings: str | None = None
    """the named settings set; None: the agent's default"""
    overrides: tuple[str, ...] = ()
    """the row's own `field=value` settings, after its set's"""
    pretrain: Row | None = None
    """a row trained first on the same task and seed; this one starts from its policy (--init-from)"""

    @property
    def family(self) -> str:
        """The agent's family; imitation pretraining followed by RL fine-tuning is RL with demonstrations."""
        return "rl+demos" if self.pretrain is not None else get_agent(self.agent).family

    @property
    def slug(self) -> str:
        """The row's name as a folder name: > becomes `_then_`, + becomes `_with_`, and the / and : of a
        settings file's path become `_`."""
        return self.name.replace(">", "_then_").replace("+", "_with_").replace("/", "_").replace(":", "_")

    def own_overrides(self) -> list[str]:
        """The set choice and the row's own fields, as the train command line takes them."""
        return ([f"settings={self.settings}"] if self.settings is not None else []) + list(self.overrides)


def parse_row(text: str) -> Row:
    """A Row from its name; a bad form, an unknown agent or set, or a protocol field: UserError."""
    text = text.strip()
    parts = text.split(">")
    if len(parts) > 2 or not all(parts):
        raise UserError(f"row {text!r}: write AGENT[@SET][+field=value...], or PRE>AGENT[@SET]... for a row that "
                        "starts from another's policy (e.g. bc>ddpg_her@finetune)")
    pretrain = _single(parts[0], text) if len(parts) == 2 else None
    row = _single(parts[-1], text)
    if pretrain is not None and pretrain.agent != "bc":
        raise UserError(f"row {text!r}: a row starts from a bc policy only (bc>AGENT), not from {pretrain.agent!r}")
    return Row(text, row.agent, row.settings, row.overrides, pretrain)


def _single(text: str, whole: str) -> Row:
    head, *fields = text.split("+")
    agent, _, chosen = head.partition("@")
    spec = get_agent(agent)
    if ".toml" in chosen:  # a settings file of the study's own (as `testbed tune` writes): FILE.toml[:NAME]
        try:
            settings_mod.locate(spec.settings_file, chosen)
        except UserError as e:
            raise UserError(f"row {whole!r}: {e}") from None
    elif "@" in head and chosen not in settings_mod.names(spec.settings_file):
        raise UserError(f"row {whole!r}: agent {agent!r} has no settings set {chosen!r}; its sets: "
                        f"{', '.join(settings_mod.names(spec.settings_file))}")
    for f in fields:
        if not FIELD.match(f):
            raise UserError(f"row {whole!r}: {f!r} is not field=value (e.g. ddpg_her+n_step=3)")
        if f.split("=", 1)[0] in PROTOCOL_FIELDS:
            raise UserError(f"row {whole!r}: {f.split('=', 1)[0]} is the grid's, the same for every row "
                            "(n_test = N in the grid file)")
    return Row(text, agent, chosen if "@" in head else None, tuple(fields))


@dataclass(frozen=True)
class View:
    """One test policy of a row as the report shows it: its label, the metrics column of its test success,
    and its family."""

    label: str
    column: str
    family: str


SIDE_TESTS = {"plan": ("test_success_actor", "actor", "model-free"),
              "actor": ("test_success_plan", "plans", "model-based")}
"""mpc_value's test_policy -> (the column of the other policy's test, its label, its family)"""


def views(row: Row, config: dict[str, Any] | None) -> list[View]:
    """The test policies a row's runs report: one, or (mpc_value) its plans and its actor as two rows, named
    by the planning cost's shaping. config is one of its runs' config.json (None: not run yet)."""
    agent_cfg = (config or {}).get("agent_config", {})
    policy = agent_cfg.get("test_policy")
    if policy not in SIDE_TESTS or not agent_cfg.get("side_test"):
        return [View(row.name, "test_success_rate", row.family)]
    column, other, family = SIDE_TESTS[policy]
    shaping = agent_cfg.get("shaping", "none")
    main = ("plans", "model-based") if policy == "plan" else ("actor", "model-free")
    label = f"{row.name} [{{}}; {shaping}-shaped plans]"
    out = [View(label.format(main[0]), "test_success_rate", main[1]), View(label.format(other), column, family)]
    return sorted(out, key=lambda v: v.label)


def protocol_overrides(row: Row, n_test: int, fields: set[str]) -> list[str]:
    """What the grid sets for this row after everything else: the test episodes, mpc_value's side test of
    the same size, and the plain start states unless the row's own name sets an aid. `fields` are the names
    the row's configs declare."""
    own = {o.split("=", 1)[0] for o in row.overrides}
    out = [f"n_test={n_test}"] + ([f"side_test={n_test}"] if "side_test" in fields else [])
    return out + [f"{k}={v}" for k, v in AIDS.items() if k in fields and k not in own]
