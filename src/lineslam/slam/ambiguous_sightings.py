"""Ambiguous point sightings update the robot without being paired (``points.ambiguous_update``).

Without ids, a sighting that two or three close landmarks fit alike (MRCLAM's tubes 0.18 m
apart; tied JCBB hypotheses) is neither paired nor added (slam/point_association.py), and its
information about the robot is lost. Whichever of the candidates it saw, it says almost the
same about the robot's pose. So the sighting is used against its candidate set as a whole:

- Weights β_c ∝ N(ν_c; 0, S_c) over the confirmed points c inside the pairing gate, as the
  association probabilities of Bar-Shalom & Tse's PDAF (with detection probability 1 and no
  clutter: the sighting is of one of the candidates); or (``points.ambiguous_weights:
  uniform``) alike: a robot whose heading is off makes the wrong neighbour the likeliest, and
  likelihood weights then feed it almost as a hard wrong pairing with little spread.
- The mixture of the candidates' predicted observations is moment-matched to one Gaussian
  observation: its mean ẑ = Σ β_c ẑ_c (so ν = Σ β_c ν_c), Jacobian H = Σ β_c H_c (robot
  part Σ β_c H_r,c, candidate c's part β_c H_f,c), and noise R + Σ β_c (ν_c − ν)(ν_c − ν)ᵀ
  (the spread of the candidates). This differs from PDAF's own covariance (which adds the
  spread after the update): the spread here enters S, so the gain shrinks along the
  direction in which the candidates disagree.
- ``"robot"``: a Schmidt (consider) update: only the robot's rows of x and P move (and its
  cross-covariances with the map); no landmark moves, none is paired, none is created.
  ``"joint"``: a full EKF update through the whole covariance (the candidates move by their
  weighted share of the gain).

The innovations are recomputed after the step's pairings have been applied (the sightings
are independent given the state), and only sightings that still fit at least
``points.ambiguous_min_candidates`` points are used. Not while re-localizing (under a large
heading σ the gate holds whole clusters the sighting may not belong to).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from lineslam.features.base import FeatureKind, FloatArray
from lineslam.geometry import wrap_angle
from lineslam.slam.associate import Association, Compatibility, chi2_threshold, compatibility
from lineslam.slam.state import MEASUREMENT_LINEARIZATION, POSE_DIM, JointState

if TYPE_CHECKING:
    from lineslam.config import Config
    from lineslam.records import PointObservations
    from lineslam.slam.repeats import PointRepeats


@dataclass(frozen=True)
class BlendedSighting:
    """One sighting's moment-matched observation against its candidates."""

    columns: list[int]  # the candidates' columns in the compatibility
    weights: FloatArray  # (k,) β_c, summing to 1
    innovation: FloatArray  # (2,) Σ β_c ν_c
    h_r: FloatArray  # (2, 3) Σ β_c H_r,c
    h_f: FloatArray  # (k, 2, 2) β_c H_f,c
    r: FloatArray  # (2, 2) R + the candidates' spread


def blend(
    compat: Compatibility,
    row: int,
    columns: list[int],
    scales: FloatArray | None = None,
    uniform: bool = False,
    spread_scale: float = 1.0,
) -> BlendedSighting:
    """The moment-matched observation of sighting ``row`` against candidate ``columns``;
    ``scales`` (2,): variance scales of its range and bearing noise (a repeated sighting,
    slam/repeats.py), applied to R before the spread is added. ``uniform``: every candidate
    weighs alike (the centroid and the whole spread of the set), not by its likelihood.
    ``spread_scale`` multiplies the spread (a repeated sighting of one cluster most likely
    sees the same member: its offset from the centroid comes back whole)."""
    cols = np.asarray(columns, dtype=np.intp)
    nu = compat.innovations[row, cols]  # (k, 2)
    if uniform:
        w = np.full(len(cols), 1.0 / len(cols))
    else:
        s = compat.covariances[row, cols]
        log_w = -0.5 * compat.d2[row, cols] - 0.5 * np.log(np.linalg.det(s))
        w = np.exp(log_w - log_w.max())
        w /= w.sum()
    mean = w @ nu
    spread = np.einsum("k,ki,kj->ij", w, nu - mean, nu - mean)
    r = np.einsum("k,kij->ij", w, compat.observation_covariances[row, cols])
    if scales is not None:
        d = np.sqrt(scales)
        r = r * d[:, None] * d[None, :]  # D R D: the correlation is kept
    r = r + spread_scale * spread
    return BlendedSighting(
        [int(c) for c in cols],
        w,
        mean,
        np.einsum("k,kij->ij", w, compat.h_r[cols]),
        w[:, None, None] * compat.h_f[cols],
        0.5 * (r + r.T),
    )


def blended_update(
    state: JointState, compat: Compatibility, sightings: list[BlendedSighting], joint: bool
) -> float:
    """One stacked update with the blended sightings (robot only, or ``joint``). Returns the
    update's NIS."""
    n, k = state.dim, len(sightings)
    h = np.zeros((2 * k, n))
    v = np.empty(2 * k)
    r = np.zeros((2 * k, 2 * k))
    for b, sighting in enumerate(sightings):
        rows = slice(2 * b, 2 * b + 2)
        h[rows, :POSE_DIM] = sighting.h_r
        for c, h_f in zip(sighting.columns, sighting.h_f, strict=True):
            start = POSE_DIM + 2 * int(compat.feature_indices[c])
            h[rows, start : start + 2] += h_f
        v[rows] = sighting.innovation
        r[rows, rows] = sighting.r
    p = state.P  # the whole covariance, mirrored (a writable view)
    hp = h @ p  # (2k, N)
    s = hp @ h.T + r
    if state.instant_pose_noise is not None:
        hr = h[:, :POSE_DIM]
        s += hr @ state.instant_pose_noise @ hr.T
    s = 0.5 * (s + s.T)
    gain_t = np.linalg.solve(s, hp)  # Kᵀ (2k, N)
    if not joint:
        gain_t[:, POSE_DIM:] = 0.0  # Schmidt: the map is a consider state
    x = state._x
    x[:n] += gain_t.T @ v
    x[2] = wrap_angle(float(x[2]))
    if joint:
        p -= gain_t.T @ hp
    else:
        robot = gain_t[:, :POSE_DIM].T @ hp  # K_r H P (3, N)
        p[:POSE_DIM, :] -= robot
        p[POSE_DIM:, :POSE_DIM] = p[:POSE_DIM, POSE_DIM:].T
    p[:] = 0.5 * (p + p.T)
    state._upper_stale = False
    state._robot_rows_stale = False
    return float(v @ np.linalg.solve(s, v))


