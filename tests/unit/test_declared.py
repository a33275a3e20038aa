"""Every setting declares what it accepts, and every value outside that is one line (testbed/config.py).

The walk: for every field of every agent, run setting, planner and world model, values just outside its
declared rule are refused by name. The property test: random fields with random values, alone and together,
given to `train`'s resolution and to `compare --dry-run`, either make a run (and an agent that fits the
machine) or one UserError line; nothing else (no traceback, no other exception).
"""

from __future__ import annotations

import dataclasses
import io
import math
import typing
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from testbed.config import OneOf, Part, Range, between, build, config_class, declared, field_types
from testbed.errors import UserError
from testbed.loop import TrainConfig, check_memory, make_agent, resolve
from testbed.registry import AGENTS, load_plugins
from testbed.tasks import get_task
from testbed.types import Budget

load_plugins()

from agents.pilco import PilcoConfig  # noqa: E402
from planners import PLANNERS  # noqa: E402
from world_models.cost import CostConfig  # noqa: E402
from world_models.registry import MODELS  # noqa: E402

AGENT_NAMES = sorted(AGENTS)
PARTS = {f"planner {n}": cls for n, (cls, _) in PLANNERS.items()} | \
    {f"model {n}": spec.config_cls for n, spec in MODELS.items()} | {"cost": CostConfig, "train": TrainConfig}


def task_of(agent: str) -> str:
    return "dmc:cartpole-balance" if agent == "pilco" else "FetchReach"


def needs(agent: str) -> list[str]:
    return ["demos=x"] if AGENTS[agent].takes_demos else []


def outside(rule: Range | OneOf, kind: type) -> list[str]:
    """Texts of values just outside `rule` for a field of type `kind` (as a command line gives them)."""
    if isinstance(rule, OneOf):
        return ["nonesuch", rule.options[0].upper() + "x"]
    step = 1 if kind is int else 0.5
    texts = []
    if rule.lo is not None:
        texts.append(str(rule.lo if rule.lo_open else rule.lo - step))
    if rule.hi is not None:
        texts.append(str(rule.hi if rule.hi_open else (rule.hi + step if kind is int else rule.hi * 1.5 + 0.5)))
    if kind is float:
        texts += ["nan", "inf"]
    return [str(int(float(t))) if kind is int else t for t in texts]


def fields_of(cls: type) -> list[tuple[str, type, Range | OneOf]]:
    """(name, type, rule) of every declared field, a part's (Part) as PREFIX.FIELD of its default choice."""
    types, out = field_types(cls), []
    for name, rule in declared(cls).items():
        if isinstance(rule, Part):
            default = {f.name: f.default for f in dataclasses.fields(cls)}
            sub = rule.choices[default[rule.by]] if rule.by else next(iter(rule.choices.values()))
            out += [(f"{rule.prefix}.{n}", k, r) for n, k, r in fields_of(sub)]
        else:
            out.append((name, typing.get_origin(types[name]) or types[name], rule))
    return out


CLASSES = [(f"agent {a}", AGENTS[a].config_cls) for a in AGENT_NAMES] + list(PARTS.items())


@pytest.mark.parametrize("label, cls", CLASSES)
def test_every_number_declares_its_range(label, cls):
    rules, types = declared(cls), field_types(cls)
    for f in dataclasses.fields(cls):
        kind = typing.get_origin(types[f.name]) or types[f.name]
        if kind in (int, float):
            assert isinstance(rules.get(f.name), Range), f"{label}: {f.name} declares no range"
            assert rules[f.name].holds(f.default), f"{label}: {f.name}'s default {f.default} is outside {rules[f.name]}"
        if isinstance(rules.get(f.name), OneOf):
            assert f.default in rules[f.name].options, f"{label}: {f.name}'s default is not among its choices"


