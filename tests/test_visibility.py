"""The vectorized in-view helpers agree with their one-line-at-a-time definitions."""

from __future__ import annotations

import numpy as np
import pytest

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


def test_lines_in_view_of_a_map_match_each_line_alone() -> None:
    """Judging many lines at once (with its early answer when too few samples are visible in
    all) gives each line the verdict it gets alone."""
    from lineslam.config import MapConfig
    from lineslam.records import ScanRecord
    from lineslam.visibility import lines_in_view

    rng = np.random.default_rng(5)
    config = MapConfig()
    verdicts: list[bool] = []
    for trial in range(150):
        beams = int(rng.choice([90, 180, 361]))
        fov = np.pi if beams < 361 else 2.0 * np.pi
        ranges = rng.uniform(0.5, 12.0, beams)
        ranges[rng.random(beams) < 0.2] = np.inf  # no return: nothing in the way
        scan = ScanRecord(0.0, -0.5 * fov, fov / beams, ranges, 0.1, 10.0)
        lines = int(rng.integers(1, 12))
        centres = rng.uniform(-6.0, 6.0, (lines, 2))
        half = rng.uniform(0.05, 2.0, lines)[:, None] * np.column_stack(
            [np.cos(a := rng.uniform(0, np.pi, lines)), np.sin(a)]
        )
        extents = [np.array([c - h, c + h]) for c, h in zip(centres, half, strict=True)]
        if trial % 5 == 0:
            extents[0] = None  # never observed: no extent
        pose = rng.normal(0.0, 0.5, 3)
        kw = {"observer_min_length_m": 0.3, "observer_min_points": int(rng.choice([2, 6]))}
        together = lines_in_view(pose, extents, scan, config, **kw)
        alone = [lines_in_view(pose, [e], scan, config, **kw)[0] for e in extents]
        assert together == alone
        verdicts += together
    assert any(verdicts) and not all(verdicts)  # both verdicts occur


def test_the_beam_bound_prunes_only_lines_that_are_not_in_view(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Lines outside the field of view, or under too small an arc, are left out before
    sampling: the verdicts equal those of sampling every line, for fields of view of any
    width and direction (also across ±π and with a negative increment) and full turns."""
    from lineslam import visibility
    from lineslam.config import MapConfig
    from lineslam.records import ScanRecord

    rng = np.random.default_rng(6)
    config = MapConfig()
    pruned = 0
    verdicts: list[bool] = []
    real_bound = visibility._may_span_beams
    for _ in range(300):
        beams = int(rng.choice([90, 180, 270, 361, 720]))
        fov = float(rng.choice([np.pi, 1.5 * np.pi, 2.0 * np.pi, 0.5 * np.pi]))
        increment = fov / beams * float(rng.choice([1.0, -1.0]))
        angle_min = float(rng.uniform(-np.pi, np.pi))
        ranges = rng.uniform(0.5, 12.0, beams)
        ranges[rng.random(beams) < 0.3] = np.inf
        laser_pose = np.array([*rng.normal(0.0, 0.2, 2), rng.uniform(-np.pi, np.pi)])
        scan = ScanRecord(0.0, angle_min, increment, ranges, 0.1, 10.0, laser_pose)
        lines = int(rng.integers(1, 15))
        centres = rng.uniform(-7.0, 7.0, (lines, 2))
        angle = rng.uniform(0, np.pi, lines)
        half = rng.uniform(0.05, 3.0, lines)[:, None] * np.column_stack(
            [np.cos(angle), np.sin(angle)]
        )
        extents = [np.array([c - h, c + h]) for c, h in zip(centres, half, strict=True)]
        pose = rng.normal(0.0, 0.5, 3)
        kw = {"observer_min_length_m": 0.3, "observer_min_points": int(rng.choice([4, 6, 10]))}
        bounded = visibility.lines_in_view(pose, extents, scan, config, **kw)
        monkeypatch.setattr(
            visibility, "_may_span_beams", lambda laser, segs, *_: np.ones(len(segs), bool)
        )
        sampled = visibility.lines_in_view(pose, extents, scan, config, **kw)
        monkeypatch.setattr(visibility, "_may_span_beams", real_bound)
        assert bounded == sampled
        verdicts += bounded
        laser = visibility.compose(pose, laser_pose)
        segs = visibility.stacked_segments(extents)
        pruned += int(np.count_nonzero(~real_bound(laser, segs, scan, 9)))
    assert pruned > 100 and any(verdicts) and not all(verdicts)
