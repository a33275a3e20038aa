"""A grid's run folders read as the benchmark reads them: per task and row (per test policy), each seed's
curve of test success, its sustained figures, and the IQM with its interval over the seeds.

How a figure is read (experiments/stats.py): a run's *final success* is the mean of its last three
evaluations; its *env steps to X* is the first evaluation point at which it and the next two average at
least X. Over seeds: the IQM with a 95% stratified-bootstrap interval. Only finished runs (at their budget,
or stopped by the grid's `until`) count; runs still going are drawn, not counted.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from experiments import stats
from experiments.grid import cell_dir, cells, pretrain_dir
from experiments.presets import Preset
from experiments.rows import Row, View, parse_row, views
from testbed.runs import read_config, read_metrics, segments

THRESHOLD = 0.9
"""the level whose env steps the tables give"""


@dataclass
class Curve:
    """One seed's test success under one test policy. steps, success, wall_s: (n,) at its evaluations."""

    seed: int
    steps: np.ndarray
    success: np.ndarray
    wall_s: np.ndarray
    cpu_s: np.ndarray
    """(n,) the CPU seconds the run had cost by each evaluation, as `cpu_seconds` counts them"""
    finished: bool
    pretrain_cpu_s: float = 0.0
    """CPU seconds of the run it started from (bc pretraining), counted as `run_cpu_s` counts them"""
    machine: str = "unrecorded"
    """the machine it trained on (config.json's machine: CPU, cores, instruction sets), for its CPU-hours"""

    @property
    def final(self) -> float:
        return stats.final_success(self.success)

    def steps_to(self, level: float = THRESHOLD) -> float | None:
        return stats.steps_to(level, self.steps, self.success)

    def cpu_hours(self, upto: float | None = None) -> float:
        """CPU-hours spent to the evaluation at env steps `upto` (default: the whole run), pretraining included."""
        i = len(self.steps) - 1 if upto is None else int(np.flatnonzero(self.steps >= upto)[0])
        return (float(self.cpu_s[i]) + self.pretrain_cpu_s) / 3600.0

    def hours_to(self, level: float = THRESHOLD) -> float | None:
        at = self.steps_to(level)
        return None if at is None else self.cpu_hours(at)


@dataclass
class Group:
    """Every seed of one row's test policy on one task."""

    task: str
    row: Row
    view: View
    budget: int
    curves: list[Curve] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)

    @property
    def done(self) -> list[Curve]:
        return [c for c in self.curves if c.finished]

    def summary(self, values: list[float | None]) -> dict[str, float | None]:
        """IQM and 95% interval of per-seed values (None: never, counted as inf); None where infinite."""
        if not values:
            return {"iqm": None, "lo": None, "hi": None}
        s = stats.summary([np.inf if v is None else v for v in values])
        return {k: (None if not np.isfinite(s[p]) else float(s[p])) for k, p in
                (("iqm", "iqm"), ("lo", "ci_lo"), ("hi", "ci_hi"))}

    def final(self) -> dict[str, float | None]:
        return self.summary([c.final for c in self.done])

    def steps_to(self, level: float = THRESHOLD) -> dict[str, float | None]:
        return self.summary([c.steps_to(level) for c in self.done])

    def hours_to(self, level: float = THRESHOLD) -> dict[str, float | None]:
        return self.summary([c.hours_to(level) for c in self.done])

    def cpu_hours(self) -> float | None:
        """Mean CPU-hours of a finished run."""
        return float(np.mean([c.cpu_hours() for c in self.done])) if self.done else None


def _cpus(config: dict[str, Any]) -> int:
    """CPUs a run kept busy, at most over its stretches: torch threads (0: every core, counted as 2 here) and
    env workers."""
    return max((int(t.get("torch_threads", 1)) or 2) + int(t.get("n_workers", 0)) for t in segments(config))


def counts_all_cpu(config: dict[str, Any]) -> bool:
    """Whether a run's cpu_s is all the CPU it cost: runs since their env workers' CPU was counted say so;
    older runs only if they kept their envs in-process (n_workers=0) throughout, resumes included."""
    if config.get("cpu_s_counts_workers"):
        return True
    return all(int(t.get("n_workers", 1)) == 0 for t in segments(config))


def run_cpu_s(rows: list[dict[str, Any]], config: dict[str, Any]) -> float:
    """All the CPU seconds a run cost by its last metrics row (`cpu_seconds`); 0 for a run with no rows."""
    return float(cpu_seconds(rows, config)[-1]) if rows else 0.0


def cpu_seconds(rows: list[dict[str, Any]], config: dict[str, Any]) -> np.ndarray:
    """The CPU seconds a run had cost by each of its metrics rows (n,): its cpu_s where that counts every
    process (counts_all_cpu) and every row has it, else its wall time x the CPUs it kept busy. One choice per
    run, so a curve never mixes the two."""
    if counts_all_cpu(config) and all("cpu_s" in r for r in rows):
        return np.array([float(r["cpu_s"]) for r in rows])
    return np.array([float(r.get("wall_s", 0.0)) for r in rows]) * _cpus(config)


def _curve(seed: int, rows: list[dict[str, Any]], column: str, config: dict[str, Any], budget: int) -> Curve | None:
    kept = [i for i, r in enumerate(rows) if isinstance(r.get(column), int | float) and np.isfinite(r[column])]
    if not kept:
        return None
    at = [rows[i] for i in kept]
    finished = bool(config.get("finished", int(rows[-1]["env_steps"]) >= budget))  # runs before the flag: steps
    return Curve(seed, np.array([float(r["env_steps"]) for r in at]), np.array([float(r[column]) for r in at]),
                 np.array([float(r.get("wall_s", 0.0)) for r in at]), cpu_seconds(rows, config)[kept], finished,
                 machine=machine_label(config))