def test_sizes_declare_a_ceiling():
    """Fields whose size the machine pays for (memory, threads, processes) are bounded above."""
    sizes = ("hidden", "layers", "batch_size", "buffer_size", "n_envs", "n_workers", "torch_threads", "population",
             "members", "particles", "horizon", "n_test", "n_critics", "workers")
    for cls in [AGENTS[a].config_cls for a in AGENT_NAMES] + list(PARTS.values()):
        for name, _, rule in fields_of(cls):
            if name in sizes:
                assert isinstance(rule, Range) and rule.hi is not None, f"{cls.__name__}.{name} has no ceiling"


GiB = 2**30


@pytest.mark.parametrize("agent", [a for a in AGENT_NAMES if a != "pilco"])
def test_every_agent_estimates_its_memory_and_sizes_at_their_ceilings_are_refused(agent, tmp_path):
    """Each size is bounded alone; together they are bounded by the estimate (agents/memory.py), checked
    against the machine before anything is built. The shipped settings fit in 1 GiB on every task."""
    spec = AGENTS[agent]
    assert spec.memory is not None
    for task in ("FetchReach", "FetchPush", "HandManipulateBlockRotateZ"):
        run = resolve(task, agent, 0, needs(agent), Budget(epochs=1), tmp_path)
        check_memory(run, available=1 * GiB)
    sizes = {"hidden": 16_384, "layers": 64, "population": 100_000, "particles": 1_000, "batch_size": 1_000_000}
    big = [f"{k}={v}" for k, v in sizes.items() if k in field_types(spec.config_cls)]
    if "planner_settings" in field_types(spec.config_cls):
        big.append("planner.population=100000")
    if agent == "mpc_mlp":
        big += ["model.hidden=16384", "model.layers=64"]
    if agent in ("mpc_ensemble", "mpc_value"):
        big += ["model.hidden=4096", "model.layers=64", "model.members=64"]
    run = resolve("FetchPush", agent, 0, [*needs(agent), *big], Budget(epochs=1), tmp_path)
    if agent == "mpc_oracle":  # plans on the simulator: at its ceilings, slow but small (0.2 GiB)
        check_memory(run, available=1 * GiB)
        return
    with pytest.raises(UserError, match="GiB available"):
        check_memory(run, available=24 * GiB)


def test_pilco_estimates_its_moment_matching_and_gp_sizes_at_their_ceilings_are_refused(tmp_path):
    """PILCO holds, per step of its planning horizon, (N, N) matrices for every pair of modelled dims (N the
    GP's points); measured on dmc cart-pole at N = 300 and 600 (the policy gradient's peak above the start:
    0.78 and 2.99 GiB, bench/log/2026-12-24.md), the estimate is 1-1.5x that and grows as N^2."""
    at = {n: AGENTS["pilco"].memory(get_task("dmc:cartpole-swingup"), PilcoConfig(gp_max_points=n), 1)
          for n in (300, 600)}
    assert 0.78 * GiB <= at[300] <= 1.5 * 0.78 * GiB and 2.99 * GiB <= at[600] <= 1.5 * 2.99 * GiB, at
    for task in ("dmc:cartpole-swingup", "FetchReach"):
        check_memory(resolve(task, "pilco", 0, [], Budget(epochs=1), tmp_path), available=2 * GiB)
    for big in ("gp_inducing=0 gp_max_points=10000", "gp_inducing=1000 plan_horizon=1000",
                "n_basis=1000 plan_horizon=1000"):
        run = resolve("dmc:cartpole-swingup", "pilco", 0, big.split(), Budget(epochs=1), tmp_path)
        with pytest.raises(UserError, match="GiB available"):
            check_memory(run, available=24 * GiB)


