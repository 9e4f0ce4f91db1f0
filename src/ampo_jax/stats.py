"""Interval estimates for comparisons over few seeds (Agarwal et al. 2021, "Deep RL at the Edge of
the Statistical Precipice"): the interquartile mean, percentile bootstrap confidence intervals and
the probability of improvement, on top of ``scipy.stats`` (seeded, so every summary is reproducible).

One sweep cell is one task, so the stratified bootstrap (resampling runs within each task) is the
ordinary bootstrap over its seeds; ``stratified_bootstrap_ci`` resamples within each of several tasks.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import scipy.stats

CONFIDENCE = 0.95
RESAMPLES = 10_000
SEED = 0  # the bootstrap's generator: the same data always gives the same interval


def iqm(x, axis: int = -1):
    """The interquartile mean: the mean of the middle 50% (25% trimmed from each end; with fewer
    than 4 values nothing is trimmed)."""
    return scipy.stats.trim_mean(np.asarray(x, np.float64), 0.25, axis=axis)


def auc(returns: Sequence[float], steps: Sequence[float]) -> float:
    """The area under a learning curve normalized by its steps: each evaluation's return held over the
    real steps since the previous one (from 0), divided by the last step count; the mean return
    over the epochs when they are equally long."""
    r, s = np.asarray(returns, np.float64), np.asarray(steps, np.float64)
    widths = np.diff(np.concatenate([[0.0], s]))
    return float(np.sum(r * widths) / s[-1])


def _constant(*samples) -> bool:
    return all(len(x) < 2 for x in samples) or all(np.all(np.asarray(x) == np.asarray(x)[0]) for x in samples)


def bootstrap_ci(x, statistic: Callable = iqm, confidence: float = CONFIDENCE, resamples: int = RESAMPLES,
                 seed: int = SEED) -> tuple[float, float]:
    """The percentile bootstrap interval of ``statistic(x, axis)`` over resamples of ``x``'s values
    (a single value, or all equal: the interval is that point)."""
    x = np.asarray(x, np.float64)
    if _constant(x):
        v = float(statistic(x, axis=-1))
        return v, v
    res = scipy.stats.bootstrap((x,), statistic, n_resamples=resamples, confidence_level=confidence,
                                method="percentile", vectorized=True, random_state=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def probability_of_improvement(x, y, axis: int = -1):
    """P(X > Y) for one run of each, drawn at random: mean over all pairs of [x_i > y_j] + [x_i = y_j] / 2
    (the Mann-Whitney U statistic over n m)."""
    x, y = np.moveaxis(np.asarray(x, np.float64), axis, -1), np.moveaxis(np.asarray(y, np.float64), axis, -1)
    gt = (x[..., :, None] > y[..., None, :]).astype(np.float64)
    eq = (x[..., :, None] == y[..., None, :]).astype(np.float64)
    return np.mean(gt + 0.5 * eq, axis=(-2, -1))


def improvement_ci(x, y, confidence: float = CONFIDENCE, resamples: int = RESAMPLES,
                   seed: int = SEED) -> tuple[float, float, float]:
    """(P(X > Y), and its percentile bootstrap interval, X's and Y's runs resampled independently)."""
    p = float(probability_of_improvement(x, y))
    if _constant(x, y):
        return p, p, p
    res = scipy.stats.bootstrap((np.asarray(x, np.float64), np.asarray(y, np.float64)), probability_of_improvement,
                                n_resamples=resamples, confidence_level=confidence, method="percentile",
                                vectorized=True, paired=False, random_state=np.random.default_rng(seed))
    return p, float(res.confidence_interval.low), float(res.confidence_interval.high)


def stratified_bootstrap_ci(scores: Sequence[Sequence[float]], statistic: Callable = iqm,
                            confidence: float = CONFIDENCE, resamples: int = RESAMPLES,
                            seed: int = SEED) -> tuple[float, float]:
    """The percentile interval of ``statistic`` over all tasks' runs pooled, each resample drawing
    every task's runs with replacement from that task only (``scores``: one sequence per task)."""
    rng = np.random.default_rng(seed)
    tasks = [np.asarray(t, np.float64) for t in scores]
    pooled = np.concatenate([t[rng.integers(0, len(t), size=(resamples, len(t)))] for t in tasks], axis=-1)
    values = statistic(pooled, axis=-1)
    alpha = (1.0 - confidence) / 2.0
    return float(np.quantile(values, alpha)), float(np.quantile(values, 1.0 - alpha))
