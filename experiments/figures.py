"""The report's figures, as PNG, SVG and PDF: success curves per task (IQM over seeds with its 95% band at
the common evaluation points, a line at 0.9) and the performance profile over all tasks with its band.
A row keeps its colour in every panel; its family is its line style."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments import stats
from experiments.presets import Preset
from experiments.results import THRESHOLD, Group, final_matrix

FAMILY_STYLES = {"model-free": "-", "model-based": "--", "imitation": ":", "rl+demos": "-."}
"""line style per family; colours tell the rows apart"""
FORMATS = ("png", "svg", "pdf")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams["svg.hashsalt"] = "testbed"  # the same files for the same data (ids in the SVG)
    plt.rcParams["pdf.compression"] = 6
    return plt


def colours(labels: list[str]) -> dict[str, tuple[float, ...]]:
    """A fixed colour per row label, in the grid's order: tab20's dark shades, then its light ones."""
    import matplotlib

    tab = matplotlib.colormaps["tab20"].colors
    palette = [tab[i] for i in (*range(0, 20, 2), *range(1, 20, 2))]
    return {label: palette[i % len(palette)] for i, label in enumerate(labels)}


def steps_label(x: float, _pos: object = None) -> str:
    """Readable env-step ticks: 0, 50k, 1.5M."""
    if x >= 1e6:
        return f"{x / 1e6:g}M"
    return f"{x / 1e3:g}k" if x else "0"


def iqm_band(success: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IQM over seeds at each point and its 95% bootstrap interval. success (seeds, n) -> three (n,)."""
    mid = np.array([stats.iqm(success[:, j]) for j in range(success.shape[1])])
    ci = np.array([stats.stratified_bootstrap_ci(success[:, j], n_boot=500) for j in range(success.shape[1])])
    return mid, ci[:, 0], ci[:, 1]


def _save(fig, report_dir: Path, stem: str) -> None:
    for ext in FORMATS:
        meta = {"CreationDate": None} if ext == "pdf" else ({"Date": None} if ext == "svg" else {})
        fig.savefig(report_dir / f"{stem}.{ext}", dpi=110, bbox_inches="tight", metadata=meta)


def plot_curves(groups: list[Group], preset: Preset, report_dir: Path) -> None:
    plt = _pyplot()
    from matplotlib.ticker import FuncFormatter

    labels = list(dict.fromkeys(g.view.label for g in groups))
    colour = colours(labels)
    n = len(preset.tasks)
    cols = min(n, 2 if n == 4 else 3)
    nrows = (n + cols - 1) // cols
    fig, axes = plt.subplots(nrows, cols, figsize=(5.2 * cols, 3.6 * nrows), squeeze=False, sharey=True)
    handles = {}
    for ax, task in zip(axes.flat, preset.tasks):
        ax.axhline(THRESHOLD, color="0.6", linewidth=0.8, zorder=0)
        for g in (g for g in groups if g.task == task and g.curves):
            style, c = FAMILY_STYLES.get(g.view.family, "-"), colour[g.view.label]
            runs = g.done or g.curves
            if all(r.steps[-1] == 0 for r in runs):  # learns from demos only (bc): its final level
                line = ax.axhline(stats.iqm([r.final for r in runs]), color=c, linestyle=style, linewidth=1.4)
            else:
                k = min(len(r.steps) for r in runs)  # the evaluation points every seed has
                success = np.array([r.success[:k] for r in runs])
                mid, lo, hi = iqm_band(success)
                (line,) = ax.plot(runs[0].steps[:k], mid, color=c, linestyle=style, linewidth=1.4)
                ax.fill_between(runs[0].steps[:k], lo, hi, color=c, alpha=0.12, linewidth=0)
                if preset.stops_early(task, g.row.name):
                    ax.plot(runs[0].steps[k - 1], mid[-1], marker="x", color=c, markersize=7)
            handles[g.view.label] = line
        ax.set_title(task, fontsize=10)
        ax.set_xlabel("env steps")
        ax.xaxis.set_major_formatter(FuncFormatter(steps_label))
        ax.set_xlim(0, preset.task_steps(task))
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.25)
    for ax in axes.flat[n:]:
        ax.axis("off")
    for row in axes:
        row[0].set_ylabel("test success (IQM over seeds)")
    fig.legend([handles[v] for v in labels if v in handles], [f"{v} ({_family(groups, v)})" for v in labels
                if v in handles], fontsize=7.5, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=2, frameon=False)
    fig.suptitle(f"{preset.name}: IQM test success, 95% band; x: stopped early; grey line: {THRESHOLD}", fontsize=10)
    fig.tight_layout()
    _save(fig, report_dir, "success")
    plt.close(fig)


def _family(groups: list[Group], label: str) -> str:
    return next(g.view.family for g in groups if g.view.label == label)


def plot_profiles(groups: list[Group], preset: Preset, report_dir: Path) -> None:
    """The fraction of runs (every task) with final success above tau, with its bootstrap band."""
    plt = _pyplot()
    labels = list(dict.fromkeys(g.view.label for g in groups))
    colour = colours(labels)
    taus = np.linspace(0.0, 1.0, 101)
    fig, ax = plt.subplots(figsize=(6, 4))
    for label in labels:
        m = final_matrix(groups, label, None, preset.tasks)
        if m is None:
            continue
        lo, hi = stats.performance_profile_band(m, taus, n_boot=500)
        ax.plot(taus, stats.performance_profile(m, taus), color=colour[label],
                linestyle=FAMILY_STYLES.get(_family(groups, label), "-"), label=f"{label} ({_family(groups, label)})")
        ax.fill_between(taus, lo, hi, color=colour[label], alpha=0.1, linewidth=0)
    ax.set_xlabel("final test success threshold tau")
    ax.set_ylabel("fraction of runs > tau")
    ax.set_title(f"performance profile over {len(preset.tasks)} task(s), 95% band", fontsize=10)
    ax.grid(alpha=0.25)
    if ax.lines:
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False)
    _save(fig, report_dir, "profiles")
    plt.close(fig)
