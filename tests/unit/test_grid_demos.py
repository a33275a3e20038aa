"""A task without a scripted expert takes its grid's demos from an mpc_oracle run made for it."""

import pytest

from experiments import grid
from experiments.presets import make_grid


def test_a_task_without_a_scripted_expert_is_demonstrated_by_mpc_oracle(tmp_path, monkeypatch):
    from demos.dataset import local_ids

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "elsewhere"))  # collect_demos points it at out/
    monkeypatch.setattr(grid, "demo_expert", lambda task: "mpc_oracle")  # as for a Hand task, on cheap Reach
    monkeypatch.setattr(grid, "ORACLE_EXPERT", ("rollouts_per_epoch=1", "planner.population=8", "planner.horizon=3",
                                                "planner.iterations=1", "n_test=2", "n_workers=0"))
    preset = make_grid("g", {"tasks": ["FetchReach"], "agents": ["bc"], "steps": 100, "demo_episodes": 4})
    grid.collect_demos(preset, tmp_path)  # the grid's start leaves the planned demos to the task's first cell
    assert grid.demo_id("FetchReach") not in local_ids() and not (tmp_path / "experts").exists()
    grid.task_demos(preset, tmp_path, "FetchReach", wait=False)
    assert (tmp_path / "experts" / "FetchReach__mpc_oracle" / "checkpoint.pt").exists()
    assert grid.demo_id("FetchReach") == "fetch-reach/mpc_oracle-v0" in local_ids()
    import minari

    data = minari.load_dataset("fetch-reach/mpc_oracle-v0")
    assert data.total_episodes == 4
    successes = [bool(ep.infos["is_success"][-1]) for ep in data.iterate_episodes()]
    assert sum(successes) >= 3  # the simulator's own plans reach FetchReach's goals
    grid.task_demos(preset, tmp_path, "FetchReach", wait=True)  # a rerun keeps the dataset, collects nothing


def test_a_cell_that_needs_no_demos_does_not_wait_for_another_making_them(tmp_path, monkeypatch):
    """While one process holds the task's lock (it is making the demos), a cell that only starts them early
    returns at once and collects nothing; the lock's holder is the one that collects."""
    import fcntl

    from demos.dataset import local_ids

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "elsewhere"))
    preset = make_grid("g", {"tasks": ["FetchReach"], "agents": ["bc"], "steps": 100, "demo_episodes": 2})
    (tmp_path / "minari").mkdir()
    with open(tmp_path / "minari" / ".FetchReach.lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # flock locks are per open file: this one stands for another process
        grid.task_demos(preset, tmp_path, "FetchReach", wait=False)
        assert grid.demo_id("FetchReach") not in local_ids()
    grid.task_demos(preset, tmp_path, "FetchReach", wait=False)  # the lock is free: it collects
    assert grid.demo_id("FetchReach") in local_ids()


@pytest.mark.parametrize("task, expert", [("FetchPush", "scripted"), ("HandManipulateBlockRotateZ", "mpc_oracle")])
def test_who_demonstrates_each_task(task, expert):
    assert grid.demo_expert(task) == expert


def test_only_a_cell_that_takes_demos_waits_for_them_and_a_failure_stops_only_it(tmp_path, monkeypatch, capsys):
    """_run_cell asks for the task's demos with wait=True for bc and a bc>... pipeline, wait=False for ppo;
    a failure to make them fails the cell that needs them and lets the other train."""
    asked, trained = [], []

    def no_demos(preset, report_dir, task, wait):
        asked.append(wait)
        raise OSError("disk full")

    monkeypatch.setattr(grid, "task_demos", no_demos)
    monkeypatch.setattr(grid, "train", lambda run, resume=False: trained.append(run.spec.name))
    preset = make_grid("g", {"tasks": ["FetchReach"], "agents": ["ppo", "bc", "bc>ddpg_her"], "steps": 1000,
                             "demo_episodes": 2})
    grid._run_cell("FetchReach", "ppo", 0, preset, grid.cell_dir(tmp_path, "FetchReach", "ppo", 0), 1)
    assert asked == [False] and trained == ["ppo"] and "could not make the task's demos" in capsys.readouterr().out
    for row in ("bc", "bc>ddpg_her"):
        with pytest.raises(OSError, match="disk full"):
            grid._run_cell("FetchReach", row, 0, preset, grid.cell_dir(tmp_path, "FetchReach", row, 0), 1)
    assert asked == [False, True, True] and trained == ["ppo"]


def test_a_cell_that_waited_for_the_lock_looks_again_before_collecting(tmp_path, monkeypatch):
    """The demos made by the lock's last holder while this cell waited are not made a second time."""
    import demos.cli
    import demos.dataset

    looks = iter([set(), {grid.demo_id("FetchReach")}])  # missing before the lock, there once it is held
    monkeypatch.setattr(demos.dataset, "local_ids", lambda: next(looks))
    monkeypatch.setattr(demos.cli, "collect", lambda **kw: pytest.fail("collected twice"))
    preset = make_grid("g", {"tasks": ["FetchReach"], "agents": ["bc"], "steps": 100, "demo_episodes": 2})
    grid.task_demos(preset, tmp_path, "FetchReach", wait=True)
