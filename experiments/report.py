"""Turn a grid's run folders into results.csv, report.md and the figures (experiments/figures.py).

Everything here reads the committed files alone (preset.json, each run's config.json and metrics.csv), so
`testbed report DIR` regenerates a report wherever those files are.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from experiments import figures, stats
from experiments.grid import demo_expert, eval_every
from experiments.presets import Preset
from experiments.results import THRESHOLD, Group, changed_fields, final_matrix, fmt_interval, load
from experiments.thesis import thesis_section
from testbed.errors import UserError
from testbed.runs import segments
from testbed.tasks import TASKS


def write_report(preset: Preset, report_dir: Path) -> None:
    groups = load(preset, report_dir)
    write_results(groups, report_dir)
    lines = [f"# Comparison: preset `{preset.name}`", "", preset.summary, ""]
    lines += answer(groups, preset) + protocol(groups, preset) + leaderboard(groups, preset)
    lines += aggregate(groups, preset) + improvement(groups, preset) + thesis_section(groups, preset)
    lines += row_settings(groups, preset)
    lines += ["", "## Figures", "",
              "![test success against env steps: IQM over seeds, shaded 95% interval](success.png)", "",
              "![performance profile of final test success over all tasks, 95% band](profiles.png)", "",
              "The same as `success.svg`, `success.pdf`, `profiles.svg`, `profiles.pdf`. Files: `results.csv` (one "
              "row per run and test policy), `runs/<task>__<row>__<seed>/config.json` and `metrics.csv` (one row "
              "per evaluation). `testbed report DIR` writes this report again from those files alone."]
    (report_dir / "report.md").write_text("\n".join(lines) + "\n")
    (report_dir / "leaderboard.md").write_text("\n".join(short_board(groups, preset)) + "\n")
    figures.plot_curves(groups, preset, report_dir)
    figures.plot_profiles(groups, preset, report_dir)


def fmt_hours(hours: float | None) -> str:
    return "-" if hours is None else (f"{hours:.2g}" if hours < 0.1 else f"{hours:.2f}")


def _seeds(g: Group, preset: Preset) -> str:
    n, total = len(g.done), len(preset.seeds)
    return f"{n}" if n == total and len(g.curves) == n else f"{n} of {total}" + (" (!)" if n < 3 else "")


def _note(g: Group, preset: Preset) -> str:
    notes = []
    stop = preset.stops_early(g.task, g.row.name)
    if stop is not None:
        notes.append(f"stopped early at {stop:,} of {preset.task_steps(g.task):,} env steps")
    seeds_on = {m: [str(c.seed) for c in g.done if c.machine == m] for m in sorted({c.machine for c in g.done})}
    if len(seeds_on) > 1:  # CPU-hours of different CPUs are not one figure: say which seeds ran where
        on = "; ".join(f"{m} (seed{'s' * (len(s) > 1)} {', '.join(s)})" for m, s in seeds_on.items())
        notes.append(f"CPU-hours from {len(seeds_on)} machines: {on}")
    running = len(g.curves) - len(g.done)
    if running:
        notes.append(f"{running} run(s) not finished yet (drawn, not counted)")
    demos = f"{preset.demo_episodes} {demo_expert(g.task)} demos"
    if g.row.pretrain is not None:
        notes.append(f"after bc pretraining on {demos} (no env steps)")
    elif g.config.get("agent") == "bc":
        notes.append(f"no env steps: learns from {demos} only")
    elif (g.config.get("agent_config") or {}).get("demos"):
        notes.append(f"learns from {demos} too")
    return "; ".join(notes)


def _reached(g: Group, s: dict[str, float | None], kind: str) -> str:
    """The IQM [interval] of env steps or CPU-hours to THRESHOLD; where the IQM is 'never', how many seeds got
    there; '-' for a row with fewer than 3 evaluations (no sustained level can be read)."""
    if all(len(c.steps) < 3 for c in g.done):
        return "- (too few tests)"
    if s["iqm"] is not None:
        return fmt_interval(s, kind)
    hits = sum(c.steps_to() is not None for c in g.done)
    return "not within budget" + (f" ({hits} of {len(g.done)} seeds got there)" if hits else "")


def leaderboard(groups: list[Group], preset: Preset) -> list[str]:
    """Per task: every row's final success, env steps and CPU-hours to a sustained 0.9, CPU-hours per run."""
    lines = ["", "## Leaderboard", "",
             f"Final success: the mean of a run's last 3 evaluations. Env steps (CPU-hours) to {THRESHOLD}: the first "
             f"evaluation at which it and the next two average >= {THRESHOLD}. Each as IQM [95% stratified-bootstrap "
             "interval] over seeds; `never` where a seed did not get there.", ""]
    lines += [f"| task | row | family | seeds | final success | env steps to {THRESHOLD} | CPU-h to {THRESHOLD} | "
              "CPU-h per run | note |", "|---|---|---|---|---|---|---|---|---|"]
    for task in preset.tasks:
        for g in (g for g in groups if g.task == task):
            if not g.curves:
                lines.append(f"| {task} | {g.view.label} | {g.view.family} | 0 of {len(preset.seeds)} | - | - | - | - "
                             "| not run yet |")
                continue
            hours = g.cpu_hours()
            lines.append(f"| {task} | {g.view.label} | {g.view.family} | {_seeds(g, preset)} | "
                         f"{fmt_interval(g.final(), 'success', '-')} | {_reached(g, g.steps_to(), 'steps')} | "
                         f"{_reached(g, g.hours_to(), 'hours')} | {fmt_hours(hours)} | "
                         f"{_note(g, preset)} |")
    if any("(!)" in line for line in lines):
        lines += ["", "(!) fewer than 3 finished seeds: the interval is not to be trusted."]
    lines += ["", "Over 3 seeds the IQM cuts nothing from either end: it is their plain mean."]
    return lines


