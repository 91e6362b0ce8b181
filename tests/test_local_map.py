"""The local point map of scan-to-map ICP (frontend/local_map.py), the ICP motion input against
it, and the odometry outlier check of the ICP motion input (slam/motion.py)."""

from __future__ import annotations

import numpy as np

from lineslam.config import load_config
from lineslam.frontend.line_extraction import LineExtractionParams
from lineslam.frontend.local_map import LocalPointMap
from lineslam.geometry import between, compose, transform_points
from lineslam.sim import SimConfig, default_world
from lineslam.sim.robot import NoiseStreams, Sensors
from lineslam.slam.motion import IcpMotion


def test_points_seen_from_two_poses_land_where_the_world_has_them() -> None:
    world_pts = np.array([[3.0, 1.0], [4.0, -2.0], [-1.0, 5.0]])
    a, b = np.array([0.5, -0.2, 0.3]), np.array([2.0, 1.0, -1.1])
    local = LocalPointMap(path_m=100.0, max_scans=10, voxel_m=0.0)
    for pose in (a, b):
        # the points as the robot at ``pose`` sees them (its base frame)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        local.add(pose, (world_pts - pose[:2]) @ np.array([[c, -s], [s, c]]))
    seen = local.points_in(b)
    assert seen.shape == (6, 2)
    # back in the world frame, both views of each point coincide with the point
    np.testing.assert_allclose(transform_points(b, seen), np.vstack([world_pts, world_pts]))


def test_the_window_is_the_path_travelled_and_at_most_max_scans() -> None:
    local = LocalPointMap(path_m=2.5, max_scans=100, voxel_m=0.0)
    for k in range(10):  # 1 m apart: the map spans the last 2.5 m of path (and no more)
        local.add(np.array([float(k), 0.0, 0.0]), np.array([[0.0, float(k)]]))
    assert len(local) == 4  # the scans at 6, 7, 8, 9 m: 3 m from the oldest, 2 m from the next
    np.testing.assert_allclose(sorted(local.points_in(np.zeros(3))[:, 0]), [6.0, 7.0, 8.0, 9.0])
    dense = LocalPointMap(path_m=2.5, max_scans=4, voxel_m=0.0)
    for k in range(10):  # 5 cm apart: the scan count bounds it
        dense.add(np.array([0.05 * k, 0.0, 0.0]), np.array([[0.0, float(k)]]))
    assert len(dense) == 4


def test_one_point_per_voxel_and_the_newest_view_wins() -> None:
    local = LocalPointMap(path_m=100.0, max_scans=10, voxel_m=0.5)
    local.add(np.zeros(3), np.array([[1.11, 1.11]]))  # (1.01, 1.11) from the next pose
    local.add(np.array([0.1, 0.0, 0.0]), np.array([[1.0, 1.1], [3.0, 3.0]]))
    seen = local.points_in(np.array([0.1, 0.0, 0.0]))
    assert len(seen) == 2
    np.testing.assert_allclose(seen[0], [1.0, 1.1])  # the newest view of the shared voxel


def _room_scans(poses: list[np.ndarray]):
    sensors = Sensors(
        default_world(), SimConfig(range_sigma_m=0.01, seed=4), NoiseStreams.from_seed(4)
    )
    return [sensors.scan(sensors.cast(p), float(k)) for k, p in enumerate(poses)]


def test_icp_against_the_local_map_follows_the_motion_and_the_map_grows() -> None:
    cfg = load_config(None, {"motion": {"model": "icp", "icp": {"local_map_m": 5.0}}})
    motion = IcpMotion(cfg.motion, LineExtractionParams())
    poses = [np.array([2.0 + 0.4 * k, 1.0 + 0.1 * k, 0.04 * k]) for k in range(8)]
    scans = _room_scans(poses)
    motion.keep_reference(scans[0])
    pose = poses[0]
    q = np.diag([0.1**2, 0.1**2, np.deg2rad(3.0) ** 2])
    for prev, now, scan in zip(poses, poses[1:], scans[1:], strict=False):
        true = between(prev, now)
        u, _, source = motion.increment(scan, true + np.array([0.08, -0.05, 0.03]), q, True)
        assert source == "icp"
        pose = compose(pose, u)
    assert motion._local_map is not None and len(motion._local_map) == len(poses)
    drift = between(poses[-1], pose)
    assert np.hypot(drift[0], drift[1]) < 0.05 and abs(drift[2]) < np.deg2rad(0.5)


def test_a_turn_far_unlike_the_logs_own_odometry_is_rejected_but_not_its_usual_spread() -> None:
    cfg = load_config(None, {"motion": {"model": "icp", "icp": {"odometry_outlier_ratio": 20}}})
    motion = IcpMotion(cfg.motion, LineExtractionParams())
    q = np.diag([0.05**2, 0.05**2, np.deg2rad(2.0) ** 2])
    u_odom = np.array([0.5, 0.0, 0.1])
    rng = np.random.default_rng(0)
    # A poor odometry (2° spread on 2° σ): its usual differences, even 5× the median, pass.
    for dz in rng.normal(scale=np.deg2rad(2.0), size=30):
        assert not motion._heading_outlier(u_odom + np.array([0.0, 0.0, dz]), u_odom, q)
    assert not motion._heading_outlier(u_odom + np.array([0.0, 0.0, np.deg2rad(8.0)]), u_odom, q)
    # A good odometry (0.1° spread): a 20° turn the odometry did not see is a wrong match.
    good = IcpMotion(cfg.motion, LineExtractionParams())
    for dz in rng.normal(scale=np.deg2rad(0.1), size=30):
        assert not good._heading_outlier(u_odom + np.array([0.0, 0.0, dz]), u_odom, q)
    assert good._heading_outlier(u_odom + np.array([0.0, 0.0, np.deg2rad(20.0)]), u_odom, q)


