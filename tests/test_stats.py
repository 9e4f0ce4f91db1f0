"""Interval estimates against brute force: the IQM by hand, the bootstrap's intervals against the exact
bootstrap distribution (every resample enumerated), the probability of improvement by a double loop."""

import itertools

import numpy as np
import pytest
import scipy.stats

from ampo_jax import stats


def exact_interval(samples, statistic, confidence=0.95):
    """The exact percentile bootstrap interval: ``statistic`` on every resample of every sample
    (all equally likely), then its quantiles."""
    per_sample = [list(itertools.product(s, repeat=len(s))) for s in samples]
    values = np.array([statistic(*[np.array(r) for r in combo]) for combo in itertools.product(*per_sample)])
    a = (1 - confidence) / 2
    return np.quantile(values, a), np.quantile(values, 1 - a), values


def test_iqm_is_the_mean_of_the_middle_half():
    x = np.array([5.0, -1.0, 100.0, 3.0, 2.0, 8.0, 0.0, 7.0])
    assert stats.iqm(x) == pytest.approx(np.mean(np.sort(x)[2:6]))
    assert stats.iqm([1.0, 2.0, 9.0]) == pytest.approx(4.0)  # fewer than 4: nothing trimmed


def test_auc_is_each_return_over_its_steps():
    assert stats.auc([10, 20, 30], [250, 500, 750]) == pytest.approx(20.0)  # equal epochs: the mean
    assert stats.auc([10, 40], [100, 400]) == pytest.approx((10 * 100 + 40 * 300) / 400)


def test_bootstrap_interval_matches_the_exact_bootstrap_distribution():
    x = np.array([12.0, 80.0, 35.0, 1000.0, 990.0])
    lo, hi = stats.bootstrap_ci(x)
    exact_lo, exact_hi, values = exact_interval([x], lambda r: stats.iqm(r))
    # the 10,000 resamples' quantiles fall between the exact distribution's neighbouring quantiles
    assert np.quantile(values, 0.015) <= lo <= np.quantile(values, 0.035), (lo, exact_lo)
    assert np.quantile(values, 0.965) <= hi <= np.quantile(values, 0.985), (hi, exact_hi)
    assert stats.bootstrap_ci(x) == (lo, hi)  # seeded: the same data, the same interval
    assert stats.bootstrap_ci([1000.0, 1000.0, 1000.0]) == (1000.0, 1000.0)
    assert stats.bootstrap_ci([7.0]) == (7.0, 7.0)


def test_probability_of_improvement_is_the_pairwise_count():
    x, y = np.array([3.0, 5.0, 5.0, 9.0]), np.array([5.0, 1.0, 4.0])
    by_loop = np.mean([1.0 if a > b else 0.5 if a == b else 0.0 for a in x for b in y])
    assert stats.probability_of_improvement(x, y) == pytest.approx(by_loop)
    u = scipy.stats.mannwhitneyu(x, y).statistic
    assert stats.probability_of_improvement(x, y) == pytest.approx(u / (len(x) * len(y)))
    p, lo, hi = stats.improvement_ci(x, y)
    assert p == pytest.approx(by_loop) and 0.0 <= lo <= p <= hi <= 1.0
    exact_lo, exact_hi, values = exact_interval([x, y], stats.probability_of_improvement)
    assert np.quantile(values, 0.01) <= lo <= np.quantile(values, 0.04)
    assert np.quantile(values, 0.96) <= hi <= np.quantile(values, 0.99)
    assert stats.improvement_ci([1000.0] * 3, [1000.0] * 3) == (0.5, 0.5, 0.5)


def test_stratified_bootstrap_resamples_within_each_task():
    tasks = [np.array([0.0, 10.0]), np.array([100.0, 101.0, 130.0])]
    lo, hi = stats.stratified_bootstrap_ci(tasks, statistic=lambda v, axis: np.mean(v, axis=axis))
    exact_lo, exact_hi, values = exact_interval(tasks, lambda a, b: np.mean(np.concatenate([a, b])))
    assert np.quantile(values, 0.01) <= lo <= np.quantile(values, 0.04)
    assert np.quantile(values, 0.96) <= hi <= np.quantile(values, 0.99)
    # a resample never mixes tasks: every pooled mean lies in the exact distribution's support
    assert values.min() <= lo and hi <= values.max()
