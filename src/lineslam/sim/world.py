"""The simulated world: straight wall segments, their polar lines, and vectorized ray casting.

Walls are finite segments; the SLAM map holds their infinite lines (ρ, φ). The world refuses
two walls on one line (collinear and overlapping, or just collinear), because then one map line
would have two true identities and data association would be ill posed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lineslam.arrays import FloatArray, IntArray
from lineslam.geometry import line_from_points
from lineslam.records import TruthMap

# Two walls count as "on one line" when their normals agree within this angle and their
# offsets within this distance; default_world keeps all pairs well outside both.
_COLLINEAR_ANGLE_RAD = np.deg2rad(2.0)
_COLLINEAR_OFFSET_M = 0.05


@dataclass(frozen=True, slots=True)
class Wall:
    """One straight wall segment from ``start`` to ``end`` (world frame, metres)."""

    start: tuple[float, float]
    end: tuple[float, float]
    name: str = ""

    @property
    def length(self) -> float:
        return float(np.hypot(self.end[0] - self.start[0], self.end[1] - self.start[1]))


class World:
    """A set of walls with their lines; what the laser and the line observer see.

    ``walls`` is the (n, 2, 2) array of segment endpoints, ``lines`` the (n, 2) lines (ρ, φ)
    in the world frame (ρ ≥ 0, φ ∈ (−π, π]), ``names`` a label per wall. Row i of each is
    wall index i, the ``truth_id`` the observations carry.
    """

    __slots__ = ("_lines", "_points", "_walls", "names")

    def __init__(self, walls: Sequence[Wall], points: ArrayLike | None = None) -> None:
        if not walls:
            raise ValueError("a world needs at least one wall")
        pts = np.zeros((0, 2)) if points is None else np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
            raise ValueError(f"points must be finite (k, 2) coordinates, got shape {pts.shape}")
        self._points = pts.copy()
        self._points.setflags(write=False)
        for wall in walls:
            if wall.length <= 1e-9:
                raise ValueError(f"wall {wall.name or wall!r} has zero length")
        self._walls = np.array([[w.start, w.end] for w in walls], dtype=float)
        self._walls.setflags(write=False)
        self._lines = np.array([line_from_points(w.start, w.end) for w in walls])
        self._lines.setflags(write=False)
        self.names: tuple[str, ...] = tuple(w.name or f"wall{i}" for i, w in enumerate(walls))
        pair = _first_collinear_pair(self._lines)
        if pair is not None:
            i, j = pair
            raise ValueError(
                f"walls {self.names[i]!r} and {self.names[j]!r} lie on one line; "
                "data association against the true map would be ambiguous"
            )

    @property
    def walls(self) -> FloatArray:
        """Segment endpoints, shape (n, 2, 2): walls[i] = [[x0, y0], [x1, y1]]."""
        return self._walls

    @property
    def lines(self) -> FloatArray:
        """The walls' infinite lines (ρ, φ) in the world frame, shape (n, 2)."""
        return self._lines

    @property
    def points(self) -> FloatArray:
        """Point landmarks (k, 2): thin posts that a range-bearing sensor sees and the laser
        does not (they never occlude a beam). Row i has landmark id i."""
        return self._points

    def __len__(self) -> int:
        return int(self._walls.shape[0])

    def truth_map(self, points: bool = False) -> TruthMap:
        """The ground-truth map in the records' format (copies, so callers may modify them).

        ``points``: include the point landmarks (only when the run observes them, so a line
        run's metrics do not report a point map it never had a chance to build).
        """
        if not points or self._points.shape[0] == 0:
            return TruthMap(lines=self._lines.copy(), segments=self._walls.copy())
        return TruthMap(
            lines=self._lines.copy(),
            segments=self._walls.copy(),
            points=self._points.copy(),
            point_ids=np.arange(self._points.shape[0], dtype=np.int64),
        )

    def with_points(self, points: ArrayLike) -> World:
        """The same walls with other point landmarks."""
        walls = [
            Wall(tuple(w[0]), tuple(w[1]), name)
            for w, name in zip(self._walls, self.names, strict=True)
        ]
        return World(walls, points)

    def cast_rays(
        self,
        origin: ArrayLike,
        angles: ArrayLike,
        max_range: float = np.inf,
        present: NDArray[np.bool_] | None = None,
    ) -> tuple[FloatArray, IntArray]:
        """First wall hit by each ray from ``origin`` (2,) along world ``angles`` (m,).

        Returns (ranges (m,), wall_index (m,)); a ray that hits nothing within ``max_range``
        gets range inf and index −1. All rays against all walls at once, O(m·n) numpy.
        ``present`` (n,) masks out walls that are gone (a door opened, a box moved away).
        """
        o = np.asarray(origin, dtype=float).reshape(2)
        a = np.asarray(angles, dtype=float).reshape(-1)
        d = np.stack([np.cos(a), np.sin(a)], axis=1)  # (m, 2) ray directions
        p0 = self._walls[:, 0, :]  # (n, 2)
        e = self._walls[:, 1, :] - p0  # (n, 2) wall direction vectors
        w = p0 - o  # (n, 2)
        # o + t d = p0 + s e  ⇔  t = (w × e)/(d × e), s = (w × d)/(d × e)
        denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # (m, n)
        w_x_e = w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]  # (n,)
        w_x_d = w[None, :, 0] * d[:, None, 1] - w[None, :, 1] * d[:, None, 0]  # (m, n)
        parallel = np.abs(denom) < 1e-12
        safe = np.where(parallel, 1.0, denom)
        t = w_x_e[None, :] / safe
        s = w_x_d / safe
        valid = ~parallel & (t > 1e-12) & (s >= 0.0) & (s <= 1.0) & (t <= max_range)
        if present is not None:
            valid &= np.asarray(present, dtype=bool)[None, :]
        t = np.where(valid, t, np.inf)
        index = np.argmin(t, axis=1)
        ranges = t[np.arange(a.shape[0]), index]
        labels = np.where(np.isfinite(ranges), index, -1).astype(np.int64)
        return ranges, labels

    def distances(self, points: ArrayLike) -> FloatArray:
        """Euclidean distance of each point (k, 2) to each wall segment, shape (k, n)."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        p0 = self._walls[:, 0, :]
        e = self._walls[:, 1, :] - p0
        rel = p[:, None, :] - p0[None, :, :]  # (k, n, 2)
        s = np.clip(np.einsum("knj,nj->kn", rel, e) / np.einsum("nj,nj->n", e, e), 0.0, 1.0)
        closest = p0[None, :, :] + s[..., None] * e[None, :, :]
        return np.asarray(np.linalg.norm(p[:, None, :] - closest, axis=2))

    def crosses(self, a: ArrayLike, b: ArrayLike) -> bool:
        """Whether the straight move from point ``a`` to ``b`` touches or crosses any wall."""
        pa = np.asarray(a, dtype=float).reshape(2)
        pb = np.asarray(b, dtype=float).reshape(2)
        step = pb - pa
        length = float(np.hypot(step[0], step[1]))
        if length == 0.0:
            return False
        ranges, _ = self.cast_rays(pa, [np.arctan2(step[1], step[0])], max_range=length)
        return bool(np.isfinite(ranges[0]))


def _first_collinear_pair(lines: FloatArray) -> tuple[int, int] | None:
    """The first pair of lines (i < j) that coincide within the tolerances, else None."""
    n = lines.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            dphi = float(np.angle(np.exp(1j * (lines[i, 1] - lines[j, 1]))))
            same = abs(dphi) < _COLLINEAR_ANGLE_RAD and abs(lines[i, 0] - lines[j, 0]) < (
                _COLLINEAR_OFFSET_M
            )
            # (ρ, φ) and (−ρ, φ+π) are one line; with ρ ≥ 0 this only matters near ρ = 0.
            opposite = abs(abs(dphi) - np.pi) < _COLLINEAR_ANGLE_RAD and (
                lines[i, 0] + lines[j, 0] < _COLLINEAR_OFFSET_M
            )
            if same or opposite:
                return i, j
    return None


def _box(
    center: tuple[float, float], size: tuple[float, float], angle_deg: float, name: str
) -> list[Wall]:
    """The four walls of a rectangle (a cabinet, a pillar) rotated by ``angle_deg``."""
    c, s = np.cos(np.deg2rad(angle_deg)), np.sin(np.deg2rad(angle_deg))
    hx, hy = size[0] / 2.0, size[1] / 2.0
    local = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
    corners = [
        (round(center[0] + c * x - s * y, 6), round(center[1] + s * x + c * y, 6)) for x, y in local
    ]
    sides = ("south", "east", "north", "west")
    return [Wall(corners[k], corners[(k + 1) % 4], f"{name}_{sides[k]}") for k in range(4)]


# Room extent in the world frame; the robot starts at the origin, facing +x.
ROOM_X = (-2.0, 10.0)
ROOM_Y = (-2.0, 7.0)


def default_world() -> World:
    """The lab's simulated room, 12 m × 9 m, 18 walls.

    Outer walls with a chamfered north-east corner; a partition at x ≈ 4 that splits the room
    into two halves, with a doorway (its two pieces offset by 0.3 m, so they are not collinear)
    and a free end leaving a passage at the north; a rotated cabinet in the west half; a 45°
    pillar in the east half; a shelf against the south wall. The default route loops around the
    partition's upper piece, so the robot crosses the infinite lines of the partition, cabinet
    and pillar walls (their robot-frame ρ changes sign) and closes loops between the halves.
    """
    x0, x1 = ROOM_X
    y0, y1 = ROOM_Y
    walls = [
        Wall((x0, y0), (x1, y0), "outer_south"),
        Wall((x1, y0), (x1, 5.5), "outer_east"),
        Wall((x1, 5.5), (8.5, y1), "outer_chamfer"),
        Wall((8.5, y1), (x0, y1), "outer_north"),
        Wall((x0, y1), (x0, y0), "outer_west"),
        Wall((4.0, y0), (4.0, -0.7), "partition_low"),
        Wall((4.3, 0.7), (4.3, 4.4), "partition_high"),
        *_box((1.7, 2.8), (1.6, 0.8), 25.0, "cabinet"),
        *_box((6.3, 2.8), (0.7, 0.7), 45.0, "pillar"),
        Wall((6.0, -1.4), (8.6, -1.4), "shelf_front"),
        Wall((6.0, y0), (6.0, -1.4), "shelf_west"),
        Wall((8.6, -1.4), (8.6, y0), "shelf_east"),
    ]
    return World(walls, DEFAULT_POINTS)


#: Point landmarks of the default world (posts in free space, ≥ 0.7 m from the route and from
#: walls); observed only when ``SimConfig.points`` is on.
DEFAULT_POINTS = (
    (-1.5, -1.3),
    (2.0, -1.0),
    (4.8, -1.2),
    (9.3, -0.8),
    (9.2, 3.0),
    (7.0, 6.3),
    (3.0, 6.3),
    (-1.5, 3.5),
    (2.5, 4.6),
    (5.5, 4.5),
    (6.9, 1.0),
    (0.6, 1.0),
)