def short_board(groups: list[Group], preset: Preset) -> list[str]:
    """The leaderboard README.md and bench/RESULTS.md show (bench/leaderboard.py splices it in): per task, every
    row's final success, env steps to a sustained THRESHOLD and CPU-hours per run."""
    lines = [f"| task | row | family | seeds | final success | env steps to {THRESHOLD} | CPU-h per run |",
             "|---|---|---|---|---|---|---|"]
    for g in groups:
        if g.done:
            hours = g.cpu_hours()
            early = " (stopped early)" if preset.stops_early(g.task, g.row.name) else ""
            lines.append(f"| {g.task} | {g.view.label} | {g.view.family} | {_seeds(g, preset)} | "
                         f"{fmt_interval(g.final(), 'success', '-')} | {_reached(g, g.steps_to(), 'steps')} | "
                         f"{fmt_hours(hours)}{early} |")
    waiting = sum(1 for g in groups if not g.done)
    return lines + (["", f"{waiting} task x row pairs have no finished run yet."] if waiting else [])


def answer(groups: list[Group], preset: Preset) -> list[str]:
    """The mission's question answered off the leaderboard: per task, the best rows at equal env steps (the
    highest final success at the task's budget, ties together) and at equal CPU-hours (the fewest CPU-hours to
    a sustained THRESHOLD), and which families those are."""
    steps, hours, winners = [], [], {}
    for task in preset.tasks:
        full = [g for g in groups if g.task == task and g.done and not preset.stops_early(task, g.row.name)]
        if not full:
            continue
        top = max(g.final()["iqm"] or 0.0 for g in full)
        best = [g for g in full if (g.final()["iqm"] or 0.0) >= top - 1e-9]
        winners[task] = sorted({g.view.family for g in best})
        steps.append(f"{task}: {', '.join(g.view.label for g in best)} ({top:.2f})")
        reach = [g for g in full if g.hours_to()["iqm"] is not None]
        if reach:
            quick = min(reach, key=lambda g: g.hours_to()["iqm"])
            spent = fmt_hours(quick.hours_to()["iqm"])
            hours.append(f"{task}: {quick.view.label} ({quick.view.family}, {spent} CPU-h)")
        else:
            hours.append(f"{task}: no row within its budget")
    if not steps:
        return ["## The answer", "", "No run has finished yet."]
    partial = "" if all(len(g.done) == len(preset.seeds) for g in groups) else \
        " (read off the rows finished so far; the leaderboard says which are incomplete)"
    families = sorted({g.view.family for g in groups})
    ahead = ("So the family ahead at equal env steps is " +
             "; ".join(f"{' and '.join(f)} on {t}" for t, f in winners.items()) + f"{partial}."
             if len(families) > 1 else f"Every row here is {families[0]}: this grid compares no families{partial}.")
    return ["## The answer", "",
            f"At equal env steps (each task's budget) the highest final success is {'; '.join(steps)}. "
            f"At equal CPU-hours the fewest to a sustained {THRESHOLD} are {'; '.join(hours)}. " + ahead]


