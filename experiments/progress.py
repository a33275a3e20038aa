"""A grid's progress: cells done, running, failed and queued, and an ETA from the pace so far."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from testbed.fmt import format_duration

Cell = tuple[str, str, int]


class GridProgress:
    """Counts a grid's cells by state and prints one line whenever the counts change.

    The ETA goes at the pace of the finished cells, weighted by what each cell is expected to cost
    (`weights`, e.g. the dry run's CPU-hours; 1 each when not given): elapsed x (weight of the cells left /
    weight of those done); a failed cell is neither (this driver does not run it again). Until a cell
    finishes it is the weights' CPU-hours over `jobs` (the measured rates of experiments/rates.toml), when
    both are given; else there is none."""

    def __init__(self, total: int, say: Callable[[str], Any], clock: Callable[[], float] = time.monotonic,
                 weights: dict[Cell, float] | None = None, jobs: int = 0) -> None:
        self.total, self.say, self.clock = total, say, clock
        self.weights = weights or {}
        self.jobs = jobs
        """cells at a time; with weights in CPU-hours it gives an ETA from the rates before any cell finishes"""
        self.start = clock()
        self.done: set[Cell] = set()
        self.failed: dict[Cell, str] = {}
        self.running: set[Cell] = set()
        self.last = ""

    def update(self, running: set[Cell] | None = None, done: Cell | None = None,
               failed: tuple[Cell, str] | None = None) -> None:
        if done is not None:
            self.done.add(done)
        if failed is not None:
            self.failed[failed[0]] = failed[1]
            (task, row, seed), why = failed
            self.say(f"cell {task}/{row}/seed {seed} failed: {why}")  # said when it happens: a grid runs for days
        if running is not None:
            self.running = set(running)
        self.running -= self.done | set(self.failed)
        line = self.line()
        if line != self.last:
            self.say(line)
            self.last = line

    def longest_first(self, todo: list[Cell]) -> list[Cell]:
        """The cells in order of falling weight (stable), so the longest start first and the grid does not end
        waiting for one long cell started last."""
        return sorted(todo, key=lambda c: -self.weights.get(c, 1.0))

    @property
    def queued(self) -> int:
        return self.total - len(self.done) - len(self.failed) - len(self.running)

    def eta_s(self) -> float | None:
        if len(self.done) + len(self.failed) == self.total:
            return None
        dropped = sum(self.weights.get(c, 1.0) for c in self.failed)  # not run again by this driver: neither work
        if not self.done:  # left nor pace (a bad cell fails at once). No pace yet: the measured rates' CPU-hours
            if not (self.jobs and self.weights):  # shared by the jobs, less the time spent
                return None
            left = sum(self.weights.values()) - dropped
            return max(0.0, left * 3600.0 / self.jobs - (self.clock() - self.start))
        everything = sum(self.weights.values()) + (self.total - len(self.weights))  # unweighted cells count 1
        behind = sum(self.weights.get(c, 1.0) for c in self.done)
        if behind <= 0:  # only cells that had nothing left (a resumed grid): no pace yet
            return None
        return max(0.0, everything - behind - dropped) * (self.clock() - self.start) / behind

    def line(self) -> str:
        eta = self.eta_s()
        when = "" if eta is None else f"; ETA {format_duration(eta)}"
        return (f"cells: {len(self.done)}/{self.total} done, {len(self.running)} running, "
                f"{len(self.failed)} failed, {self.queued} queued{when}")
