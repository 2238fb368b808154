"""Figures over training runs (seeds): mean with a bootstrap interval, IQM, the median run.

With a handful of seeds the spread between runs dwarfs each run's own test-flight error
(docs/results.md), so a figure is reported over runs, as rliable does (Agarwal et al. 2021):
the mean with a 95 % percentile-bootstrap interval over the runs, and the interquartile mean
(the mean of the middle half, robust to one run gone wrong). The run a document shows or
ships is picked by a rule fixed before the runs: the median by standard-split collision rate.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

RESAMPLES = 10_000
"""Bootstrap resamples of the runs."""


@dataclass(frozen=True)
class Interval:
    """A statistic over runs and its 95 % bootstrap interval."""

    value: float
    low: float
    high: float
    runs: int

    def format(self, scale: float = 100.0, fmt: str = ".1f") -> str:
        """"4.2 [2.1, 6.9]", or the bare value when there is one run."""
        if self.runs == 1:
            return f"{self.value * scale:{fmt}}"
        return (f"{self.value * scale:{fmt}} [{self.low * scale:{fmt}}, "
                f"{self.high * scale:{fmt}}]")


def iqm(values: Sequence[float]) -> float:
    """Interquartile mean: the mean of the middle 50 % (fractional weights at the cut, so
    it is defined for any number of runs, and equals the mean for 1 or 2)."""
    x = np.sort(np.asarray(values, np.float64))
    n = x.size
    if n == 0:
        raise ValueError("iqm of no values")
    # each value owns [i/n, (i+1)/n) of the quantile axis; keep what lies in [1/4, 3/4)
    edges = np.arange(n + 1) / n
    weights = np.clip(np.minimum(edges[1:], 0.75) - np.maximum(edges[:-1], 0.25), 0, None)
    return float(np.dot(weights, x) / weights.sum())


def bootstrap(values: Sequence[float], statistic: str = "mean", *,
              seed: int = 0, resamples: int = RESAMPLES) -> Interval:
    """`statistic` ("mean" or "iqm") of `values` with its 95 % percentile-bootstrap interval
    (runs resampled with replacement; seeded, so a document's figures are reproducible)."""
    x = np.asarray(values, np.float64)
    if x.size == 0:
        raise ValueError("no runs")
    if statistic not in ("mean", "iqm"):
        raise ValueError(f"statistic must be mean or iqm, not {statistic!r}")
    value = float(x.mean()) if statistic == "mean" else iqm(x)
    if x.size == 1:
        return Interval(value, value, value, 1)
    draws = np.random.default_rng(seed).integers(0, x.size, (resamples, x.size))
    samples = x[draws]
    stats = samples.mean(axis=1) if statistic == "mean" else np.array(
        [iqm(s) for s in samples])
    low, high = np.percentile(stats, [2.5, 97.5])
    return Interval(value, float(low), float(high), int(x.size))


def bootstrap_difference(a: Sequence[float], b: Sequence[float], *, seed: int = 0,
                         resamples: int = RESAMPLES) -> Interval:
    """mean(a) − mean(b) with the 95 % percentile-bootstrap interval of the difference, the
    runs of `a` and of `b` resampled apart (two configurations' seeds are independent)."""
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if x.size == 0 or y.size == 0:
        raise ValueError("no runs")
    rng = np.random.default_rng(seed)
    diffs = (x[rng.integers(0, x.size, (resamples, x.size))].mean(axis=1)
             - y[rng.integers(0, y.size, (resamples, y.size))].mean(axis=1))
    low, high = np.percentile(diffs, [2.5, 97.5])
    return Interval(float(x.mean() - y.mean()), float(low), float(high), int(x.size + y.size))


def bootstrap_paired_difference(a: Sequence[float], b: Sequence[float], *, seed: int = 0,
                                resamples: int = RESAMPLES) -> Interval:
    """mean(a − b) with its 95 % percentile-bootstrap interval, each pair (a[i], b[i])
    resampled together: two policies taken from the same runs (a seed's last checkpoint and
    an ensemble of its last few, say), whose run-to-run spread then cancels."""
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if x.shape != y.shape:
        raise ValueError(f"paired runs must match one to one, got {x.size} and {y.size}")
    return bootstrap(x - y, seed=seed, resamples=resamples)


def median_index(values: Sequence[float]) -> int:
    """Index of the median run (the lower of the two middle ones for an even count; ties
    go to the earlier run)."""
    if not values:
        raise ValueError("no runs")
    order = sorted(range(len(values)), key=lambda i: (values[i], i))
    return order[(len(values) - 1) // 2]