def protocol(groups: list[Group], preset: Preset) -> list[str]:
    """The protocol as the runs' own config.json files record it: budget, test interval, test episodes (the
    test interval the preset's, where a task has no run yet)."""
    lines = ["", "## Protocol", "", "| task | env | reward | budget (env steps) | a test every | test episodes |",
             "|---|---|---|---|---|---|"]
    for task in preset.tasks:
        t = TASKS[task]
        recorded = {(g.config.get("budget") or {}).get("eval_every") for g in groups if g.task == task and g.config}
        every = ", ".join(f"{e:,}" if e else "every epoch" for e in sorted(recorded, key=lambda e: e or 0))
        if not every:  # no run of the task yet: what the grid will give its runs
            every = planned_eval_every(preset, task)
        lines.append(f"| {task} | {t.env_id} | {t.reward_type} | {preset.task_steps(task):,} | {every} | "
                     f"{preset.n_test} |")
    trains = [t for g in groups if g.config for t in segments(g.config)]
    alone = trains and all(t.get("torch_threads") == 1 and t.get("n_workers") == 0 for t in trains)
    lines += ["", f"Seeds {list(preset.seeds)}. Every row of a task trains the same env steps, is tested at the "
              "same env steps with the same number of deterministic test episodes from the task's own resets, "
              "and starts its training episodes from the task's resets unless its name says otherwise. "
              + ("Each run used one torch thread with its envs in its own process. " if alone else "")
              + "CPU-hours are a run's own CPU time (its process's and its env workers'; wall time x CPUs for runs "
              "from before workers' CPU was counted that stepped envs in workers), so a busy machine does not "
              "inflate them."]
    if preset.until is not None:
        lines += ["", f"Each run stops at its first test with success >= {preset.until:g} (`until`): its curve and "
                  "its figures hold that reading to the end of the budget."]
    return lines


def planned_eval_every(preset: Preset, task: str) -> str:
    """The test interval the grid gives the task's runs (its own, or its rows' common epoch size), as the
    protocol table writes it; "-" where the grid cannot say."""
    try:
        return f"{eval_every(preset, task):,} (no run yet)"
    except UserError:
        return "-"


def row_settings(groups: list[Group], preset: Preset) -> list[str]:
    """Per row the settings set it ran with and every field that set, the row and the grid change from the
    agent's defaults (what a reader needs to rerun it)."""
    lines = ["", "## The rows' settings", "", "| row | agent | settings set | fields changed from the defaults |",
             "|---|---|---|---|"]
    seen = set()
    for g in groups:
        if g.row.name in seen or not g.config:
            continue
        seen.add(g.row.name)
        changed = changed_fields(g.config)
        fields = ", ".join(f"{k}={v}" for k, v in sorted(changed.items())) or "none"
        chosen = g.config.get("settings", "-")
        chosen += "" if g.config.get("settings_applied") else " (sets nothing on this task)"
        lines.append(f"| {g.row.name} | {g.config.get('agent')} | {chosen} | {fields} |")
    return lines


