"""The grid's progress line: counts by state, the running cap, and an ETA weighted by the cells' expected cost."""

from __future__ import annotations

from experiments.progress import GridProgress

A, B, C = ("FetchReach", "ddpg_her", 0), ("FetchReach", "mpc_ensemble", 0), ("FetchReach", "ppo", 0)


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_counts_and_an_eta_at_the_pace_of_the_finished_cells_weighted_by_their_cost():
    lines: list[str] = []
    clock = Clock()
    progress = GridProgress(3, lines.append, clock, weights={A: 1.0, B: 8.0, C: 1.0})
    progress.update(running={A, B})
    assert lines[-1] == "cells: 0/3 done, 2 running, 0 failed, 1 queued"  # nothing finished: no ETA yet
    clock.t = 30.0
    progress.update(done=A)
    assert progress.eta_s() == 9.0 * 30.0  # 9 units of cost left at 30 s per unit
    assert lines[-1] == "cells: 1/3 done, 1 running, 0 failed, 1 queued; ETA 4 min"
    clock.t = 270.0
    progress.update(failed=(B, "RuntimeError: boom"))
    assert lines[-2] == f"cell {B[0]}/{B[1]}/seed {B[2]} failed: RuntimeError: boom"
    assert progress.eta_s() == 1.0 * 270.0 / 1.0  # C left, at A's pace over the driver's time; B is neither
    assert lines[-1] == "cells: 1/3 done, 0 running, 1 failed, 1 queued; ETA 4 min"
    n = len(lines)
    progress.update(running=set())  # no change: no new line
    assert len(lines) == n
    progress.update(done=C)
    assert progress.eta_s() is None and lines[-1] == "cells: 2/3 done, 0 running, 1 failed, 0 queued"


def test_without_weights_every_cell_counts_the_same():
    clock = Clock()
    progress = GridProgress(4, lambda _: None, clock)
    clock.t = 10.0
    progress.update(done=A)
    assert progress.eta_s() == 30.0


def test_cells_with_nothing_left_give_no_pace_until_real_work_finishes():
    """A resumed grid: a cell that was already finished weighs 0 and does not make the ETA look fast."""
    clock = Clock()
    progress = GridProgress(2, lambda _: None, clock, weights={A: 0.0, B: 2.0})
    clock.t = 1.0
    progress.update(done=A)
    assert progress.eta_s() is None


def test_the_longest_cells_go_first():
    progress = GridProgress(3, lambda _: None, Clock(), weights={A: 1.0, B: 8.0})
    assert progress.longest_first([A, B, C]) == [B, A, C]  # C has no weight: 1, after A (stable)


def test_before_any_cell_finishes_the_eta_comes_from_the_rates():
    """Weights in CPU-hours and 2 jobs: 3 CPU-hours of cells take 1.5 h, less the time already spent."""
    clock = Clock()
    lines: list[str] = []
    progress = GridProgress(3, lines.append, clock, weights={A: 1.0, B: 1.5, C: 0.5}, jobs=2)
    progress.update(running={A, B})
    assert progress.eta_s() == 1.5 * 3600 and lines[-1].endswith("; ETA 1.5 h")
    clock.t = 1800.0
    assert progress.eta_s() == 3600.0
