"""Figures over seeds: the bootstrap interval, the interquartile mean, the median run."""

from __future__ import annotations

import numpy as np
import pytest

from evaluator.intervals import (
    Interval,
    bootstrap,
    bootstrap_difference,
    bootstrap_paired_difference,
    iqm,
    median_index,
)


def test_iqm_is_the_mean_of_the_middle_half() -> None:
    assert iqm([1, 2, 3, 4]) == pytest.approx(2.5)  # the middle two
    assert iqm([0, 1, 2, 3, 100, 4, 5, 6]) == pytest.approx(3.5)  # 3, 4 (and 2, 5)
    assert iqm([5.0]) == 5.0 and iqm([1.0, 3.0]) == 2.0
    # 5 runs: the middle 2.5 of them, the quartile runs at half weight
    assert iqm([0, 10, 20, 30, 1000]) == pytest.approx((0.25 * 10 + 20 + 0.25 * 30) / 1.5)
    with pytest.raises(ValueError):
        iqm([])


def test_bootstrap_interval_covers_the_mean_and_narrows_with_runs() -> None:
    rng = np.random.default_rng(3)
    few, many = rng.normal(0.05, 0.02, 5), rng.normal(0.05, 0.02, 200)
    a, b = bootstrap(few), bootstrap(many)
    assert a.low <= a.value <= a.high and a.value == pytest.approx(few.mean())
    assert (b.high - b.low) < (a.high - a.low) / 3
    assert b.low < 0.05 < b.high
    assert bootstrap(few) == a  # seeded: a document's figures are reproducible
    robust = bootstrap([0.02, 0.03, 0.01, 0.02, 0.9], "iqm")
    assert robust.value < 0.05 < bootstrap([0.02, 0.03, 0.01, 0.02, 0.9]).value
    with pytest.raises(ValueError):
        bootstrap([0.1, 0.2], "median")


def test_one_run_has_no_interval() -> None:
    one = bootstrap([0.04])
    assert one == Interval(0.04, 0.04, 0.04, 1)
    assert one.format() == "4.0"
    assert Interval(0.042, 0.021, 0.069, 5).format() == "4.2 [2.1, 6.9]"


def test_median_run() -> None:
    assert median_index([0.05, 0.01, 0.30, 0.02, 0.04]) == 4  # 0.04 is the 3rd of 5
    assert median_index([0.2, 0.1, 0.4, 0.3]) == 0  # even: the lower middle one
    assert median_index([0.1, 0.1, 0.1]) == 1  # ties: by order
    with pytest.raises(ValueError):
        median_index([])


def test_bootstrap_difference_resamples_each_configuration_apart():
    same = bootstrap_difference([0.2, 0.2, 0.2], [0.1, 0.1])
    assert (same.value, same.low, same.high) == pytest.approx((0.1, 0.1, 0.1))
    spread = bootstrap_difference([0.0, 1.0], [0.5])
    assert spread.value == pytest.approx(0.0) and spread.low == -0.5 and spread.high == 0.5
    with pytest.raises(ValueError):
        bootstrap_difference([], [0.1])


def test_a_paired_difference_cancels_the_spread_between_runs():
    runs = [0.02, 0.30, 0.10, 0.50]
    better = [r - 0.01 for r in runs]  # each run 1 point lower
    paired = bootstrap_paired_difference(better, runs)
    assert (paired.value, paired.low, paired.high) == pytest.approx((-0.01, -0.01, -0.01))
    apart = bootstrap_difference(better, runs)
    assert apart.low < -0.1 and apart.high > 0.1  # the same numbers, taken as unpaired
    with pytest.raises(ValueError, match="one to one"):
        bootstrap_paired_difference([0.1, 0.2], [0.1])
