"""Every compare preset resolves into valid runs under one protocol: per task the same budget, the same
evaluation points and test episodes, and plain start states unless a row's name says otherwise."""

from dataclasses import replace
from pathlib import Path

import pytest

from experiments.grid import _resolve, cells, check_cells, eval_every
from experiments.presets import PRESETS, make_grid
from experiments.rows import AIDS, parse_row
from testbed.config import part, parts
from testbed.errors import UserError


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_cell_of_every_preset_resolves(name):
    preset = PRESETS[name]
    check_cells(preset)
    for task, row, seed in cells(preset):
        run = _resolve(preset, task, row, seed, Path("unused"), 2)
        for override in preset.agent_overrides.get(row, ()):
            key, value = override.split("=", 1)
            prefix, dot, sub = key.partition(".")
            cfg = part(run.agent_cfg, parts(type(run.agent_cfg))[prefix][0]) if dot else run.agent_cfg
            assert str(getattr(cfg, sub if dot else key)) == value


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_no_preset_gives_two_rows_of_a_task_another_budget_evaluation_or_start(name):
    """The benchmark's contract: a settings set may change how a row learns, never its budget, its test
    points, its test episodes or its training starts (an aid must be in the row's name)."""
    preset = PRESETS[name]
    for task in preset.tasks:
        every = eval_every(preset, task)
        seen = set()
        for row in preset.agents:
            run = _resolve(preset, task, row, preset.seeds[0], Path("unused"), 2, every)
            steps = run.budget.env_steps
            stop = preset.stops_early(task, row)
            assert steps == preset.task_steps(task) if stop is None else steps == stop < preset.task_steps(task)
            epoch = run.spec.epoch_steps(run.task, run.agent_cfg, run.train_cfg.n_envs)
            assert epoch == 0 or every % epoch == 0, (task, row, epoch, every)  # tests land on the same env steps
            named = {o.split("=", 1)[0] for o in parse_row(row).overrides}
            starts = tuple(getattr(run.train_cfg, k, getattr(run.agent_cfg, k, v)) if k not in named else v
                           for k, v in AIDS.items())
            side = getattr(run.agent_cfg, "side_test", preset.n_test)
            seen.add((run.budget.eval_every, run.train_cfg.n_test, side, starts))
        assert seen == {(every, preset.n_test, preset.n_test, tuple(AIDS.values()))}, (name, task, seen)


def test_a_tuned_set_cannot_change_the_test_or_the_starts():
    """ddpg_her's tuned set gives PickAndPlace grasped starts and 20 test episodes: in a grid of 5 test
    episodes both give way, unless the row names the aid."""
    rows = ["ddpg_her@tuned", "ddpg_her@tuned+grasp_starts=0.5"]
    grid = make_grid("g", {"tasks": ["FetchPickAndPlace"], "agents": rows, "steps": 20000, "n_test": 5})
    plain, aided = (_resolve(grid, "FetchPickAndPlace", r, 0, Path("u"), 2) for r in grid.agents)
    assert plain.settings == "tuned" and "grasp_starts=0.5" in plain.settings_applied  # the set asks for it...
    assert plain.train_cfg.grasp_starts == 0.0 and plain.train_cfg.n_test == 5  # ...the grid's protocol wins
    assert aided.train_cfg.grasp_starts == 0.5 and aided.train_cfg.n_test == 5


def test_budgets_are_env_steps_whatever_the_epoch():
    grid = make_grid("g", {"tasks": ["FetchPush"], "agents": ["ddpg_her@baselines", "ddpg_her@tuned", "ppo"],
                           "steps": 100000})
    assert eval_every(grid, "FetchPush") == 10000  # lcm of 5,000 (one worker), 10,000 (two) and 5,000 (ppo)
    budgets = {_resolve(grid, "FetchPush", r, 0, Path("u"), 2).budget.env_steps for r in grid.agents}
    assert budgets == {100000}
    with pytest.raises(UserError, match="write steps = N instead of epochs"):
        make_grid("g", {"tasks": ["FetchPush"], "agents": ["ppo"], "epochs": 5})
    bad = make_grid("g", {"tasks": ["FetchPush"], "agents": ["ddpg_her@tuned"], "steps": 100000, "eval_every": 5000})
    with pytest.raises(UserError, match="not a multiple of the epoch of ddpg_her@tuned"):
        check_cells(bad)


