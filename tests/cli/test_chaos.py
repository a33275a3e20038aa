"""Kill anywhere (issue 29 item 6): SIGKILL at 20 random moments of a small grid and at 6 of `demos collect`,
a rerun after each, ends with the uninterrupted run's results and no process or temp file left. The drills
live in tests/chaos.py (bench/chaos.py prints the same figures). The slowest file of the suite (marked slow;
CI runs it): 4.4 minutes on 2 cores beside a running benchmark grid, 2.8 CPU-minutes, most of it start-up (each
rerun starts a driver and its cells afresh, each importing torch)."""

import os
import socket
from pathlib import Path

import pytest

from demos import dataset as ds
from testbed import runs
from tests.chaos import collect_drill, grid_drill

pytestmark = pytest.mark.skipif(not Path("/proc/locks").exists(), reason="the drills read Linux's /proc")


@pytest.mark.slow
def test_a_grid_killed_anywhere_20_times_ends_with_the_uninterrupted_results(tmp_path):
    drill = grid_drill(tmp_path / "grid", kills=20, seed=0)
    print(drill.summary("grid"))
    assert not drill.problems, drill.summary("grid")
    assert len(drill.kills) == 20
    assert {victim for victim, *_ in drill.kills} == {"driver", "cell"}, drill.summary("grid")
    assert sum(phase == "training" for _, phase, _ in drill.kills) >= 3, drill.summary("grid")  # not all start-up


@pytest.mark.slow
def test_demos_collect_killed_anywhere_leaves_no_dataset_or_a_whole_one(tmp_path):
    drill = collect_drill(tmp_path / "demos", kills=6, seed=0)
    print(drill.summary("demos collect"))
    assert not drill.problems, drill.summary("demos collect")
    assert len(drill.kills) == 6
    assert any(phase in ("write", "after publish") for _, phase, _ in drill.kills), drill.summary("demos collect")


def test_the_next_writer_clears_what_a_killed_one_left(tmp_path, monkeypatch):
    # a run folder: atomic()'s temp file of a dead process goes when the lock is taken; a live one's stays
    run = tmp_path / "run"
    run.mkdir()
    dead, live = run / "checkpoint.pt.999999999.tmp", run / f"metrics.csv.{os.getpid()}.tmp"
    dead.write_bytes(b"cut short")
    live.write_bytes(b"being written")
    with runs.hold(run):
        assert not dead.exists() and live.exists()
    # a dataset store: a dead writer's staging folder goes before the next write; a live one's stays
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "store"))
    store, host = tmp_path / "store", socket.gethostname()
    gone, mine = store / f"{ds.STAGING}999999999@{host}@x", store / f"{ds.STAGING}{os.getpid()}@{host}@y"
    old, elsewhere = store / f"{ds.STAGING}999999998-z", store / f"{ds.STAGING}999999999@another-host@w"
    for folder in (gone / "fetch-reach", mine, old, elsewhere):
        folder.mkdir(parents=True)
    ds.drop_leftovers()  # another host's write may be alive: its pid means nothing here
    assert not gone.exists() and not old.exists() and mine.exists() and elsewhere.exists()
