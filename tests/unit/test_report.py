"""The report's figures and tables on a small grid of hand-written runs, read as the benchmark reads them."""

import csv
import json

import numpy as np
import pytest

from experiments.grid import cell_dir
from experiments.presets import make_grid
from experiments.report import write_report
from experiments.results import changed_fields, load
from testbed import runs
from testbed.errors import UserError


def _fake_run(run_dir, success, agent="ddpg_her", every=1000, finished=True, extra=None, **config):
    run_dir.mkdir(parents=True)
    rows = [{"epoch": i + 1, "env_steps": every * (i + 1), "wall_s": 10.0 * (i + 1), "cpu_s": 36.0 * (i + 1),
             "test_success_rate": s, "test_return": -10.0, "train_success_rate": s, **(extra or {})}
            for i, s in enumerate(success)]
    runs.write_metrics(run_dir, rows)
    cfg = {"task": "FetchReach", "agent": agent, "seed": 0, "train": {"n_workers": 0, "torch_threads": 1},
           "agent_config": {}, "settings": "tuned", "finished": finished, **config}
    (run_dir / "config.json").write_text(json.dumps(cfg))


CURVES = {"ddpg_her": [[0.0, 0.5, 0.6, 0.6], [0.0, 0.2, 0.3, 0.3], [0.1, 0.9, 0.95, 0.95]],
          "her_bc": [[0.5, 0.9, 1.0, 1.0], [0.6, 0.95, 1.0, 0.9], [0.4, 1.0, 1.0, 1.0]]}


def _grid(tmp_path, **more):
    grid = make_grid("t", {"tasks": ["FetchReach", "FetchPush"], "agents": ["ddpg_her", "her_bc"], "seeds": "0-2",
                           "steps": 4000, "improvement": ["her_bc", "ddpg_her"], **more})
    for task in grid.tasks:
        for agent in grid.agents:
            for seed in grid.seeds:
                _fake_run(cell_dir(tmp_path, task, agent, seed), CURVES[agent][seed], agent=agent)
    return grid


