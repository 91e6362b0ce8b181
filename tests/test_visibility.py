"""The vectorized in-view helpers agree with their one-line-at-a-time definitions."""

from __future__ import annotations

import numpy as np

from lineslam.visibility import _distinct_in_runs, _longest_runs, longest_run


def test_longest_runs_of_groups_match_each_group_alone() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        k = rng.integers(1, 12, size=rng.integers(1, 6))
        mask = rng.random(int(k.sum())) < rng.uniform(0.2, 0.9)
        first = np.concatenate([[0], np.cumsum(k)[:-1]])
        start, stop = _longest_runs(mask, first, k)
        for g, (f, n) in enumerate(zip(first, k, strict=True)):
            assert (start[g], stop[g]) == longest_run(mask[f : f + n])


def test_distinct_values_in_runs_match_numpy_unique() -> None:
    rng = np.random.default_rng(4)
    for _ in range(200):
        values = rng.integers(0, 6, size=40)
        begin = rng.integers(0, 30, size=5)
        count = rng.integers(0, 10, size=5)
        got = _distinct_in_runs(values, begin, count)
        want = [np.unique(values[b : b + c]).size for b, c in zip(begin, count, strict=True)]
        assert got.tolist() == want