@pytest.mark.parametrize("agent", AGENT_NAMES)
def test_the_walk_every_agent_field_outside_its_rule_is_one_line(agent, tmp_path):
    cls = AGENTS[agent].config_cls
    tried = 0
    for name, kind, rule in fields_of(TrainConfig) + fields_of(cls):
        for text in outside(rule, kind):
            with pytest.raises(UserError) as e:
                resolve(task_of(agent), agent, 0, [*needs(agent), f"{name}={text}"], Budget(epochs=1), tmp_path)
            message = str(e.value)
            assert name in message and "\n" not in message, (name, text, message)
            tried += 1
    assert tried >= 20
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("label", list(PARTS))
def test_the_walk_planners_models_and_costs(label):
    cls = PARTS[label]
    for name, kind, rule in fields_of(cls):
        for text in outside(rule, kind):
            value = text if kind is str else float(text) if kind is float else int(text)
            with pytest.raises(UserError, match=f"bad {label} setting: {name} must be"):
                build(cls, {name: value}, label)


def test_settings_table_shows_each_range():
    from tests.helpers import cli

    res = cli("agents", "--settings", "ddpg_her")
    assert res.returncode == 0
    line = next(x for x in res.stdout.splitlines() if x.startswith("│ n_batches "))
    assert "[1, 100,000]" in line
    line = next(x for x in res.stdout.splitlines() if x.startswith("│ her "))
    assert "future, final, episode, none" in line


def test_out_of_range_on_the_command_line_is_one_line_exit_2_and_nothing_written(tmp_path):
    from tests.helpers import cli

    for agent, setting in (("ppo", "hidden=1000000"), ("td3_her", "torch_threads=100000"), ("bc", "epochs=-1"),
                           ("mpc_mlp", "planner.population=0")):
        out = tmp_path / agent
        res = cli("train", "--task", "FetchReach", "--agent", agent, "--epochs", "1", "--out", str(out),
                  *needs(agent), setting)
        assert res.returncode == 2, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and setting.split("=")[0] in res.stderr, res.stderr
        assert not out.exists()


# ---- the property test ------------------------------------------------------------------------------------


def value_for(kind: type, rule: Range | OneOf | None) -> st.SearchStrategy:
    """Values of every sort for one field: inside its rule, at and past its ends, and of the wrong type."""
    wild = st.one_of(st.integers(-10**12, 10**12), st.floats(allow_nan=True, allow_infinity=True),
                     st.sampled_from(["", "x", "-1", "1e9", "true", "nan"]))
    if isinstance(rule, OneOf):
        return st.one_of(st.sampled_from(rule.options), st.sampled_from(rule.options), wild)
    if kind is bool:
        return st.one_of(st.booleans(), st.booleans(), wild)
    if isinstance(rule, Range):
        lo = rule.lo if rule.lo is not None else -1e6
        hi = rule.hi if rule.hi is not None else lo + 1e6
        near = st.sampled_from([lo, hi, lo - 1, hi + 1, (lo + hi) / 2])
        inside = st.integers(int(math.ceil(lo)), int(min(hi, lo + 64))) if kind is int else \
            st.floats(lo, min(hi, lo + 10), allow_nan=False)
        return st.one_of(inside, inside, inside, near.map(lambda v: int(v) if kind is int else v), wild)
    return wild


def as_text(value: object) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


@st.composite
def train_calls(draw: st.DrawFn) -> tuple[str, list[str]]:
    agent = draw(st.sampled_from(AGENT_NAMES))
    cls = AGENTS[agent].config_cls
    known = {name: (kind, rule) for name, kind, rule in fields_of(TrainConfig) + fields_of(cls)}
    known |= {name: (bool, None) for name, kind in field_types(cls).items() if kind is bool}
    names = draw(st.lists(st.sampled_from(sorted(known)), min_size=1, max_size=3, unique=True))
    return agent, [f"{n}={as_text(draw(value_for(*known[n])))}" for n in names]


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(call=train_calls())
def test_random_settings_make_a_run_or_one_line(call, tmp_path_factory):
    """What `train` does before its first epoch, in process: resolve, check the memory, build the agent."""
    agent, pairs = call
    run_dir = tmp_path_factory.mktemp("run")
    try:
        run = resolve(task_of(agent), agent, 0, [*needs(agent), *pairs], Budget(epochs=1), run_dir)
        check_memory(run, available=2 * GiB)
        make_agent(run)
        event("a run")
    except UserError as e:
        event("one line")
        assert "\n" not in str(e) and str(e), repr(e)