def test_a_row_may_stop_early_on_some_tasks_only():
    """stop_early per task: later patterns win, a task no pattern names (or a stop past the budget) trains
    the whole budget, and the report's row is only marked where the row really stopped short."""
    grid = make_grid("g", {"tasks": ["FetchPush", "FetchSlide", "HandManipulateBlockRotateZ"],
                           "agents": ["mpc_ensemble", "ppo"], "steps": {"*": 300000, "Hand*": 400000},
                           "stop_early": {"mpc_ensemble": {"*": 30000, "FetchPush": 50000, "Hand*": 500000}}})
    assert [grid.row_steps(t, "mpc_ensemble") for t in grid.tasks] == [50000, 30000, 400000]
    assert [grid.stops_early(t, "mpc_ensemble") for t in grid.tasks] == [50000, 30000, None]
    assert {grid.row_steps(t, "ppo") for t in grid.tasks[:2]} == {300000}
    assert grid.stops_early("FetchPush", "ppo") is None
    plain = make_grid("g", {"tasks": ["FetchPush"], "agents": ["ppo"], "steps": 1000, "stop_early": {"ppo": 500}})
    assert plain.row_steps("FetchPush", "ppo") == 500


@pytest.mark.parametrize("data, message", [
    ({"stop_early": {"ddpg_her": {"FetchPush": 0}}}, "stop_early.ddpg_her must be an integer >= 1"),
    ({"stop_early": {"ddpg_her": "soon"}}, "stop_early.ddpg_her must be an integer >= 1"),
    ({"stop_early": {"ddpg_her": {"Fetchpush": 500}}}, "'Fetchpush', which matches none of the grid's tasks"),
    ({"agents": ["ddpg_her", "ddpg_her"]}, "names ddpg_her twice"),
    ({"tasks": ["FetchPush", "FetchPush"]}, "names FetchPush twice"),
    ({"tasks": []}, "tasks is empty"),
    ({"agent_overrides": {"her_bc": ["n_step=3"]}}, "agent_overrides names her_bc, not a row"),
    ({"stop_early": {"ppo": 100}}, "stop_early names ppo, not a row"),
    ({"overrides": ["n_test=5"]}, "the test episodes are the grid's"),
    ({"order": "random"}, "order must be one of"),
    ({"steps": {"FetchPush": 0}}, "steps must be an integer >= 1"),
])
def test_bad_grids_are_one_line(data, message):
    with pytest.raises(UserError, match=message):
        make_grid("g", {"tasks": ["FetchPush"], "agents": ["ddpg_her"], "steps": 1000, **data})


@pytest.mark.parametrize("name", ["families", "families-manipulation", "thesis", "manipulation"])
def test_the_mission_presets_have_three_seeds(name):
    """The presets that answer the mission's questions report statistics over seeds: at least 3 each."""
    assert len(PRESETS[name].seeds) >= 3


def test_the_benchmark_has_every_row_the_issue_names():
    preset = PRESETS["manipulation"]
    assert set(preset.tasks) == {"FetchPush", "FetchPickAndPlace", "FetchSlide", "HandManipulateBlockRotateZ"}
    agents = {parse_row(r).agent for r in preset.agents}
    assert {"ddpg", "ddpg_her", "ppo", "td3_her", "mpc_ensemble", "mpc_value", "mpc_oracle", "bc", "her_bc",
            "ddpgfd", "rlpd", "dapg"} <= agents
    assert "bc>ddpg_her@finetune" in preset.agents and preset.task_steps("FetchPush") >= 300000


