"""A local map of points for scan-to-map ICP: the last scans, placed at the matcher's poses.

Scan-to-scan ICP carries the error of every match into the next one; matching against the
union of the last scans (each placed at its matched pose) does not, since the walls the new scan
sees are held by many earlier views, and one poor match moves the map only by its share. The
window is the path travelled (not a count of scans), so that logs with 1 m between scans and
logs with 5 cm between scans see the same extent of the building, and bounded in scans. Points
are kept one per voxel (the newest view of each voxel), so the reference stays small and its
normals are fitted on a uniform density.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from lineslam.arrays import FloatArray
from lineslam.geometry import between, transform_points


class LocalPointMap:
    """The points of the scans that span the last ``path_m`` of travel (the fewest that do, at
    most ``max_scans``)."""

    def __init__(self, path_m: float, max_scans: int, voxel_m: float) -> None:
        self.path_m = path_m
        self.max_scans = max_scans
        self.voxel_m = voxel_m
        # (pose in the matcher's frame, points in that pose's frame, path length up to it)
        self._scans: deque[tuple[FloatArray, FloatArray, float]] = deque()

    def __len__(self) -> int:
        return len(self._scans)

    def clear(self) -> None:
        self._scans.clear()

    def add(self, pose: FloatArray, points: FloatArray) -> None:
        """A matched scan: ``points`` (its base frame) seen from ``pose``."""
        path = 0.0
        if self._scans:
            last_pose, _, last_path = self._scans[-1]
            path = last_path + math.hypot(pose[0] - last_pose[0], pose[1] - last_pose[1])
        self._scans.append((np.asarray(pose, dtype=float), np.asarray(points, float), path))
        while len(self._scans) > 1 and (
            len(self._scans) > self.max_scans or path - self._scans[1][2] >= self.path_m
        ):
            self._scans.popleft()

    def points_in(self, pose: FloatArray) -> FloatArray:
        """Every kept point in the frame of ``pose``, one per voxel (the newest scan's first)."""
        parts = [
            transform_points(between(pose, scan_pose), points)
            for scan_pose, points, _ in reversed(self._scans)
        ]
        if not parts:
            return np.zeros((0, 2))
        pts = np.vstack(parts)
        if self.voxel_m <= 0.0:
            return pts
        keys = np.floor(pts / self.voxel_m).astype(np.int64)
        _, first = np.unique(keys, axis=0, return_index=True)
        return pts[np.sort(first)]
