"""Turn a grid's run folders into results.csv, report.md (the thesis's table) and success.png."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from experiments import stats
from experiments.grid import cell_dir, cells
from experiments.presets import Preset
from testbed.registry import get_agent
from testbed.runs import read_config, read_metrics
from testbed.tasks import TASKS
from testbed.types import Budget

THRESHOLD = 0.9
FAMILY_COLOURS = {"model-free": "tab:blue", "model-based": "tab:red", "imitation": "tab:green",
                  "rl+demos": "tab:purple"}
"""one colour per family in success.png; agents of a family differ by marker and line style"""
MARKERS = ("o", "s", "^", "D", "v", "P")
STYLES = ("-", "--", ":", "-.")


def run_summary(rows: list[dict[str, float]]) -> dict[str, float | None]:
    """Max test success, the first epoch it was reached, final success, env steps to THRESHOLD."""
    s = np.array([r["test_success_rate"] for r in rows])
    first = int(np.argmax(s))
    hit = np.flatnonzero(s >= THRESHOLD)
    return {
        "epochs": len(rows),
        "env_steps": rows[-1]["env_steps"],
        "max_test_success": float(s.max()),
        "epoch_of_max": rows[first]["epoch"],
        "final_test_success": float(s[-1]),
        "steps_to_0.9": rows[hit[0]]["env_steps"] if hit.size else None,
        "wall_s": rows[-1]["wall_s"],
    }


def _curves(preset: Preset, report_dir: Path) -> dict[tuple[str, str], list[list[dict[str, float]]]]:
    out: dict[tuple[str, str], list[list[dict[str, float]]]] = {}
    for task, agent, seed in cells(preset):
        rows = read_metrics(cell_dir(report_dir, task, agent, seed))
        if rows:
            out.setdefault((task, agent), []).append(rows)
    if preset.until is not None:
        out = {key: hold_stopped(runs, preset.until, preset.budget()) for key, runs in out.items()}
    return out


def hold_stopped(runs: list[list[dict[str, float]]], until: float, budget: Budget) -> list[list[dict[str, float]]]:
    """Runs that stopped early at test success >= until, holding their last success over the longest run's
    epochs and then at one more point at the end of the budget; the other runs as they are."""
    longest = max(runs, key=len)
    tail = longest[-1]
    per_epoch = tail["env_steps"] / max(1, tail["epoch"])
    end = ({"epoch": math.ceil(budget.env_steps / per_epoch) if per_epoch else tail["epoch"],
            "env_steps": budget.env_steps} if budget.env_steps
           else {"epoch": budget.epochs or tail["epoch"], "env_steps": per_epoch * (budget.epochs or tail["epoch"])})
    beyond = [{**tail, **end}] if end["env_steps"] > tail["env_steps"] or end["epoch"] > tail["epoch"] else []
    out = []
    for r in runs:
        last = r[-1]["test_success_rate"]
        held = [{**row, "test_success_rate": last} for row in longest[len(r):] + beyond] if last >= until else []
        out.append(r + held)
    return out


def group_stats(results: list[dict], task: str, agent: str) -> dict[str, float | None]:
    """IQM and 95% stratified-bootstrap interval over seeds of final and best test success and of the env
    steps to THRESHOLD (a seed that never got there counts as never: inf, shown as not reached)."""
    rs = [r for r in results if r["task"] == task and r["agent"] == agent]
    out: dict[str, float | None] = {"n_seeds": float(len(rs))}
    for key, col in (("final", "final_test_success"), ("best", "max_test_success"), ("steps_to_0.9", "steps_to_0.9")):
        values = [np.inf if r[col] is None else float(r[col]) for r in rs]
        s = stats.summary(values)
        for part in ("iqm", "ci_lo", "ci_hi"):
            out[f"{key}_{part}"] = None if not np.isfinite(s[part]) else s[part]
    return out


def write_results(preset: Preset, report_dir: Path) -> list[dict]:
    results = []
    for task, agent, seed in cells(preset):
        rows = read_metrics(cell_dir(report_dir, task, agent, seed))
        if rows:
            t = TASKS[task]
            results.append({"task": task, "env": t.env_id, "reward": t.reward_type, "agent": agent, "seed": seed,
                            **run_summary(rows)})
    groups = {(r["task"], r["agent"]) for r in results}
    by_group = {g: group_stats(results, *g) for g in groups}
    results = [{**r, **by_group[(r["task"], r["agent"])]} for r in results]
    with open(report_dir / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(results[0]))
        w.writeheader()
        w.writerows(results)
    return results


def _mean_curve(runs: list[list[dict[str, float]]], x: str = "epoch") -> tuple[np.ndarray, np.ndarray]:
    """x (first run's epoch or env_steps) (n,) and test success (seeds, n) over the epochs all seeds have."""
    n = min(len(r) for r in runs)
    s = np.array([[row["test_success_rate"] for row in r[:n]] for r in runs])
    return np.array([row[x] for row in runs[0][:n]]), s


def write_markdown(preset: Preset, report_dir: Path, results: list[dict]) -> None:
    curves = _curves(preset, report_dir)
    budget = f"{preset.steps} env steps" if preset.steps else f"{preset.epochs} epochs"
    lines = [f"# Comparison: preset `{preset.name}`", "", preset.summary, "",
             f"Seeds {list(preset.seeds)}, {budget} per run, {THRESHOLD:.0%} threshold. "
             "Test success is the success rate of the deterministic policy over the test episodes after each epoch.",
             *([f"Each run stops at its first epoch with test success >= {preset.until:g} (`until`): its final "
                "success is that epoch's (over that epoch's test episodes only), and its curve holds it to the end "
                "of the budget."] if preset.until is not None else []),
             "", "## Max test success rate (epoch first reached), seed-mean curve", ""]
    lines += ["| agent | family | " + " | ".join(preset.tasks) + " |", "|---" * (len(preset.tasks) + 2) + "|"]
    for agent in preset.agents:
        cellv = []
        for task in preset.tasks:
            if (task, agent) not in curves:
                cellv.append("-")
                continue
            epochs, s = _mean_curve(curves[(task, agent)])
            m = s.mean(0)
            cellv.append(f"{m.max():.2f} ({int(epochs[int(np.argmax(m))])})")
        lines.append(f"| {agent} | {get_agent(agent).family} | " + " | ".join(cellv) + " |")
    lines += ["", "## Final test success (mean ± std over seeds) and env steps to 0.9 (median of seeds that got there)",
              "", "| task | agent | final success | steps to 0.9 | seeds reaching 0.9 | wall s (mean) |",
              "|---|---|---|---|---|---|"]
    for task in preset.tasks:
        for agent in preset.agents:
            rs = [r for r in results if r["task"] == task and r["agent"] == agent]
            if not rs:
                continue
            final = np.array([r["final_test_success"] for r in rs])
            hits = [r["steps_to_0.9"] for r in rs if r["steps_to_0.9"] is not None]
            steps = f"{int(np.median(hits))}" if hits else "not reached"
            lines.append(f"| {task} | {agent} | {final.mean():.2f} ± {final.std():.2f} | {steps} | "
                         f"{len(hits)}/{len(rs)} | {np.mean([r['wall_s'] for r in rs]):.0f} |")
    lines += _stats_section(preset, results)
    lines += _aids(preset, report_dir)
    lines += ["", "![test success against env steps: IQM over seeds, shaded 95% interval](success.png)", "",
              "![performance profile of final test success over all tasks](profiles.png)", "",
              "Files: `results.csv` (one row per run), `runs/<task>__<agent>__<seed>/metrics.csv` (one row per epoch)."]
    (report_dir / "report.md").write_text("\n".join(lines) + "\n")


def _aids(preset: Preset, report_dir: Path) -> list[str]:
    """A line naming the cells whose training episodes partly started with the object grasped
    (`grasp_starts`): their test episodes are like every other cell's, their training starts are not."""
    aided = {}
    for task, agent, seed in cells(preset):
        run_dir = cell_dir(report_dir, task, agent, seed)
        if (run_dir / "config.json").exists():
            share = read_config(run_dir).get("train", {}).get("grasp_starts", 0.0)
            if share:
                aided[(task, agent)] = share
    if not aided:
        return []
    named = ", ".join(f"{agent} on {task} (grasp_starts={share:g})" for (task, agent), share in sorted(aided.items()))
    return ["", f"Training aid: {named} started that share of its training episodes with the object held in the "
            "gripper (testbed/grasp.py); test episodes start from plain resets in every cell."]


def _fmt(r: dict, key: str, digits: int = 2) -> str:
    iqm, lo, hi = r[f"{key}_iqm"], r[f"{key}_ci_lo"], r[f"{key}_ci_hi"]
    if iqm is None:
        return "not reached"

    def fmt(v: float | None) -> str:
        return "inf" if v is None else f"{v:,.{digits}f}"

    return f"{fmt(iqm)} [{fmt(lo)}, {fmt(hi)}]"


def _stats_section(preset: Preset, results: list[dict]) -> list[str]:
    """Per task and agent IQM [95% CI] over seeds; the aggregate over tasks; probabilities of improvement."""
    lines = ["", "## Over seeds, as rliable reports: IQM [95% stratified-bootstrap interval]", "",
             "| task | agent | seeds | final success | best success | env steps to 0.9 |", "|---|---|---|---|---|---|"]
    few = mean_only = False
    for task in preset.tasks:
        for agent in preset.agents:
            r = next((x for x in results if x["task"] == task and x["agent"] == agent), None)
            if r is None:
                continue
            n = int(r["n_seeds"])
            few |= n < 3
            mean_only |= n < 4
            lines.append(f"| {task} | {agent} | {n}{' (!)' if n < 3 else ''} | {_fmt(r, 'final')} | "
                         f"{_fmt(r, 'best')} | {_fmt(r, 'steps_to_0.9', 0)} |")
    if few:
        lines += ["", "(!) fewer than 3 seeds: the interval is not to be trusted; run more seeds (`--seeds 0-4`)."]
    if mean_only:
        lines += ["", "Over fewer than 4 seeds the IQM cuts nothing from either end: it is the plain mean."]
    matrices = final_matrices(preset, results)
    if len(preset.tasks) > 1 and matrices:
        lines += ["", "Aggregate over tasks (final success, runs x tasks, stratified by task):", "",
                  "| agent | IQM [95% CI] |", "|---|---|"]
        for agent, m in matrices.items():
            lo, hi = stats.stratified_bootstrap_ci(m)
            lines.append(f"| {agent} | {stats.iqm(m):.2f} [{lo:.2f}, {hi:.2f}] |")
    pairs = [(a, b) for a, b in improvement_pairs(preset) if a in matrices and b in matrices]
    if pairs:
        lines += ["", "Probability of improvement P(X > Y) of final success (per task, averaged over tasks):", "",
                  "| X | Y | P(X > Y) |", "|---|---|---|"]
        lines += [f"| {a} | {b} | {stats.probability_of_improvement(matrices[a], matrices[b]):.2f} |" for a, b in pairs]
    return lines


def final_matrices(preset: Preset, results: list[dict]) -> dict[str, np.ndarray]:
    """Per agent its final test success as (seeds, tasks), for the agents that ran every task with the
    same number of seeds (the stratified statistics need a full matrix)."""
    out = {}
    for agent in preset.agents:
        cols = [[r["final_test_success"] for r in results if r["agent"] == agent and r["task"] == t]
                for t in preset.tasks]
        if cols and all(cols) and len({len(c) for c in cols}) == 1:
            out[agent] = np.array(cols, np.float64).T
    return out


def improvement_pairs(preset: Preset) -> list[tuple[str, str]]:
    """The named pair of the grid (`improvement = ["X", "Y"]`), else every agent against the grid's first."""
    if preset.improvement:
        return [(preset.improvement[0], preset.improvement[1])]
    return [(a, preset.agents[0]) for a in preset.agents[1:]]


def plot_profiles(preset: Preset, report_dir: Path, results: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    taus = np.linspace(0.0, 1.0, 101)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for agent, m in final_matrices(preset, results).items():
        family = get_agent(agent).family
        ax.plot(taus, stats.performance_profile(m, taus), color=FAMILY_COLOURS.get(family, "tab:gray"),
                label=f"{agent} ({family})")
    ax.set_xlabel("final test success threshold tau")
    ax.set_ylabel("fraction of runs > tau")
    ax.set_title(f"performance profile, {len(preset.tasks)} task(s)")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.savefig(report_dir / "profiles.png", dpi=100, bbox_inches="tight")
    plt.close(fig)


def iqm_curve(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IQM over seeds at each epoch and its 95% bootstrap interval. s (seeds, n) -> three (n,)."""
    mid = np.array([stats.iqm(s[:, j]) for j in range(s.shape[1])])
    ci = np.array([stats.stratified_bootstrap_ci(s[:, j], n_boot=500) for j in range(s.shape[1])])
    return mid, ci[:, 0], ci[:, 1]


def plot(preset: Preset, report_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = _curves(preset, report_dir)
    n = len(preset.tasks)
    cols = min(n, 4)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.2 * rows), squeeze=False, sharey=True)
    rank: dict[str, int] = {}  # an agent's place within its family: its marker and line style
    for agent in preset.agents:
        family = get_agent(agent).family
        rank[agent] = sum(get_agent(a).family == family for a in rank)
    for ax, task in zip(axes.flat, preset.tasks):
        for agent in preset.agents:
            if (task, agent) not in curves:
                continue
            family, k = get_agent(agent).family, rank[agent]
            colour = FAMILY_COLOURS.get(family, "tab:gray")
            steps, s = _mean_curve(curves[(task, agent)], "env_steps")
            if steps.max() == 0:  # learns from demos only (bc): its best success as a level
                ax.axhline(s.mean(0).max(), color=colour, linestyle=STYLES[k % len(STYLES)],
                           label=f"{agent} ({family}, no env steps)")
                continue
            mid, lo, hi = iqm_curve(s)
            ax.plot(steps, mid, color=colour, linestyle=STYLES[k % len(STYLES)],
                    marker=MARKERS[k % len(MARKERS)], markersize=7 - 1.5 * (k % 3),
                    label=f"{agent} ({family}, {s.shape[0]} seed{'s' if s.shape[0] > 1 else ''})")
            ax.fill_between(steps, lo, hi, color=colour, alpha=0.15)
        ax.set_title(task)
        ax.set_xlabel("env steps")
        ax.set_ylim(-0.05, 1.05)
    for ax in axes.flat[n:]:
        ax.axis("off")
    axes[0][0].set_ylabel("test success rate (IQM over seeds)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    fig.savefig(report_dir / "success.png", dpi=100, bbox_inches="tight")
    plt.close(fig)


def write_report(preset: Preset, report_dir: Path) -> None:
    results = write_results(preset, report_dir)
    write_markdown(preset, report_dir, results)
    plot(preset, report_dir)
    plot_profiles(preset, report_dir, results)
