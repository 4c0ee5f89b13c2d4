"""Aggregate statistics as rliable computes them (Agarwal et al. 2021, "Deep RL at the Edge of the
Statistical Precipice"). Written here rather than imported: rliable 1.2.0 installs with current
numpy, but it pins ``arch<8``, and arch 7.2 fails at import under pandas 3. The IQM is rliable's
definition, ``scipy.stats.trim_mean(x, 0.25)`` on all runs of all tasks (int(n / 4) runs cut from
each end); the intervals are percentile intervals of the stratified bootstrap with 2,000
replications (rliable's default is 50,000; ``reps`` sets it).

Scores are D4RL-normalised x 100, so the "optimal" threshold of the optimality gap is 100.
Each estimator takes ``scores``: {task: 1-D array of per-seed scores} for one algorithm.
Confidence intervals are 95% percentile intervals of the stratified bootstrap: seeds are
resampled with replacement within each task, and the statistic recomputed.
"""

from __future__ import annotations

import numpy as np


def _flat(scores: dict[str, np.ndarray]) -> np.ndarray:
    return np.concatenate([np.asarray(v, dtype=float) for v in scores.values()])


def median(scores) -> float:
    return float(np.median(_flat(scores)))


def mean(scores) -> float:
    return float(_flat(scores).mean())


def iqm(scores) -> float:
    """Interquartile mean, rliable's: ``scipy.stats.trim_mean(runs, 0.25)`` over all runs of all
    tasks, which cuts int(0.25 n) runs from each end (no fractional weights)."""
    from scipy.stats import trim_mean

    return float(trim_mean(_flat(scores), 0.25))


def optimality_gap(scores, threshold: float = 100.0) -> float:
    """E[max(0, threshold - score)]: how far below 'optimal' (100 = D4RL expert) on average."""
    return float(np.maximum(0.0, threshold - _flat(scores)).mean())


def probability_of_improvement(x: dict, y: dict) -> float:
    """P(X > Y): for each task the Mann-Whitney probability that a run of X beats a run of Y
    (ties count 1/2), averaged over the tasks both have."""
    probs = []
    for task in sorted(set(x) & set(y)):
        a, b = np.asarray(x[task], float)[:, None], np.asarray(y[task], float)[None, :]
        probs.append(float(((a > b) + 0.5 * (a == b)).mean()))
    return float(np.mean(probs)) if probs else float("nan")


def stratified_bootstrap_ci(stat, *samples: dict, reps: int = 2000, seed: int = 0, level: float = 0.95):
    """(point, low, high) of ``stat(*samples)`` with a stratified bootstrap over seeds per task."""
    rng = np.random.default_rng(seed)
    point = stat(*samples)
    draws = [stat(*[_resampled(rng, s) for s in samples]) for _ in range(reps)]
    lo, hi = np.percentile(draws, [100 * (1 - level) / 2, 100 * (1 + level) / 2])
    return float(point), float(lo), float(hi)


def _resampled(rng, scores: dict) -> dict:
    """One stratified bootstrap draw: each task's runs resampled with replacement."""
    return {t: np.asarray(v, float)[rng.integers(0, len(v), len(v))] for t, v in scores.items()}


def performance_profile_ci(scores, taus: np.ndarray, reps: int = 500, seed: int = 0, level: float = 0.95):
    """(low, high) arrays: the pointwise 95% stratified-bootstrap band of the performance profile."""
    rng = np.random.default_rng(seed)
    draws = np.stack([performance_profile(_resampled(rng, scores), taus) for _ in range(reps)])
    lo, hi = np.percentile(draws, [100 * (1 - level) / 2, 100 * (1 + level) / 2], axis=0)
    return lo, hi


def performance_profile(scores, taus: np.ndarray) -> np.ndarray:
    """Fraction of runs with score > tau, for each tau (run-score distribution)."""
    x = _flat(scores)
    return np.array([(x > t).mean() for t in taus])