def mostly(valid: list, invalid: list) -> st.SearchStrategy:
    """A valid value four times in five."""
    return st.one_of(*[st.sampled_from(valid)] * 4, st.sampled_from(invalid))


@st.composite
def grids(draw: st.DrawFn) -> str:
    tasks = draw(st.lists(mostly(["FetchReach", "FetchPush", "HandReach"], ["nonesuch", ""]), min_size=1, max_size=3,
                          unique=True))
    agents = draw(st.lists(mostly(["ddpg", "ddpg_her", "ppo", "ddpg_her@tuned", "td3_her+n_step=3"],
                                  ["x@y", "bc>ddpg_her", "ddpg_her+n_step=0"]), min_size=1, max_size=3, unique=True))
    seeds = draw(mostly(['"0-2"', "[0, 1]", "3"], ['"0-100000000"', '"x"', "[]", "-1", "[0, 0]"]))
    steps = draw(st.one_of(st.integers(1, 10**6), st.integers(1, 10**6), st.integers(-10, 0),
                           st.sampled_from(['"x"', "1e9"])))
    lines = [f"tasks = {tasks!r}".replace("'", '"'), f"agents = {agents!r}".replace("'", '"'), f"seeds = {seeds}",
             f"steps = {steps}"]
    if draw(st.booleans()):
        lines.append(f"n_test = {draw(st.integers(-2, 10**6))}")
    if draw(st.booleans()):
        lines.append(f"overrides = [\"n_envs={draw(st.integers(-2, 2000))}\"]")
    if draw(st.booleans()):
        lines.append(f"eval_every = {draw(st.integers(-2, 10**6))}")
    return "\n".join(lines) + "\n"


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=grids())
def test_random_grids_dry_run_or_one_line(text, tmp_path_factory):
    from rich.console import Console

    from experiments import compare

    path: Path = tmp_path_factory.mktemp("grid") / "g.toml"
    path.write_text(text)
    console = Console(file=io.StringIO(), width=200)
    try:
        compare(preset=None, grid=path, tasks=None, agents=None, seeds="0", steps=None, epochs=None, overrides=[],
                out=path.parent / "out", jobs=2, dry_run=True, console=console)
        event("a dry run")
    except UserError as e:
        event("one line")
        assert "\n" not in str(e) and str(e), repr(e)
    assert not (path.parent / "out").exists()


# ---- parts: the planner's and the world model's own settings, PREFIX.FIELD=VALUE ------------------------


def test_a_part_is_set_field_by_field_over_the_agents_defaults(tmp_path):
    from testbed.config import part
    from testbed.loop import run_from_config

    run = resolve("FetchPush", "mpc_ensemble", 0, ["planner.population=64", "model.members=3", "model.elites=2"],
                  Budget(epochs=1), tmp_path)
    plan, model = part(run.agent_cfg, "planner_settings"), part(run.agent_cfg, "model_settings")
    assert (plan.population, plan.horizon, plan.elites, type(plan).__name__) == (64, 10, 8, "ICEMConfig")
    assert (model.members, model.elites, model.hidden) == (3, 2, 200)
    assert run_from_config(run.config(), tmp_path).agent_cfg == run.agent_cfg  # config.json keeps what was given
    value = part(resolve("FetchPush", "mpc_value", 0, [], Budget(epochs=1), tmp_path).agent_cfg, "planner_settings")
    assert (value.horizon, value.population) == (5, 32)  # mpc_value's own defaults for its planner
    mppi = part(resolve("FetchPush", "mpc_mlp", 0, ["planner=mppi"], Budget(epochs=1), tmp_path).agent_cfg,
                "planner_settings")
    assert (type(mppi).__name__, mppi.population, mppi.horizon) == ("MPPIConfig", 32, 10)  # no elites to take


