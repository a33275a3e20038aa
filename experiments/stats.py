"""Statistics over seeds as rliable does them (Agarwal et al. 2021), in numpy.

Scores are a matrix (runs, tasks) per agent. The interquartile mean (IQM) is the mean of the middle
half of all scores (a quarter cut from each end, as scipy's trim_mean(0.25)); its 95% interval comes
from a stratified bootstrap: runs resampled with replacement within each task, independently.
Performance profiles give the fraction of runs scoring above each threshold; the probability of
improvement P(X > Y) is the Mann-Whitney statistic per task (ties count a half), averaged over tasks.
A run's own figures are sustained ones: its final success is the mean of its last three evaluations, and
its env steps to a level the first evaluation at which it and the next two average at least that level.

rliable itself is not a dependency: it pulls arch, pandas and seaborn for what these ~60 lines do.
"""

from __future__ import annotations

import numpy as np

N_BOOT = 2000
"""bootstrap resamples per interval"""


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean of all entries: sorted, int(n/4) cut from each end, the rest averaged."""
    return float(_iqm_rows(np.asarray(scores, np.float64).reshape(1, -1))[0])


def _iqm_rows(x: np.ndarray) -> np.ndarray:
    """The IQM of every row of x (R, n) at once. -> (R,)."""
    x = np.sort(x, axis=1)
    cut = int(0.25 * x.shape[1])
    return x[:, cut: x.shape[1] - cut].mean(1)


def stratified_bootstrap_ci(scores: np.ndarray, n_boot: int = N_BOOT, seed: int = 0,
                            level: float = 0.95) -> tuple[float, float]:
    """Percentile interval of the IQM over resamples of runs within each task. scores (runs, tasks)."""
    scores = np.asarray(scores, np.float64)
    if scores.ndim == 1:
        scores = scores[:, None]
    rng = np.random.default_rng(seed)
    n, k = scores.shape
    idx = rng.integers(0, n, size=(n_boot, n, k))  # a resample per task column
    draws = _iqm_rows(scores[idx, np.arange(k)].reshape(n_boot, n * k))  # all resamples in one sort
    # no interpolation between draws: scores may be inf (a seed that never reached a threshold)
    lo, hi = np.quantile(draws, [(1 - level) / 2, (1 + level) / 2], method="inverted_cdf")
    return float(lo), float(hi)


def performance_profile(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """Fraction of all runs (every task) whose score exceeds each tau. -> (len(taus),)."""
    x = np.asarray(scores, np.float64).ravel()
    return (x[None, :] > np.asarray(taus)[:, None]).mean(1)


def _runs_by_tasks(x: np.ndarray) -> np.ndarray:
    """Scores as (runs, tasks): a 1-d input holds the runs of one task."""
    x = np.asarray(x, np.float64)
    return x[:, None] if x.ndim == 1 else x


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y): per task the chance a run of X beats a run of Y (ties half), averaged over tasks.
    x (runs_x, tasks), y (runs_y, tasks); 1-d inputs are the runs of one task."""
    x, y = _runs_by_tasks(x), _runs_by_tasks(y)
    per_task = [((a[:, None] > b[None, :]) + 0.5 * (a[:, None] == b[None, :])).mean()
                for a, b in zip(x.T, y.T)]
    return float(np.mean(per_task))


def probability_of_improvement_ci(x: np.ndarray, y: np.ndarray, n_boot: int = N_BOOT, seed: int = 0,
                                  level: float = 0.95) -> tuple[float, float, float]:
    """P(X > Y) and its percentile interval over stratified bootstrap resamples: the runs of X and of Y
    resampled with replacement within each task, independently. -> (p, lo, hi)."""
    x, y = _runs_by_tasks(x), _runs_by_tasks(y)
    rng = np.random.default_rng(seed)
    k = x.shape[1]
    xs = x[rng.integers(0, x.shape[0], size=(n_boot, x.shape[0], k)), np.arange(k)]  # (n_boot, runs_x, k)
    ys = y[rng.integers(0, y.shape[0], size=(n_boot, y.shape[0], k)), np.arange(k)]
    wins = (xs[:, :, None, :] > ys[:, None, :, :]) + 0.5 * (xs[:, :, None, :] == ys[:, None, :, :])
    draws = wins.mean(axis=(1, 2)).mean(axis=1)  # per resample: the mean over tasks of per-task P
    lo, hi = np.quantile(draws, [(1 - level) / 2, (1 + level) / 2], method="inverted_cdf")
    return probability_of_improvement(x, y), float(lo), float(hi)


def performance_profile_band(scores: np.ndarray, taus: np.ndarray, n_boot: int = N_BOOT, seed: int = 0,
                             level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """The percentile band of the performance profile over stratified bootstrap resamples of the runs within
    each task. scores (runs, tasks) -> lo, hi, each (len(taus),)."""
    scores = _runs_by_tasks(scores)
    rng = np.random.default_rng(seed)
    n, k = scores.shape
    draws = scores[rng.integers(0, n, size=(n_boot, n, k)), np.arange(k)].reshape(n_boot, -1)
    profiles = (draws[:, None, :] > np.asarray(taus)[None, :, None]).mean(2)  # (n_boot, len(taus))
    lo, hi = np.quantile(profiles, [(1 - level) / 2, (1 + level) / 2], axis=0, method="inverted_cdf")
    return lo, hi


SUSTAIN = 3
"""evaluations a level must hold for: a figure one lucky reading cannot make"""


def final_success(success: np.ndarray) -> float:
    """The mean of the last SUSTAIN evaluations (of all of them when there are fewer). success (n,)."""
    return float(np.mean(np.asarray(success, np.float64)[-SUSTAIN:]))


def steps_to(level: float, steps: np.ndarray, success: np.ndarray) -> float | None:
    """The first evaluation point whose mean with the next SUSTAIN - 1 evaluations is >= level (a sustained
    level), in env steps; None if no such window. steps, success (n,)."""
    s = np.asarray(success, np.float64)
    if s.size < SUSTAIN:
        return None
    means = np.convolve(s, np.ones(SUSTAIN) / SUSTAIN, mode="valid")  # (n - SUSTAIN + 1,)
    hit = np.flatnonzero(means >= level - 1e-9)
    return float(steps[hit[0]]) if hit.size else None


def summary(values: list[float], seed: int = 0) -> dict[str, float]:
    """IQM and its 95% stratified-bootstrap interval of one task's per-seed values, and the seed count."""
    v = np.asarray(values, np.float64)
    lo, hi = stratified_bootstrap_ci(v[:, None], seed=seed)
    return {"iqm": iqm(v), "ci_lo": lo, "ci_hi": hi, "n": float(v.size)}