def test_report_reads_sustained_figures_with_intervals_and_improvement(tmp_path):
    grid = _grid(tmp_path)
    _fake_run(cell_dir(tmp_path, "FetchPush", "her_bc", 9), [0.0, 0.0, 0.0])  # not a cell: ignored
    write_report(grid, tmp_path)
    with open(tmp_path / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert {"task", "row", "agent", "seed", "final_test_success", "steps_to_0.9", "cpu_hours"} <= set(rows[0])
    ddpg = [r for r in rows if r["agent"] == "ddpg_her" and r["task"] == "FetchReach"]
    assert all(r["n_seeds"] == "3" for r in ddpg)
    finals = [np.mean(c[-3:]) for c in CURVES["ddpg_her"]]  # the mean of the last 3 evaluations
    assert float(ddpg[0]["final_iqm"]) == pytest.approx(np.mean(finals))  # 3 seeds: the IQM cuts nothing
    assert float(ddpg[0]["final_ci_lo"]) <= float(ddpg[0]["final_iqm"]) <= float(ddpg[0]["final_ci_hi"])
    assert ddpg[2]["steps_to_0.9"] == "2000.0" and ddpg[0]["steps_to_0.9"] == ""  # sustained from 2k; never
    assert float(ddpg[2]["max_single_reading"]) == 0.95 and float(ddpg[0]["cpu_hours"]) == pytest.approx(0.04)
    her = [r for r in rows if r["agent"] == "her_bc" and r["task"] == "FetchReach"]
    assert [r["steps_to_0.9"] for r in her] == ["2000.0", "2000.0", "2000.0"]
    md = (tmp_path / "report.md").read_text()
    assert "| FetchReach | her_bc | rl+demos | 3 | 0.97 [0.95, 1.00] | 2k [2k, 2k] |" in md
    assert "| ddpg_her | model-free | 3 | 0.59 [0.27, 0.93] | not within budget (1 of 3 seeds got there) |" in md
    assert "| all tasks | her_bc | ddpg_her | 1.00 [1.00, 1.00] |" in md  # every her_bc run beats every ddpg_her run
    assert "## The answer" in md and "highest final success is FetchReach: her_bc (0.97)" in md
    assert "## Beside the seed thesis" in md and "| FetchPush | DDPG+HER | 1.00 (2.2M) | ddpg_her |" in md
    for stem in ("success", "profiles"):
        for ext in ("png", "svg", "pdf"):
            assert (tmp_path / f"{stem}.{ext}").stat().st_size > 3000


def test_unfinished_runs_are_drawn_not_counted(tmp_path):
    grid = make_grid("t", {"tasks": ["FetchReach"], "agents": ["ddpg_her"], "seeds": "0-2", "steps": 4000})
    for seed in (0, 1):
        _fake_run(cell_dir(tmp_path, "FetchReach", "ddpg_her", seed), [0.5, 1.0, 1.0, 1.0])
    _fake_run(cell_dir(tmp_path, "FetchReach", "ddpg_her", 2), [0.0, 0.0], finished=False)
    (group,) = load(grid, tmp_path)
    assert len(group.curves) == 3 and len(group.done) == 2 and group.final()["iqm"] == 1.0
    write_report(grid, tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "| 2 of 3 (!) |" in md and "1 run(s) not finished yet" in md and "fewer than 3 finished seeds" in md


def test_a_row_whose_seeds_ran_on_different_machines_says_so(tmp_path):
    """CPU-hours of different CPUs are not one figure: the row's note names each machine and its seeds."""
    grid = make_grid("t", {"tasks": ["FetchReach"], "agents": ["ddpg_her"], "seeds": "0-2", "steps": 4000})
    new = {"cpu": "AMD EPYC", "cores": 2, "isa": ["avx2", "avx512f", "avx512_bf16"]}
    for seed in (0, 1, 2):
        _fake_run(cell_dir(tmp_path, "FetchReach", "ddpg_her", seed), [0.5, 1.0, 1.0, 1.0],
                  **({"machine": new} if seed == 2 else {}))
    write_report(grid, tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "CPU-hours from 2 machines: AMD EPYC, 2 cores, avx512_bf16 (seed 2); unrecorded (seeds 0, 1)" in md
    from testbed import runs

    assert runs.machine()["cores"] >= 1 and "machine" in runs.provenance()


def test_runs_stopped_by_until_hold_their_success_to_the_budget(tmp_path):
    grid = make_grid("t", {"tasks": ["FetchReach"], "agents": ["ddpg_her"], "seeds": "0-2", "steps": 4000,
                           "until": 1.0})
    for seed, success in enumerate([[0.2, 1.0], [0.2, 0.6, 0.8, 1.0], [0.0, 0.4, 1.0]]):
        _fake_run(cell_dir(tmp_path, "FetchReach", "ddpg_her", seed), success)
    (group,) = load(grid, tmp_path)
    assert [list(c.steps) for c in group.curves] == [[1000, 2000, 3000, 4000]] * 3
    assert [c.final for c in group.curves] == [1.0, pytest.approx(0.8), pytest.approx(0.8)]
    assert group.curves[0].steps_to(0.9) == 2000  # held at 1.0 from 2k on


@pytest.mark.parametrize("until", [0, 1.5, True, "high"])
def test_a_bad_until_is_one_line(until):
    with pytest.raises(UserError, match="until is a test success rate"):
        make_grid("t", {"tasks": ["FetchReach"], "agents": ["ddpg_her"], "steps": 1, "until": until})


def test_the_rows_settings_list_every_field_changed_from_the_defaults():
    config = {"agent": "ddpg_her", "train": {"n_test": 20, "grasp_starts": 0.5, "torch_threads": 1, "n_envs": 2},
              "agent_config": {"workers": 2, "n_step": 3, "her": "future", "batch_size": 256}}
    assert changed_fields(config) == {"n_test": 20, "grasp_starts": 0.5, "workers": 2, "n_step": 3}


def test_mpc_value_reports_its_plans_and_its_actor_as_two_rows(tmp_path):
    grid = make_grid("t", {"tasks": ["FetchPush"], "agents": ["mpc_value@tuned"], "seeds": "0-2", "steps": 3000})
    for seed in grid.seeds:
        _fake_run(cell_dir(tmp_path, "FetchPush", "mpc_value@tuned", seed), [0.2, 0.9, 1.0], agent="mpc_value",
                  extra={"test_success_plan": 0.5},
                  agent_config={"test_policy": "actor", "side_test": 20, "shaping": "reach"})
    groups = load(grid, tmp_path)
    assert [(g.view.label, g.view.family, round(g.final()["iqm"], 6)) for g in groups] == [
        ("mpc_value@tuned [actor; reach-shaped plans]", "model-free", 0.7),
        ("mpc_value@tuned [plans; reach-shaped plans]", "model-based", 0.5)]


def test_a_row_with_two_views_and_seeds_not_run_yet_is_still_two_rows(tmp_path):
    """Seeds 0 and 2 not run: their groups take the views of the seed that ran, not a third, plain row."""
    grid = make_grid("t", {"tasks": ["FetchPush"], "agents": ["mpc_value@tuned"], "seeds": "0-2", "steps": 3000})
    _fake_run(cell_dir(tmp_path, "FetchPush", "mpc_value@tuned", 1), [0.2, 0.9], agent="mpc_value",
              finished=False, extra={"test_success_plan": 0.5},
              agent_config={"test_policy": "actor", "side_test": 20, "shaping": "reach"})
    groups = load(grid, tmp_path)
    assert [(g.view.label, len(g.curves)) for g in groups] == [
        ("mpc_value@tuned [actor; reach-shaped plans]", 1), ("mpc_value@tuned [plans; reach-shaped plans]", 1)]


def test_every_row_against_a_named_one(tmp_path):
    grid = _grid(tmp_path, improvement=["*", "her_bc"])
    write_report(grid, tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "| all tasks | ddpg_her | her_bc | 0.00 [0.00, 0.00] |" in md and "| her_bc | ddpg_her |" not in md
    with pytest.raises(UserError, match="improvement names ppo, not a row"):
        make_grid("t", {"tasks": ["FetchReach"], "agents": ["ddpg_her"], "steps": 1, "improvement": ["ppo", "*"]})


def test_the_thesis_finding_names_the_tasks_it_was_read_on(tmp_path):
    """Read on FetchPush alone while FetchSlide has no finished row: the sentence says so, not 'every task'."""
    from experiments.thesis import _verdict, finding

    grid = make_grid("t", {"tasks": ["FetchPush", "FetchSlide"], "agents": ["ddpg", "ddpg_her"], "seeds": "0-2",
                           "steps": 4000})
    for seed in grid.seeds:
        _fake_run(cell_dir(tmp_path, "FetchPush", "ddpg", seed), [0.0, 0.1, 0.1, 0.1], agent="ddpg")
        _fake_run(cell_dir(tmp_path, "FetchPush", "ddpg_her", seed), [0.2, 0.9, 0.9, 0.9])
    assert finding(load(grid, tmp_path)) == ("The thesis's finding (only DDPG+HER learns beyond FetchReach: a final "
                                             "success of >= 0.5) reproduces on FetchPush. Not read yet on FetchSlide: "
                                             "no finished ddpg_her row beside a finished ddpg or ppo row.")
    for seed in grid.seeds:  # ddpg alone finished on Slide: still not read
        _fake_run(cell_dir(tmp_path, "FetchSlide", "ddpg", seed), [0.0, 0.1, 0.1, 0.1], agent="ddpg")
    assert finding(load(grid, tmp_path)).endswith("Not read yet on FetchSlide: no finished ddpg_her row beside a "
                                                  "finished ddpg or ppo row.")
    for seed in grid.seeds:  # on Slide neither learns within the budget: undecided, not contradicted
        _fake_run(cell_dir(tmp_path, "FetchSlide", "ddpg_her", seed), [0.0, 0.2, 0.3, 0.3])
    assert finding(load(grid, tmp_path)).endswith("reproduces on FetchPush; undecided (no row learns within the "
                                                  "budget) on FetchSlide.")
    assert _verdict(["ddpg_her@tuned", "ppo"]) == "holds only in part (ppo learns too)"
    assert _verdict(["ddpg"]) == "is contradicted (ddpg learns, DDPG+HER does not)"
    alone = make_grid("t", {"tasks": ["FetchPush"], "agents": ["ddpg_her"], "seeds": "0-2", "steps": 4000})
    assert "cannot be read here" in finding(load(alone, tmp_path))  # no ddpg or ppo row to set beside it


def test_the_answer_of_a_one_family_grid_names_no_family_ahead(tmp_path):
    from experiments.report import answer

    grid = make_grid("t", {"tasks": ["FetchReach"], "agents": ["ddpg_her", "td3_her"], "seeds": "0-2", "steps": 4000})
    for agent in grid.agents:
        for seed in grid.seeds:
            _fake_run(cell_dir(tmp_path, "FetchReach", agent, seed), CURVES["ddpg_her"][seed], agent=agent)
    text = answer(load(grid, tmp_path), grid)[-1]
    assert text.endswith("Every row here is model-free: this grid compares no families.")
    assert "family ahead" not in text


def test_a_runs_cpu_counts_its_workers_once_and_pretraining_is_not_scaled_by_the_runs_cpus():
    from experiments.results import Curve, cpu_seconds, run_cpu_s

    rows = [{"wall_s": 10.0, "cpu_s": 5.0}]
    assert run_cpu_s(rows, {"cpu_s_counts_workers": True}) == 5.0
    assert run_cpu_s(rows, {"train": {"n_workers": 0, "torch_threads": 1}}) == 5.0  # in-process throughout
    assert run_cpu_s(rows, {"train": {"n_workers": 1, "torch_threads": 1}}) == 20.0  # workers uncounted: wall x 2
    assert run_cpu_s([], {}) == 0.0
    # a run resumed after cpu_s began to be logged (its cpu_s restarting near 0) is read one way throughout
    resumed = [{"wall_s": 10.0}, {"wall_s": 20.0, "cpu_s": 1.0}]
    alone = {"train": {"n_workers": 0, "torch_threads": 1}}
    assert list(cpu_seconds(resumed, alone)) == [10.0, 20.0] and run_cpu_s(resumed, alone) == 20.0
    curve = Curve(0, np.array([1000.0]), np.array([0.5]), np.array([3600.0]), np.array([7200.0]), finished=True,
                  pretrain_cpu_s=1800.0)
    assert curve.cpu_hours() == pytest.approx(2.5)  # 2 CPU-hours of its own, plus half an hour of pretraining


def test_a_pipeline_rows_cpu_adds_its_pretraining_run_counted_by_that_runs_own_settings(tmp_path):
    from experiments.grid import pretrain_dir

    grid = make_grid("t", {"tasks": ["FetchReach"], "agents": ["bc>ddpg_her@finetune"], "seeds": "0",
                           "steps": 3000, "demo_episodes": 10})
    _fake_run(cell_dir(tmp_path, "FetchReach", "bc>ddpg_her@finetune", 0), [0.5, 0.9, 0.9],
              cpu_s_counts_workers=True)
    # the bc run kept one env worker and predates counting its CPU: its 10 s of wall count as 2 CPUs'
    _fake_run(pretrain_dir(tmp_path, "FetchReach", "bc>ddpg_her@finetune", 0), [0.5], agent="bc",
              train={"n_workers": 1, "torch_threads": 1})
    curve = load(grid, tmp_path)[0].curves[0]
    assert curve.pretrain_cpu_s == pytest.approx(20.0)
    assert curve.cpu_hours() == pytest.approx((108.0 + 20.0) / 3600)  # the run's own 3 x 36 CPU-s, then bc's


def test_the_protocol_gives_a_task_without_runs_the_test_interval_its_runs_will_get(tmp_path):
    grid = make_grid("t", {"tasks": ["FetchReach", "FetchPush"], "agents": ["ddpg_her"], "seeds": "0",
                           "steps": 40000, "eval_every": {"*": 1000, "FetchPush": 20000}})
    _fake_run(cell_dir(tmp_path, "FetchReach", "ddpg_her", 0), [0.5, 1.0, 1.0, 1.0], budget={"eval_every": 1000})
    write_report(grid, tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "| FetchReach | FetchReach-v4 | sparse | 40,000 | 1,000 | 20 |" in md
    assert "| FetchPush | FetchPush-v4 | sparse | 40,000 | 20,000 (no run yet) | 20 |" in md
    grid = make_grid("u", {"tasks": ["FetchReach", "FetchPush"], "agents": ["ddpg_her"], "seeds": "0",
                           "steps": 40000})
    write_report(grid, tmp_path)  # no interval of the grid's own: the rows' epoch (ddpg_her's on FetchPush)
    md = (tmp_path / "report.md").read_text()
    assert "| FetchPush | FetchPush-v4 | sparse | 40,000 | 10,000 (no run yet) | 20 |" in md
