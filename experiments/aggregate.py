"""Aggregation across seeds: mean and standard error; interquartile mean (IQM)
with a percentile-bootstrap confidence interval (the rliable recipe, per game).

Unbatched numpy on a 1-D array of per-seed scores; scipy does the trimming
and the bootstrap.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import stats


class Aggregate(NamedTuple):
    n: int  # seeds
    mean: float
    se: float  # standard error of the mean (ddof=1); nan for one seed
    iqm: float
    iqm_lo: float  # bootstrap CI of the IQM; equal to iqm for one seed
    iqm_hi: float


def _scores(x) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"expected a non-empty 1-D array of per-seed scores, got shape {a.shape}")
    return a


def cell_heads(names) -> list[str]:
    """The ``cellN`` names among ``names`` (evaluation heads) in cell order: cell10 after cell9."""
    return sorted((h for h in names if h.startswith("cell")), key=lambda h: int(h.removeprefix("cell")))


def mean_se(x) -> tuple[float, float]:
    """Mean and standard error ``std(ddof=1) / sqrt(n)`` of per-seed scores ``[n]``."""
    a = _scores(x)
    se = float(np.std(a, ddof=1) / np.sqrt(a.size)) if a.size > 1 else float("nan")
    return float(np.mean(a)), se


def iqm(x, axis=None):
    """Interquartile mean of ``[n]``: the mean after cutting ``floor(n/4)`` scores off
    each end (scipy's ``trim_mean(x, 0.25)``, as rliable); the plain mean for n < 4.
    With ``axis``, of every slice along it at once (the bootstrap's resamples)."""
    if axis is None:
        return float(stats.trim_mean(_scores(x), 0.25))
    return stats.trim_mean(x, 0.25, axis=axis)


def bootstrap_ci(x, statistic=iqm, confidence: float = 0.95, n_resamples: int = 2000, seed: int = 0):
    """Percentile-bootstrap interval of ``statistic`` over seeds resampled with replacement.

    ``statistic(s, axis=...)`` reduces along ``axis``, as numpy's do: one call for all
    resamples (a Python call per resample made the report take most of a minute)."""
    a = _scores(x)
    if a.size < 2 or np.all(a == a[0]):
        v = statistic(a)
        return v, v
    return _percentile_bootstrap((a,), lambda s, axis: statistic(s, axis=axis), confidence, n_resamples, seed)


def _percentile_bootstrap(samples, statistic, confidence: float, n_resamples: int, seed: int) -> tuple[float, float]:
    """scipy's percentile bootstrap of a vectorised ``statistic(*samples, axis=...)``."""
    res = stats.bootstrap(
        samples,
        statistic,
        n_resamples=n_resamples,
        confidence_level=confidence,
        method="percentile",
        vectorized=True,
        rng=np.random.default_rng(seed),
    )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


class Difference(NamedTuple):
    diff: float  # mean(a) - mean(b)
    lo: float  # percentile-bootstrap 95% interval, seeds resampled within each group
    hi: float

    def verdict(self) -> str:
        """A claim that ``a`` beats ``b``: supported when the interval is above 0,
        contradicted below it, else undecided by these seeds."""
        # a run whose seeds ended no training episode has no return (NaN): nothing to judge, not undecided
        if not np.isfinite(self.diff):
            return "no returns to compare"
        if self.lo > 0:
            return "supported"
        if self.hi < 0:
            return "not supported"
        return "inconclusive at this budget"


def difference(a, b, confidence: float = 0.95, n_resamples: int = 2000, seed: int = 0) -> Difference:
    """mean(a) - mean(b) of two independent groups of per-seed scores, with a
    percentile-bootstrap interval (each group resampled with replacement)."""
    x, y = _scores(a), _scores(b)
    d = float(x.mean() - y.mean())
    if x.size < 2 or y.size < 2 or (np.all(x == x[0]) and np.all(y == y[0])):
        return Difference(d, d, d)
    mean_diff = lambda u, v, axis: np.mean(u, axis=axis) - np.mean(v, axis=axis)  # noqa: E731
    return Difference(d, *_percentile_bootstrap((x, y), mean_diff, confidence, n_resamples, seed))


def aggregate(x, seed: int = 0) -> Aggregate:
    a = _scores(x)
    m, se = mean_se(a)
    lo, hi = bootstrap_ci(a, seed=seed)
    return Aggregate(n=int(a.size), mean=m, se=se, iqm=iqm(a), iqm_lo=lo, iqm_hi=hi)


def learning_curves(rows: list[dict], num_seeds: int):
    """From metrics.csv rows to ``(steps [T], returns [n, T])``.

    A log interval in which a seed finished no episode has no return; it
    carries the seed's previous value forward (NaN until its first episode),
    so curves stay aligned across seeds.
    """
    steps = sorted({int(r["env_steps"]) for r in rows})
    col = {s: i for i, s in enumerate(steps)}
    out = np.full((num_seeds, len(steps)), np.nan)
    for r in rows:
        out[int(r["seed"]), col[int(r["env_steps"])]] = float(r["return_mean"])
    for i in range(1, len(steps)):
        gap = np.isnan(out[:, i])
        out[gap, i] = out[gap, i - 1]
    return np.asarray(steps), out


def curve_mean_se(curves: np.ndarray):
    """Across seeds, per point: mean and standard error (``[T]`` each), ignoring NaN."""
    n = np.sum(np.isfinite(curves), 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.nanmean(np.where(n > 0, curves, 0.0), 0)
        mean = np.where(n > 0, mean, np.nan)
        sd = np.sqrt(np.nansum((curves - mean) ** 2, 0) / np.maximum(n - 1, 1))
        se = np.where(n > 1, sd / np.sqrt(np.maximum(n, 1)), 0.0)
    return mean, se