def test_a_cells_hours_left_count_only_the_env_steps_its_folder_has_not_reached(tmp_path):
    """The resumed grid's ETA weights: all of a fresh cell, the unfinished part of a half-done one, none of a
    cell already at the preset's `until`."""
    from experiments.estimate import cpu_hours, hours_left
    from testbed import runs

    preset = replace(PRESETS["families"], steps={"*": 20_000}, until=0.9)
    task, agent = "FetchReach", "ddpg_her"
    full = hours_left(preset, task, agent, 0, tmp_path / "absent")
    assert full == pytest.approx(cpu_hours(20_000, task, agent)) and full > 0
    runs.write_metrics(tmp_path, [{"epoch": 0, "env_steps": 5_000, "test_success_rate": 0.4}])
    assert hours_left(preset, task, agent, 0, tmp_path) == pytest.approx(0.75 * full)
    runs.write_metrics(tmp_path, [{"epoch": 0, "env_steps": 5_000, "test_success_rate": 0.95}])
    assert hours_left(preset, task, agent, 0, tmp_path) == 0.0
    assert hours_left(replace(preset, until=None), task, agent, 0, tmp_path) == pytest.approx(0.75 * full)


def test_a_grid_resumes_only_cells_trained_with_what_it_gives_them(tmp_path):
    """A held cell of other settings is refused in one line; a field added to a config since the cell ran,
    and where the cell ran (threads, workers), are not held against it."""
    import json

    from experiments.grid import check_held, eval_every

    grid = make_grid("g", {"tasks": ["FetchPush"], "agents": ["ddpg_her@tuned"], "steps": 20000})
    run_dir = tmp_path / "cell"
    run_dir.mkdir()
    config = _resolve(grid, "FetchPush", "ddpg_her@tuned", 0, run_dir, 2, eval_every(grid, "FetchPush")).config()
    del config["agent_config"]["norm_goals"]  # a cell from before that field existed
    config["train"]["torch_threads"] = 2
    (run_dir / "config.json").write_text(json.dumps(config))
    check_held(grid, "FetchPush", "ddpg_her@tuned", 0, run_dir, eval_every(grid, "FetchPush"))
    config["agent_config"]["n_step"] = 1
    (run_dir / "config.json").write_text(json.dumps(config))
    with pytest.raises(UserError, match="was trained with other agent_config than this grid gives it"):
        check_held(grid, "FetchPush", "ddpg_her@tuned", 0, run_dir, eval_every(grid, "FetchPush"))


def test_a_huge_seed_range_is_refused_at_once():
    from experiments.presets import parse_seeds

    with pytest.raises(UserError, match="at most 1,000 seeds"):
        parse_seeds("0-100000000")
    assert parse_seeds("0-2,7") == (0, 1, 2, 7)


def test_a_folder_of_dotfiles_alone_is_a_new_report(tmp_path):
    """A results folder committed with its .gitignore before its first cells (bench/tuned-long) is taken as
    new; anything else in it still makes it another kind of folder."""
    from experiments.grid import prepare

    (tmp_path / ".gitignore").write_text("*\n")
    prepare(PRESETS["smoke"], tmp_path)
    assert (tmp_path / "preset.json").exists() and (tmp_path / ".gitignore").read_text() == "*\n"
    other = tmp_path / "other"
    other.mkdir()
    (other / ".gitignore").write_text("*\n")
    (other / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="is not a compare report"):
        prepare(PRESETS["smoke"], other)


def test_a_report_folder_from_before_per_task_stops_reads_its_stops_on_every_task(tmp_path):
    """A preset.json written when stop_early was row = env steps: the same stop on every task."""
    import json
    from dataclasses import asdict

    from experiments import recorded_preset

    grid = make_grid("g", {"tasks": ["FetchPush", "FetchSlide"], "agents": ["mpc_ensemble"], "steps": 300000,
                           "stop_early": {"mpc_ensemble": 50000}})
    old = {**asdict(grid), "stop_early": {"mpc_ensemble": 50000}}
    (tmp_path / "preset.json").write_text(json.dumps(old))
    held = recorded_preset(tmp_path)
    assert [held.row_steps(t, "mpc_ensemble") for t in held.tasks] == [50000, 50000]
