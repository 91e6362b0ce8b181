"""Victoria Park (Guivant & Nebot) as preprocessed in GTSAM's ``victoria_park.txt``.

Lines::

    ODOMETRY id1 id2 dx dy dθ  v1 v2 v3 v4 v5 v6      (upper triangle of a 3×3 matrix)
    LANDMARK pose_id landmark_id x y  w1 w2 w3         (upper triangle of a 2×2 matrix)

The file has no timestamps, so the **pose id is the stamp** (poses and landmarks share one id
counter, so stamps jump by 2 where a new landmark id was used). Per pose, a MotionRecord (the
increment id1 → id2) comes first, then one PointObservations with that pose's sightings
converted from (x, y) in the robot frame to (range, bearing), the covariance propagated with the
Jacobian of the Cartesian → polar map, and ids = landmark_id (known association; the pipeline
may ignore it).

The matrix terms: the README calls them information terms, but as information they would be
absurd (σ = 100 m on a 0.1 m step); GTSAM's loader classifies exactly this pattern
(``v1 0 0 v4 0 v6``) as a *covariance* and builds ``Gaussian::Covariance`` from it, which gives
σx = 1 cm, σy = σθ = 2 mm/mrad per step and σ = 0.63 m on each landmark coordinate. So the
default is ``noise_terms="covariance"``; ``"information"`` inverts them instead.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Literal

import numpy as np

from lineslam.errors import SourceError
from lineslam.records import FloatArray, MotionRecord, PointObservations, Record
from lineslam.sources.base import (
    FileSource,
    SourceOptions,
    check_table_values,
    parse_floats,
    require_file,
)

NoiseTerms = Literal["covariance", "information"]


def polar_from_cartesian(x: float, y: float, cov_xy: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(range, bearing) of a point and its covariance J Σ Jᵀ, J = ∂(r, b)/∂(x, y)."""
    r2 = x * x + y * y
    r = math.sqrt(r2)
    jac = np.array([[x / r, y / r], [-y / r2, x / r2]])
    cov = jac @ cov_xy @ jac.T
    return np.array([r, math.atan2(y, x)]), 0.5 * (cov + cov.T)  # exactly symmetric


def _symmetric(terms: FloatArray, size: int) -> FloatArray:
    """Row-major upper-triangle terms → a symmetric matrix."""
    m = np.zeros((size, size))
    m[np.triu_indices(size)] = terms
    return m + np.triu(m, 1).T


class VictoriaSource(FileSource):
    """Reads victoria_park.txt front to back; see the module docstring."""

    kind = "victoria"

    def __init__(
        self,
        path: Path,
        options: SourceOptions | None = None,
        *,
        noise_terms: NoiseTerms = "covariance",
    ) -> None:
        path = Path(path)
        require_file(path, "Victoria Park file")
        super().__init__(path, options or SourceOptions())
        self.noise_terms = noise_terms

    def _covariance(self, terms: FloatArray, size: int, where: str) -> FloatArray:
        m = _symmetric(terms, size)
        try:
            np.linalg.cholesky(m)
        except np.linalg.LinAlgError as err:
            raise SourceError(
                f"{where}: noise matrix {terms.tolist()} is not positive definite"
            ) from err
        if self.noise_terms == "information":
            m = np.asarray(np.linalg.inv(m), dtype=np.float64)
        return m

    def _lines(self) -> Iterator[tuple[str, str, list[str]]]:
        lineno = 0
        try:
            with open(self.path or "", "rb") as fh:
                for raw in fh:
                    lineno += 1
                    where = f"{self.name}:{lineno}"
                    try:
                        tokens = raw.decode("utf-8").split()
                    except UnicodeDecodeError as err:
                        raise SourceError(f"{where}: not text (invalid UTF-8)") from err
                    if tokens and not tokens[0].startswith("#"):
                        yield where, tokens[0], tokens
        except OSError as err:
            raise SourceError(f"{self.name}:{lineno + 1}: cannot read: {err}") from err

    def _records(self) -> Iterator[Record]:
        pose: int | None = None  # the current pose id (id2 of the last ODOMETRY)
        group: list[tuple[FloatArray, FloatArray, int]] = []
        count = 0

        def flush() -> PointObservations | None:
            if not group or pose is None:
                return None
            return PointObservations(
                stamp=float(pose),
                measurements=np.array([z for z, _, _ in group]),
                covariances=np.array([c for _, c, _ in group]),
                ids=np.array([i for *_, i in group], dtype=np.int64),
            )

        for where, kind, tokens in self._lines():
            if kind == "ODOMETRY":
                if len(tokens) != 12:
                    raise SourceError(f"{where}: ODOMETRY has {len(tokens)} fields, expected 12")
                id1, id2 = _ids(tokens[1:3], where, kind)
                values = parse_floats(tokens[3:], where, kind)
                check_table_values(values, tokens[3:], where, kind)
                if pose is not None and id1 != pose:
                    raise SourceError(
                        f"{where}: ODOMETRY {id1} → {id2} does not continue from pose {pose}"
                    )
                if id2 <= id1:
                    raise SourceError(f"{where}: ODOMETRY {id1} → {id2} goes back in pose order")
                obs = flush()
                if obs is not None:
                    yield obs
                group = []
                scale = self.options.victoria_odometry_sigma_scale
                cov = self._covariance(values[3:], 3, where) * scale**2
                pose = id2
                count += 1
                yield MotionRecord(stamp=float(id2), delta=values[:3].copy(), covariance=cov)
            elif kind == "LANDMARK":
                if len(tokens) != 8:
                    raise SourceError(f"{where}: LANDMARK has {len(tokens)} fields, expected 8")
                pose_id, landmark_id = _ids(tokens[1:3], where, kind)
                values = parse_floats(tokens[3:], where, kind)
                check_table_values(values, tokens[3:], where, kind)
                if pose is None:
                    pose = pose_id  # sightings from the first pose, before any motion
                if pose_id != pose:
                    raise SourceError(
                        f"{where}: LANDMARK of pose {pose_id} after pose {pose} (out of order)"
                    )
                x, y = float(values[0]), float(values[1])
                if not (math.isfinite(x) and math.isfinite(y)) or x == y == 0.0:
                    raise SourceError(f"{where}: LANDMARK at ({x}, {y}) has no range/bearing")
                z, cov = polar_from_cartesian(x, y, self._covariance(values[2:], 2, where))
                group.append((z, cov, landmark_id))
                count += 1
            else:
                raise SourceError(
                    f"{where}: unknown line type {kind[:20]!r} (not a Victoria file?)"
                )
        obs = flush()
        if obs is not None:
            yield obs
        if count == 0:
            raise SourceError(f"{self.name}: no ODOMETRY or LANDMARK lines")


def _ids(tokens: list[str], where: str, kind: str) -> tuple[int, int]:
    try:
        a, b = (int(t) for t in tokens)
    except ValueError as err:
        raise SourceError(f"{where}: {kind} ids {' '.join(tokens)!r} are not integers") from err
    if not (0 <= a <= MAX_ID and 0 <= b <= MAX_ID):
        raise SourceError(f"{where}: {kind} ids {a} {b} are negative or beyond {MAX_ID}")
    return a, b


#: Pose and landmark ids: non-negative, and exact as float stamps (≤ 2⁵³).
MAX_ID = 2**53
