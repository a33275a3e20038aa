"""The report's statistics against values worked out by hand on small fixed tables."""

import numpy as np
import pytest

from experiments import stats


def test_iqm_cuts_a_quarter_from_each_end():
    assert stats.iqm([0.0, 1.0, 2.0, 100.0]) == 1.5  # int(4/4)=1 cut each end: mean(1, 2)
    assert stats.iqm([0.2, 0.4, 0.9]) == pytest.approx(0.5)  # int(0.75)=0: plain mean of 3 seeds
    assert stats.iqm(np.array([[1, 9], [2, 8], [3, 7], [4, 6]])) == 5.0  # 8 scores, 2 cut each end: 3,4,6,7


def test_bootstrap_interval_brackets_and_collapses():
    lo, hi = stats.stratified_bootstrap_ci(np.full((5, 2), 0.7))
    assert lo == hi == pytest.approx(0.7)
    scores = np.array([[0.0, 1.0], [0.5, 1.0], [1.0, 1.0]])
    lo, hi = stats.stratified_bootstrap_ci(scores)
    assert 0.5 <= lo <= stats.iqm(scores) <= hi <= 1.0
    # task 2 is constant, so every resample keeps its three 1.0s: the IQM of 6 cuts 1 each end
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.5)  # worst resample: 0,0,0 | 1,1,1 -> mean(0,0,1,1)


def test_performance_profile_counts_runs_above_each_tau():
    prof = stats.performance_profile(np.array([[0.1, 0.5], [0.9, 1.0]]), np.array([0.0, 0.5, 0.95]))
    np.testing.assert_allclose(prof, [1.0, 0.5, 0.25])


def test_probability_of_improvement_by_hand():
    # task 1: x beats y in 3 of 4 pairs; task 2: all ties -> 0.5; mean 0.625
    x = np.array([[0.9, 0.5], [0.5, 0.5]])
    y = np.array([[0.2, 0.5], [0.7, 0.5]])
    assert stats.probability_of_improvement(x, y) == pytest.approx((0.75 + 0.5) / 2)
    assert stats.probability_of_improvement(y, x) == pytest.approx(1 - 0.625)


def test_summary_of_one_task():
    s = stats.summary([0.8, 0.9, 1.0])
    assert s["iqm"] == pytest.approx(0.9) and s["n"] == 3 and s["ci_lo"] <= 0.9 <= s["ci_hi"]
