"""Statistics over seeds as rliable does them (Agarwal et al. 2021), in numpy.

Scores are a matrix (runs, tasks) per agent. The interquartile mean (IQM) is the mean of the middle
half of all scores (a quarter cut from each end, as scipy's trim_mean(0.25)); its 95% interval comes
from a stratified bootstrap: runs resampled with replacement within each task, independently.
Performance profiles give the fraction of runs scoring above each threshold; the probability of
improvement P(X > Y) is the Mann-Whitney statistic per task (ties count a half), averaged over tasks.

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


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y): per task the chance a run of X beats a run of Y (ties half), averaged over tasks.
    x (runs_x, tasks), y (runs_y, tasks)."""
    x, y = np.atleast_2d(np.asarray(x, np.float64)), np.atleast_2d(np.asarray(y, np.float64))
    if x.shape[0] == 1 and x.shape[1] > 1 and y.shape[1] == 1:  # 1-d inputs: runs of one task
        x, y = x.T, y.T
    per_task = [((a[:, None] > b[None, :]) + 0.5 * (a[:, None] == b[None, :])).mean()
                for a, b in zip(x.T, y.T)]
    return float(np.mean(per_task))


def summary(values: list[float], seed: int = 0) -> dict[str, float]:
    """IQM and its 95% stratified-bootstrap interval of one task's per-seed values, and the seed count."""
    v = np.asarray(values, np.float64)
    lo, hi = stratified_bootstrap_ci(v[:, None], seed=seed)
    return {"iqm": iqm(v), "ci_lo": lo, "ci_hi": hi, "n": float(v.size)}