def machine_label(config: dict[str, Any]) -> str:
    """A run's machine in a few words ("AMD EPYC, 2 cores, avx2"), or "unrecorded" (runs from before it was
    kept)."""
    m = config.get("machine")
    if not isinstance(m, dict):
        return "unrecorded"
    isa = m.get("isa") or []
    return f"{m.get('cpu') or 'a CPU'}, {m.get('cores')} cores, {isa[-1] if isa else 'no avx2'}"


def load(preset: Preset, report_dir: Path) -> list[Group]:
    """Every (task, row view) of the grid with the seeds its folders hold, in the grid's order."""
    groups: dict[tuple[str, str], Group] = {}
    configs = {(t, n, s): _config(cell_dir(report_dir, t, n, s)) for t, n, s in cells(preset)}
    ran = {(t, n): c for (t, n, _), c in reversed(configs.items()) if c}  # a run seed's config: the row's views
    for task, name, seed in cells(preset):
        run_dir = cell_dir(report_dir, task, name, seed)
        rows = _metrics(run_dir)
        config = configs[task, name, seed]
        row, budget = parse_row(name), preset.row_steps(task, name)
        shown = config or ran.get((task, name), {})
        for view in views(row, shown):
            group = groups.setdefault((task, view.label), Group(task, row, view, budget, config=shown))
            curve = _curve(seed, rows, view.column, config, budget) if rows else None
            if curve is not None and row.pretrain is not None:
                pre = pretrain_dir(report_dir, task, name, seed)
                curve.pretrain_cpu_s = run_cpu_s(_metrics(pre), _config(pre))
            if curve is not None:
                group.curves.append(curve)
    out = list(groups.values())
    if preset.until is not None:
        for g in out:
            hold_stopped(g, preset.until)
    return out


def _metrics(run_dir: Path) -> list[dict[str, Any]]:
    return read_metrics(run_dir) if (run_dir / "metrics.csv").exists() else []


def _config(run_dir: Path) -> dict[str, Any]:
    if not (run_dir / "config.json").exists():
        return {}
    cfg = read_config(run_dir)
    return cfg if isinstance(cfg, dict) else {}


def hold_stopped(group: Group, until: float) -> None:
    """Runs that stopped early at test success >= until hold their last reading at every later evaluation
    point of the longest run and of the grid's test interval, to the end of the budget, so their figures and
    curves run to the budget as the others' do."""
    if not group.curves:
        return
    longest = max(group.curves, key=lambda c: len(c.steps))
    every = (group.config.get("budget") or {}).get("eval_every")
    points = np.arange(every, group.budget + 1, every, dtype=float) if every else np.array([float(group.budget)])
    later = sorted(set(longest.steps) | set(points) | {float(group.budget)})
    for c in group.curves:
        if c.success[-1] < until:
            continue
        extra = np.array([s for s in later if s > c.steps[-1]])
        c.steps = np.concatenate([c.steps, extra])
        c.success = np.concatenate([c.success, np.full(extra.size, c.success[-1])])
        c.wall_s = np.concatenate([c.wall_s, np.full(extra.size, c.wall_s[-1])])
        c.cpu_s = np.concatenate([c.cpu_s, np.full(extra.size, c.cpu_s[-1])])


def changed_fields(config: dict[str, Any]) -> dict[str, Any]:
    """The fields of a run's config.json that differ from its agent's and the training loop's defaults, but
    for where it ran (threads, workers, device, the demos' id)."""
    from dataclasses import MISSING, fields

    from testbed.loop import TrainConfig
    from testbed.registry import get_agent

    plumbing = {"n_workers", "torch_threads", "device", "tensorboard", "demos"}
    out = {}
    for cls, values in ((TrainConfig, config.get("train", {})),
                        (get_agent(config["agent"]).config_cls if "agent" in config else None,
                         config.get("agent_config", {}))):
        if cls is None:
            continue
        for f in fields(cls):
            default = f.default if f.default is not MISSING else None
            if f.name in values and f.name not in plumbing and json.dumps(values[f.name]) != json.dumps(default):
                out[f.name] = values[f.name]
    return out


def final_matrix(groups: list[Group], label: str, task: str | None, tasks: tuple[str, ...]) -> np.ndarray | None:
    """A view's final success as (seeds, tasks), on one task or (None) on all of `tasks`; None unless each
    has finished runs, the same number on every task."""
    cols = [[c.final for c in g.done] for g in groups if g.view.label == label and task in (None, g.task)]
    if not cols or not all(cols) or len({len(c) for c in cols}) != 1 or (task is None and len(cols) != len(tasks)):
        return None
    return np.array(cols, np.float64).T


def fmt_interval(s: dict[str, float | None], kind: str, missing: str = "not within budget") -> str:
    """IQM [lo, hi] of a success (kind "success"), env steps ("steps") or CPU-hours ("hours")."""
    def one(v: float | None) -> str:
        if v is None:
            return "never"
        if kind == "success":
            return f"{v:.2f}"
        if kind == "hours":
            return f"{v:.2g}" if v < 0.1 else f"{v:.2f}"
        if v == 0:
            return "0"
        return f"{v / 1e6:.2f}M" if v >= 1e6 else f"{v / 1e3:.0f}k"

    if s["iqm"] is None:
        return missing
    return f"{one(s['iqm'])} [{one(s['lo'])}, {one(s['hi'])}]"
