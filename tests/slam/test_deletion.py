"""Deletion of features predicted in view but not seen: a wall or a post removed from the
simulated world leaves the map after ``map.max_misses`` misses, nothing else does, and x, P
keep exactly the remaining features' entries."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from lineslam.config import load_config
from lineslam.evaluate import run_metrics
from lineslam.features.base import FeatureKind
from lineslam.jobs.runner import observer_limits
from lineslam.sim import SimulatedSource
from lineslam.slam.state import JointState
from lineslam.slam.step import Slam
from lineslam.slam.telemetry import Result, StepOutput

PARTITION_HIGH = 6  # wall index of the default world's 3.7 m partition piece
VANISH = 200  # instant from which the removed things are gone


def _run(
    sim: dict[str, Any], max_misses: int | None = 5, **map_options: Any
) -> tuple[Result, list[tuple[int, int, int]], dict[int, tuple[int, int]]]:
    """Run the simulated world; returns the result, (step, kind, truth id) of every deletion
    and each feature's (kind, truth id)."""
    config = load_config(
        None,
        {
            "sim": {"scans": True, "laps": 2.0, **sim},
            "map": {"max_misses": max_misses, **map_options},
        },
    )
    source = SimulatedSource(config.sim)
    deletions: list[tuple[int, int]] = []

    def on_step(step: StepOutput) -> None:
        deletions.extend((step.index, fid) for fid in step.deleted_feature_ids)

    slam = Slam(
        config,
        source.truth_map,
        "lines",
        on_step=on_step,
        observer=observer_limits(config, "lines"),
    )
    info: dict[int, tuple[int, int]] = {}
    for record in source:
        slam.process(record)
        if slam.state is not None:
            for f in slam.state.features:
                info[f.id] = (int(f.kind), f.truth_id)
    slam.flush()
    assert slam.deleted == [fid for _, fid in deletions]
    return slam.result("sim"), [(k, *info[fid]) for k, fid in deletions], info


@pytest.fixture
def checked_remove(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[int]]:
    """Wrap JointState.remove: after each removal x and P must be exactly the kept rows and
    columns of what they were, and the feature bookkeeping must follow."""
    original = JointState.remove
    removed: list[int] = []

    def remove(self: JointState, feature_indices: Any) -> None:
        drop = sorted(int(i) for i in feature_indices)
        keep = [i for i in range(self.n_features) if i not in drop]
        rows = np.concatenate([np.arange(3)] + [self.offset(i) + np.arange(2) for i in keep])
        x, p = self.x.copy(), self.P.copy()
        kept_ids = [self.features[i].id for i in keep]
        original(self, feature_indices)
        np.testing.assert_array_equal(self.x, x[rows])
        np.testing.assert_array_equal(self.P, p[np.ix_(rows, rows)])
        assert [f.id for f in self.features] == kept_ids
        assert all(self.index_of(fid) == k for k, fid in enumerate(kept_ids))
        assert self.dim == 3 + 2 * self.n_features
        removed.extend(drop)

    monkeypatch.setattr(JointState, "remove", remove)
    yield removed


def test_unchanged_world_loses_nothing() -> None:
    """Conservative visibility: two laps, three misses allowed, not one feature deleted."""
    result, deletions, _ = _run({}, max_misses=3)
    assert deletions == []
    assert len(result.map) >= 17


def test_removed_wall_is_deleted_after_max_misses(checked_remove: list[int]) -> None:
    result, deletions, _ = _run({"vanish_walls": (PARTITION_HIGH,), "vanish_step": VANISH})
    assert [(kind, tid) for _, kind, tid in deletions] == [(FeatureKind.LINE, PARTITION_HIGH)]
    step = deletions[0][0]
    # Five consecutive in-view misses: at the earliest the fifth instant after it vanished.
    assert VANISH + 5 - 1 <= step <= VANISH + 20
    assert PARTITION_HIGH not in result.map.truth_ids
    assert len(checked_remove) == 1
    metrics = run_metrics(result)
    assert metrics["ate_rmse_m"] < 0.02
    assert metrics["associations"]["wrong"] == 0
    # The filter stays consistent after the removal.
    after = result.stamps > result.stamps[step]
    assert np.nanmean(result.nees[after]) < 7.8  # χ²(3) 95% quantile


def test_removed_posts_are_deleted_and_the_rest_of_the_map_stays() -> None:
    """Lines and points in one world; three posts and one wall vanish. Each is deleted, the
    other 9 posts and every other wall stay, and the final P is a valid covariance."""
    gone = (3, 8, 10)
    result, deletions, info = _run(
        {
            "points": True,
            "vanish_points": gone,
            "vanish_walls": (PARTITION_HIGH,),
            "vanish_step": VANISH,
        }
    )
    deleted = sorted((kind, tid) for _, kind, tid in deletions)
    assert deleted == sorted(
        [(FeatureKind.LINE, PARTITION_HIGH)] + [(FeatureKind.POINT, g) for g in gone]
    )
    points = result.map.truth_ids[result.map.kinds == FeatureKind.POINT]
    assert sorted(set(points.tolist())) == [i for i in range(12) if i not in gone]
    assert run_metrics(result)["map_rmse_m"] < 0.05
    cov = result.map.covariances
    assert np.all(np.linalg.eigvalsh(cov) > 0.0)
    # Steps alternate lines, points (two records per instant): deletions follow the vanishing.
    assert all(step >= 2 * VANISH for step, _, _ in deletions)
    assert len(info) >= len(result.map)


def test_lines_are_not_judged_without_a_scan() -> None:
    """Without the instant's scan occlusion is unknown: no line is ever counted as missed."""
    result, deletions, _ = _run(
        {"scans": False, "vanish_walls": (PARTITION_HIGH,), "vanish_step": VANISH}, max_misses=1
    )
    assert deletions == []
    assert PARTITION_HIGH in result.map.truth_ids


def test_deletion_is_off_by_default() -> None:
    result, deletions, _ = _run(
        {"vanish_walls": (PARTITION_HIGH,), "vanish_step": VANISH}, max_misses=None
    )
    assert deletions == []
    assert PARTITION_HIGH in result.map.truth_ids


def test_features_unseen_for_long_are_not_judged() -> None:
    """``map.keep_unseen_after_steps``: a wall that vanished is deleted when its misses come
    soon after its last sighting; once it has been unseen for that many steps it is no longer
    judged, so with fewer such steps than ``max_misses`` it is never deleted."""
    world = {"vanish_walls": (PARTITION_HIGH,), "vanish_step": VANISH}
    _, deletions, _ = _run(world, max_misses=5, keep_unseen_after_steps=100)
    assert [(kind, tid) for _, kind, tid in deletions] == [(FeatureKind.LINE, PARTITION_HIGH)]
    result, deletions, _ = _run(world, max_misses=5, keep_unseen_after_steps=4)
    assert deletions == []
    assert PARTITION_HIGH in result.map.truth_ids