@pytest.mark.parametrize("given, said", [
    (["planner=mppi", "planner.elites=3"], "planner mppi has no setting elites; its settings: horizon"),
    (["planner.foo=1"], "unknown setting 'planner.foo'; planner settings: alpha, beta"),
    (["planner_settings=elites=3"], "planner_settings is given setting by setting, as planner.FIELD=VALUE"),
    (["planner.population=x"], "override planner.population='x': expected an int"),
    (["model.members=2", "model.elites=3"], "model.elites must be <= members (2), got 3"),
    (["planner=casadi"], "planner casadi needs the mlp model"),
    (["planner=casadi", "model=mlp", "shaping=none"], "planner casadi needs a cost with a gradient"),
])
def test_a_bad_part_setting_is_one_line(given, said, tmp_path):
    with pytest.raises(UserError) as e:
        resolve("FetchPush", "mpc_ensemble", 0, given, Budget(epochs=1), tmp_path)
    assert said in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_a_settings_file_sets_a_part_as_a_table(tmp_path):
    from testbed.config import part

    best = tmp_path / "best.toml"
    best.write_text('[best."Fetch*"]\nplanner.population = 48\n[best.FetchPush.model]\nhidden = 64\n')
    run = resolve("FetchPush", "mpc_mlp", 0, [f"settings={best}"], Budget(epochs=1), tmp_path)
    assert part(run.agent_cfg, "planner_settings").population == 48
    assert part(run.agent_cfg, "model_settings").hidden == 64
    assert set(run.settings_applied) == {"planner.population=48", "model.hidden=64"}


def test_a_run_folder_from_before_parts_were_tables_loads(tmp_path):
    """Older config.json files held a part as one string ("population=8,horizon=5"): read as the table it means."""
    from testbed.loop import run_from_config

    config = resolve("FetchPush", "mpc_mlp", 0, ["planner.population=8", "model.hidden=16"], Budget(epochs=1),
                     tmp_path).config()
    old = {**config, "agent_config": {**config["agent_config"], "planner_settings": "population=8, horizon=5",
                                      "model_settings": "hidden=16"}}
    run = run_from_config(old, tmp_path)
    assert run.agent_cfg.planner_settings == {"population": 8, "horizon": 5}
    assert run.agent_cfg.model_settings == {"hidden": 16}
    with pytest.raises(UserError, match="unknown setting 'planner.crowd'"):
        run_from_config({**old, "agent_config": {**old["agent_config"], "planner_settings": "crowd=8"}}, tmp_path)


def test_settings_table_shows_the_parts_fields():
    from tests.helpers import cli

    res = cli("agents", "--settings", "mpc_value")
    rows = {x.split("│")[1].strip(): x for x in res.stdout.splitlines() if x.startswith("│ ")}
    assert "5" in rows["planner.horizon"] and "(planner icem)" in rows["planner.horizon"]
    assert "[1, 64]" in rows["model.members"] and "│ 5 " in rows["model.members"]


def test_each_class_relations_run_once_after_one_check():
    """config_class: the declared rules are checked once, then every class's own __post_init__ along the MRO,
    base first, each once, with no super() call."""
    calls = []

    @config_class
    class Base:
        n: typing.Annotated[int, between(1, 10)] = 1

        def __post_init__(self) -> None:
            calls.append("base")

    @config_class
    class Child(Base):
        m: int = 0

        def __post_init__(self) -> None:
            calls.append("child")
            if self.m > self.n:
                raise ValueError("m must be <= n")

    Child(n=2, m=1)
    assert calls == ["base", "child"]
    with pytest.raises(ValueError, match="n must be in"):
        Child(n=0)
    assert calls == ["base", "child"]  # the rule failed before any relation ran
    with pytest.raises(ValueError, match="m must be <= n"):
        Child(n=1, m=2)
