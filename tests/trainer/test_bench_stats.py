"""The statistics bench-queries reports: bootstrap intervals and the probability of improvement."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_queries  # noqa: E402


def test_probability_of_improvement_counts_pairs_and_ties():
    above = bench_queries.probability_of_improvement(np.array([5.0, 6, 7]), np.array([1.0, 2, 3]))
    assert above[0] == 1.0 and above[1] == 1.0  # every resample is above too
    tied = bench_queries.probability_of_improvement(np.array([1.0, 2, 3]), np.array([1.0, 2, 3]))
    assert tied[0] == pytest.approx(0.5) and tied[1] < 0.5 < tied[2]
    p, low, high = bench_queries.probability_of_improvement(np.array([3.0, 4, 5, 6, 7]), np.array([0.0, 1, 2, 3, 4]))
    assert p == pytest.approx(23 / 25) and low < p <= high  # 22 pairs above, 2 ties, of 25


def test_intervals_hold_the_statistic_and_iqm_resists_an_outlier():
    mean, low, high = bench_queries.interval(np.array([1.0, 2, 3, 4, 5]), "mean")
    assert mean == 3.0 and 1.0 <= low < 3.0 < high <= 5.0
    iqm, _, _ = bench_queries.interval(np.array([1.0, 2, 3, 4, 500]), "iqm")
    assert iqm < 5.0  # the middle half: one wild seed does not carry it
    one = bench_queries.interval(np.array([7.0]), "mean")
    assert one[0] == 7.0 and math.isnan(one[1])
