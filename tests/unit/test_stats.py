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


def test_probability_of_improvement_of_one_task_given_as_1d_runs():
    # [1, 3] vs [2, 0]: 1 beats 0, 3 beats 2 and 0, 1 loses to 2: 3 of 4 pairs
    assert stats.probability_of_improvement([1.0, 3.0], [2.0, 0.0]) == pytest.approx(0.75)
    assert stats.probability_of_improvement(np.array([1.0, 3.0]), np.array([2.0, 0.0, 5.0])) == pytest.approx(0.5)


def test_probability_of_improvement_interval_brackets_the_estimate():
    x, y = np.array([0.9, 0.8, 1.0, 0.7]), np.array([0.1, 0.95, 0.3, 0.2])
    p, lo, hi = stats.probability_of_improvement_ci(x, y)
    assert p == pytest.approx(stats.probability_of_improvement(x, y)) and lo <= p <= hi and lo < hi
    p, lo, hi = stats.probability_of_improvement_ci(np.ones(3), np.zeros(3))
    assert p == lo == hi == 1.0


def test_sustained_figures_need_three_evaluations():
    steps = np.arange(1, 7) * 10_000
    lucky = [0.3, 0.9, 0.4, 0.5, 0.8, 0.85]  # one 0.9 reading: never a sustained 0.9
    assert stats.steps_to(0.9, steps, lucky) is None
    assert stats.steps_to(0.55, steps, lucky) == 20_000  # (0.3 + 0.9 + 0.4) / 3 < 0.55 <= (0.9 + 0.4 + 0.5) / 3
    assert stats.steps_to(0.9, steps, [0.5, 0.9, 0.9, 0.9, 0.6, 0.6]) == 20_000
    assert stats.steps_to(0.5, steps[:2], [1.0, 1.0]) is None  # two readings are no window
    assert stats.final_success(lucky) == pytest.approx((0.5 + 0.8 + 0.85) / 3)
    assert stats.final_success([0.7]) == 0.7


def test_performance_profile_band_holds_the_profile():
    scores = np.array([[0.1, 0.5], [0.9, 1.0], [0.6, 0.7]])
    taus = np.linspace(0, 1, 11)
    lo, hi = stats.performance_profile_band(scores, taus, n_boot=300)
    prof = stats.performance_profile(scores, taus)
    assert np.all(lo <= prof) and np.all(prof <= hi) and np.any(lo < hi)