def _points_in_by_rebuild(local: LocalPointMap, pose: np.ndarray) -> np.ndarray:
    """The definition: each scan placed on its own, stacked newest first, the first point of
    each voxel kept in stack order."""
    parts = [transform_points(between(pose, p), pts) for p, pts, _ in reversed(local._scans)]
    pts = np.vstack(parts)
    if local.voxel_m <= 0.0:
        return pts
    _, first = np.unique(np.floor(pts / local.voxel_m).astype(np.int64), axis=0, return_index=True)
    return pts[np.sort(first)]


def test_the_batched_map_equals_placing_each_scan_on_its_own_bit_for_bit() -> None:
    rng = np.random.default_rng(7)
    for voxel in (0.0, 0.05, 0.3):
        local = LocalPointMap(path_m=3.0, max_scans=12, voxel_m=voxel)
        pose = np.zeros(3)
        for _ in range(30):
            pose = compose(pose, np.array([*rng.normal(0.0, 0.2, 2), rng.normal(0.0, 0.3)]))
            n = int(rng.choice([0, 1, 1, *range(2, 200)]))  # sizes differ, empty, one point
            local.add(pose, rng.uniform(-8.0, 8.0, (n, 2)))
            here = compose(pose, rng.normal(0.0, 0.1, 3))
            fast, slow = local.points_in(here), _points_in_by_rebuild(local, here)
            assert fast.shape == slow.shape
            assert np.array_equal(fast, slow)  # not close: the same bits


def test_first_per_voxel_keeps_negative_and_far_cells_apart() -> None:
    from lineslam.frontend.local_map import first_per_voxel

    # cells (-1, 0), (0, -1), (0, 0): one 64-bit key each, negative indices included
    near = np.array([[-0.01, 0.01], [0.01, -0.01], [-0.02, 0.02], [0.01, 0.02], [0.05, 0.05]])
    np.testing.assert_array_equal(first_per_voxel(near, 0.1), near[[0, 1, 3]])
    # cells beyond the key's range (here 10¹⁰): the row-wise path, same rule
    far = np.vstack([near, [[1e9 + 0.01, 0.01], [1e9 + 0.02, 0.02]]])
    np.testing.assert_array_equal(first_per_voxel(far, 0.1), far[[0, 1, 3, 5]])


def _first_per_voxel_by_unique(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """The definition: np.unique over the rows of voxel indices, first occurrences in order."""
    cells = np.floor(points / voxel_m).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    return points[np.sort(first)]


def test_first_per_voxel_picks_the_same_points_as_the_row_wise_unique() -> None:
    from lineslam.frontend.local_map import first_per_voxel

    rng = np.random.default_rng(11)
    for trial in range(200):
        n = int(rng.integers(1, 3000))
        scale = float(10.0 ** rng.uniform(-1.0, 3.0))  # from a few voxels to a wide map
        points = rng.uniform(-scale, scale, (n, 2)) + rng.normal(0.0, 50.0, 2)
        if trial % 3 == 0:  # repeated points and points on voxel borders
            points[rng.integers(0, n, n // 2)] = points[rng.integers(0, n, n // 2)]
            points[: n // 4] = np.round(points[: n // 4], 1)
        voxel = float(rng.choice([0.05, 0.1, 0.3]))
        got, want = first_per_voxel(points, voxel), _first_per_voxel_by_unique(points, voxel)
        assert np.array_equal(got, want)


def test_first_per_voxel_over_a_huge_span_takes_the_stable_path_with_the_same_rule() -> None:
    from lineslam.frontend import local_map

    # Cells 2³⁰ apart on both axes: voxel × n + position would not fit in 62 bits.
    far = float(1 << 30) * 0.1
    points = np.array([[0.01, 0.01], [far, far], [0.02, 0.02], [-far, far], [far, far + 0.01]])
    got = local_map.first_per_voxel(points, 0.1)
    np.testing.assert_array_equal(got, _first_per_voxel_by_unique(points, 0.1))
    np.testing.assert_array_equal(got, points[[0, 1, 3]])


def test_the_heading_outlier_median_is_numpys_bit_for_bit() -> None:
    """IcpMotion's heading-outlier scale takes statistics.median of its recent |Δθ|/σθ (a
    deque of ≤ 100): the value np.median gives, odd and even counts alike."""
    import statistics
    from collections import deque

    rng = np.random.default_rng(12)
    for n in range(10, 101):
        z = deque((rng.exponential(1.0, n) * 10.0 ** rng.uniform(-6, 3)).tolist(), maxlen=100)
        assert statistics.median(z) == float(np.median(z))