def aggregate(groups: list[Group], preset: Preset) -> list[str]:
    matrices = {v: m for v in dict.fromkeys(g.view.label for g in groups)
                if (m := final_matrix(groups, v, None, preset.tasks)) is not None}
    if len(preset.tasks) < 2 or not matrices:
        return []
    lines = ["", "## Over all tasks", "", "Final success, runs x tasks, IQM [95% interval stratified by task]:", "",
             "| row | IQM [95% CI] |", "|---|---|"]
    for label, m in matrices.items():
        lo, hi = stats.stratified_bootstrap_ci(m)
        lines.append(f"| {label} | {stats.iqm(m):.2f} [{lo:.2f}, {hi:.2f}] |")
    return lines


def improvement(groups: list[Group], preset: Preset) -> list[str]:
    """P(X > Y) of final success with its 95% interval, per task and averaged over the tasks: the grid's
    pair of rows (`improvement = ["X", "Y"]`; ["*", "Y"]: every row against Y), else every row against the
    grid's first."""
    labels = list(dict.fromkeys(g.view.label for g in groups))

    def of_row(name: str) -> list[str]:
        return [v for v in labels if any(g.view.label == v and g.row.name == name for g in groups)]

    if preset.improvement and preset.improvement[0] == "*":  # every row against the named one
        ys = of_row(preset.improvement[1])[:1]
        xs = [v for v in labels if v not in ys]
    elif preset.improvement:
        xs, ys = of_row(preset.improvement[0]), of_row(preset.improvement[1])[:1]
    else:
        xs, ys = labels[1:], labels[:1]
    lines = []
    for task in [*preset.tasks, None]:
        for y in ys:
            my = final_matrix(groups, y, task, preset.tasks)
            for x in xs:
                mx = final_matrix(groups, x, task, preset.tasks)
                if mx is not None and my is not None:
                    p, lo, hi = stats.probability_of_improvement_ci(mx, my)
                    lines.append(f"| {task or 'all tasks'} | {x} | {y} | {p:.2f} [{lo:.2f}, {hi:.2f}] |")
    if not lines:
        return []
    return ["", "## Probability of improvement", "", "P(X > Y) of final success: the chance a run of X beats a run "
            "of Y (ties a half), per task or averaged over tasks, with its 95% stratified-bootstrap interval.", "",
            "| task | X | Y | P(X > Y) [95% CI] |", "|---|---|---|---|", *lines]


def write_results(groups: list[Group], report_dir: Path) -> list[dict[str, Any]]:
    """results.csv: one line per run and test policy, with its group's IQM figures beside it."""
    results = []
    for g in groups:
        t = TASKS[g.task]
        final, steps = g.final(), g.steps_to()
        for c in g.curves:
            results.append({
                "task": g.task, "env": t.env_id, "reward": t.reward_type, "row": g.view.label,
                "agent": g.config.get("agent", g.row.agent), "family": g.view.family, "seed": c.seed,
                "finished": c.finished, "evaluations": len(c.steps), "env_steps": int(c.steps[-1]),
                "final_test_success": round(c.final, 4), f"steps_to_{THRESHOLD}": c.steps_to(),
                "max_single_reading": float(c.success.max()), "cpu_hours": round(c.cpu_hours(), 4),
                "n_seeds": len(g.done), "final_iqm": final["iqm"], "final_ci_lo": final["lo"],
                "final_ci_hi": final["hi"],
                f"steps_to_{THRESHOLD}_iqm": steps["iqm"], f"steps_to_{THRESHOLD}_ci_lo": steps["lo"],
                f"steps_to_{THRESHOLD}_ci_hi": steps["hi"],
            })
    with open(report_dir / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(results[0]) if results else ["task", "row", "seed"])
        w.writeheader()
        w.writerows(results)
    return results
