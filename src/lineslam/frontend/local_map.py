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
from lineslam.geometry import inverse, transform_points, wrap_scalar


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
        """Every kept point in the frame of ``pose``, one per voxel (the newest scan's first).

        The same values as placing each scan with ``transform_points(between(pose, scan_pose),
        points)`` and keeping the first point of each voxel of the stack (newest scan first):
        ⊖pose is computed once, every scan is turned by one batched matrix product (the same
        2×2 product per point as a scan's own), and the voxels are told apart by one integer
        key per point instead of ``np.unique`` over rows, which sorts a structured view.
        A scan of one point is placed on its own: numpy multiplies a lone point by another
        BLAS kernel (a vector product), whose rounding differs."""
        if not self._scans:
            return np.zeros((0, 2))
        scans = list(reversed(self._scans))
        counts = [points.shape[0] for _, points, _ in scans]
        width = max(counts)
        stack = np.zeros((len(scans), width, 2))
        turn = np.empty((len(scans), 2, 2))
        shift = np.empty((len(scans), 1, 2))
        valid = np.zeros((len(scans), width), dtype=bool)
        thetas: list[float] = []
        # between(pose, b) = compose(inverse(pose), b), in compose's own float arithmetic.
        xa, ya, ta = inverse(pose)[0].tolist()
        c, s = float(np.cos(ta)), float(np.sin(ta))
        for i, ((xb, yb, tb), points, _) in enumerate(
            (scan_pose.tolist(), points, path) for scan_pose, points, path in scans
        ):
            theta = wrap_scalar(ta + tb)
            thetas.append(theta)
            cos_t, sin_t = np.cos(theta), np.sin(theta)
            turn[i] = ((cos_t, sin_t), (-sin_t, cos_t))  # rotation(θ)ᵀ
            shift[i, 0] = (xa + c * xb - s * yb, ya + s * xb + c * yb)
            stack[i, : counts[i]] = points
            valid[i, : counts[i]] = True
        moved = stack @ turn
        moved += shift
        for i in (i for i, n in enumerate(counts) if n == 1):
            place = np.array([shift[i, 0, 0], shift[i, 0, 1], thetas[i]])  # between(pose, b)
            moved[i, :1] = transform_points(place, scans[i][1])
        # compress, not moved[valid]: numpy's boolean indexing copies rows of a 3-D array one
        # by one (≈ 30 µs for 2,000 points); the same rows, in the same order.
        pts = np.compress(valid.ravel(), moved.reshape(-1, 2), axis=0)
        if self.voxel_m <= 0.0:
            return pts
        return first_per_voxel(pts, self.voxel_m)


#: Voxel indices beyond this (in either axis) do not fit one 64-bit key.
_KEY_LIMIT = 1 << 31


def first_per_voxel(points: FloatArray, voxel_m: float) -> FloatArray:
    """The first point (in the given order) of each voxel of size ``voxel_m``, in that order:
    ``points[np.sort(np.unique(floor(points / voxel_m), axis=0, return_index=True)[1])]``.

    Each point's voxel becomes a small integer (cells counted from the map's lowest corner),
    and voxel × n + position one int64 that a plain (SIMD) sort orders by voxel, then by
    position: the first of each voxel is then the first of its run. A stable argsort of the
    voxels alone picks the same points, 3–8× slower."""
    n = points.shape[0]
    if n == 0:
        return points
    cells = np.floor(points / voxel_m).astype(np.int64)
    if int(np.abs(cells).max()) >= _KEY_LIMIT:
        _, first = np.unique(cells, axis=0, return_index=True)
        return points[np.sort(first)]
    # Columns apart: numpy reduces an (n, 2) array over axis 0 slowly.
    kx, ky = cells[:, 0], cells[:, 1]
    kx = kx - kx.min()
    ky = ky - ky.min()
    span_x, span_y = int(kx.max()) + 1, int(ky.max()) + 1
    if span_x * span_y * n >= _COMPOSITE_LIMIT:
        return _first_per_cell_stable(cells, points)
    composite = kx * span_y
    composite += ky
    composite *= n
    composite += np.arange(n)
    composite.sort()
    position = composite % n
    composite -= position  # voxel × n
    starts = np.empty(n, dtype=bool)
    starts[0] = True
    np.not_equal(composite[1:], composite[:-1], out=starts[1:])
    keep = np.zeros(n, dtype=bool)
    keep[position[starts]] = True
    return np.compress(keep, points, axis=0)  # points[keep], 4× faster


#: voxel × n + position stays below this (int64 holds it).
_COMPOSITE_LIMIT = 1 << 62


def _first_per_cell_stable(cells: np.ndarray, points: FloatArray) -> FloatArray:
    """:func:`first_per_voxel` by one 64-bit key per cell and a stable argsort (|cells| below
    2³¹ in each axis)."""
    key = cells[:, 0] << 32
    key += cells[:, 1]
    order = np.argsort(key, kind="stable")  # stable: a voxel's first point comes first
    ordered = key[order]
    starts = np.empty(ordered.shape[0], dtype=bool)
    starts[0] = True
    np.not_equal(ordered[1:], ordered[:-1], out=starts[1:])
    keep = np.zeros(ordered.shape[0], dtype=bool)
    keep[order[starts]] = True
    return np.compress(keep, points, axis=0)