def _candidates(
    compat: Compatibility, assoc: Association, groups: np.ndarray | None, gate: float
) -> dict[int, list[int]]:
    """Each ambiguous sighting's candidate columns: points inside the pairing gate that no
    other sighting of its scan paired with (one scan sees a landmark once)."""
    labels = np.zeros(compat.shape[0], dtype=int) if groups is None else np.asarray(groups)
    out: dict[int, list[int]] = {}
    for i in assoc.ambiguous:
        taken = {c for k, c in assoc.pairs if labels[k] == labels[i]}
        cols = [int(c) for c in np.flatnonzero(compat.d2[i] < gate) if int(c) not in taken]
        if cols:
            out[i] = cols
    return out


def update_with_ambiguous(
    state: JointState,
    points: PointObservations | None,
    item: tuple[Association, Compatibility] | None,
    groups: np.ndarray | None,
    config: Config,
    gate: float,
    relocalizing: bool,
    repeats: PointRepeats | None = None,
    stamp: float = 0.0,
) -> int:
    """With ``points.ambiguous_update`` on: the step's ambiguous sightings (after its pairings
    were applied) update the robot against their candidate sets. Returns how many did.

    ``repeats`` (points.repeat_*): a sighting's errors persist for seconds, so its R is scaled
    as a pairing's would be, for the latest sighting (paired or blended) of any candidate,
    and the candidates count as sighted at ``stamp``."""
    mode, cfg = config.points.ambiguous_update, config.points
    if mode == "off" or points is None or item is None or relocalizing or config.association.known:
        return 0
    floor = cfg.ambiguous_min_heading_sigma_deg
    if floor is not None and float(state.pose_covariance[2, 2]) < np.radians(floor) ** 2:
        return 0
    assoc, compat = item
    candidates = _candidates(compat, assoc, groups, gate)
    minimum = cfg.ambiguous_min_candidates
    candidates = {i: cols for i, cols in candidates.items() if len(cols) >= minimum}
    if cfg.ambiguous_tentative_confidence is not None:
        near = _near_tentative(
            state, points, sorted(candidates), cfg.ambiguous_tentative_confidence
        )
        candidates = {i: cols for i, cols in candidates.items() if i not in near}
    if not candidates:
        return 0
    rows = sorted(candidates)
    features = sorted({int(compat.feature_indices[c]) for i in rows for c in candidates[i]})
    fresh = compatibility(
        state,
        FeatureKind.POINT,
        points.measurements[rows],
        points.covariances[rows],
        feature_indices=np.asarray(features, dtype=np.intp),
        linearization=MEASUREMENT_LINEARIZATION[config.ekf.jacobians],
        gate_at_current=config.ekf.gate_jacobians == "current",
    )
    column = {j: c for c, j in enumerate(features)}
    blended: list[BlendedSighting] = []
    sighted: set[int] = set()
    for b, i in enumerate(rows):
        cols = [column[int(compat.feature_indices[c])] for c in candidates[i]]
        cols = [c for c in cols if fresh.d2[b, c] < gate]
        if len(cols) < minimum:
            continue
        ids = [state.features[features[c]].id for c in cols]
        scales = _repeat_scales(repeats, ids, stamp)
        uniform = cfg.ambiguous_weights == "uniform"
        grow = 1.0 if scales is None or not cfg.ambiguous_spread_repeats else float(scales.max())
        blended.append(blend(fresh, b, cols, scales, uniform, grow))
        sighted.update(ids)
    if not blended:
        return 0
    blended_update(state, fresh, blended, mode == "joint")
    if repeats is not None:
        repeats.note(sorted(sighted), stamp)
    return len(blended)


def _repeat_scales(repeats: PointRepeats | None, ids: list[int], stamp: float) -> FloatArray | None:
    """Variance scales (2,) for a sighting of one of the points ``ids`` at ``stamp``."""
    if repeats is None or not repeats.enabled:
        return None
    last = [t for t in (repeats.last_sighting(i) for i in ids) if t is not None and t < stamp]
    if not last:
        return None
    return repeats.variance_scales(np.array([stamp - max(last)]))[0]


def _near_tentative(
    state: JointState, points: PointObservations, rows: list[int], confidence: float
) -> set[int]:
    """The sightings among ``rows`` inside the ``confidence`` χ²(2) gate
    of a tentative point: the landmark seen may be one the map does not hold yet, and then
    none of the candidates is right."""
    tentative = state.indices_of_kind(FeatureKind.POINT, confirmed=False)
    if not rows or tentative.size == 0:
        return set()
    compat = compatibility(
        state,
        FeatureKind.POINT,
        points.measurements[rows],
        points.covariances[rows],
        feature_indices=tentative,
    )
    gate = chi2_threshold(confidence, 2)
    return {rows[b] for b in np.flatnonzero((compat.d2 < gate).any(axis=1))}
