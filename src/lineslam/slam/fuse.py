"""Duplicate-feature fusion: two line features that are one wall become one feature.

A wall re-seen after drift, before the revisit search (slam/revisit.py) or an ordinary
association recognizes it, is augmented as a new line: the map then holds two copies of it,
and later sightings update one copy or the other. Once a loop closure has pulled the two
copies together — or simply as their estimates converge — the filter's own joint covariance
can tell that they are one wall: the difference d = f_a − T(f_b) of the two lines (T: the
other chart (−ρ, φ + π) when their normals point opposite ways, a wall through the origin)
has covariance C = H P Hᵀ with H = [I, −∂T], cross terms included, and a copy makes
dᵀ C⁻¹ d small (χ²(2)). Their observed extents must also overlap or nearly so: collinear walls
of a corridor with a door between them are not one wall. Two lines last seen at the same step
were two segments of one scan — two walls (a corridor's sides, far from the origin, have
marginal σ of metres, and only the cross terms tell them apart) — and are not fused.

The fusion is the EKF update with the measurement "the two lines coincide" (d = 0, with a
near-zero noise): it conditions the whole state on the copies being one — every correlated
feature and the robot move with it, which is the loop closure the duplicate stood in the way
of — after which the younger copy carries no information of its own and leaves x and P
(its extent and life-cycle counters go to the survivor). The constraint is linear in the
chart, so one update is exact, and conditioning never enlarges a covariance.

Several copies of one wall form a group: the pairs fused at once are chosen greedily by D²
as a forest (one constraint per edge: a spanning tree states that the whole group is one
line) and a pair joins only if the set stays jointly compatible (χ² with 2 dof per pair,
Neira & Tardós 2001), so that a chain of individually plausible pairs cannot fuse walls that
are jointly not one. The younger copies of each group are deleted; the oldest line survives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lineslam.config import Config
from lineslam.features.base import FeatureKind, FloatArray
from lineslam.geometry import wrap_angle
from lineslam.slam.associate import chi2_threshold
from lineslam.slam.map import grow_extent
from lineslam.slam.state import JointState, constrain_features, feature_cross_covariances

#: σ of the "two lines coincide" measurement (m, rad): near-perfect, but keeping S positive
#: definite when the copies are already almost equal.
COINCIDENT_SIGMA = (1e-4, 1e-5)


@dataclass(frozen=True)
class FuseSettings:
    """The fusion's gates (from ``association.fuse_*``)."""

    confidence: float = 0.99
    max_gap_m: float = 0.5
    floor_rho_m: float = 0.0
    floor_phi_rad: float = 0.0
    skip_seen_together: bool = True

    @classmethod
    def from_config(cls, config: Config) -> FuseSettings:
        cfg = config.association
        return cls(
            cfg.fuse_confidence,
            cfg.fuse_max_gap_m,
            cfg.fuse_floor_rho_m,
            float(np.deg2rad(cfg.fuse_floor_phi_deg)),
            cfg.fuse_skip_seen_together,
        )

    @property
    def floor(self) -> FloatArray:
        return np.diag([self.floor_rho_m**2, self.floor_phi_rad**2])


@dataclass(frozen=True)
class Duplicate:
    """Two line features (state indices) that look like one wall: ``sign`` −1 when ``b`` is
    compared in the other chart (−ρ, φ + π); ``d2`` the Mahalanobis distance of the pair."""

    a: int
    b: int
    sign: float
    d2: float


def chart_differences(values_a: FloatArray, values_b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """d = f_a − T(f_b) (k, 2) and the chart signs (k,): T is the identity, or (−ρ, φ + π)
    when the lines' normals are more than 90° apart (the same line written the other way)."""
    dphi = wrap_angle(values_a[:, 1] - values_b[:, 1])
    flip = np.abs(dphi) > np.pi / 2
    sign = np.where(flip, -1.0, 1.0)
    d_phi = np.where(flip, wrap_angle(dphi - np.pi), dphi)
    return np.column_stack([values_a[:, 0] - sign * values_b[:, 0], d_phi]), sign


def _jacobians(sign: FloatArray) -> tuple[FloatArray, FloatArray]:
    """∂d/∂f_a (k, 2, 2) = I and ∂d/∂f_b (k, 2, 2) = −diag(sign, 1)."""
    k = sign.shape[0]
    h_a = np.broadcast_to(np.eye(2), (k, 2, 2)).copy()
    h_b = np.zeros((k, 2, 2))
    h_b[:, 0, 0] = -sign
    h_b[:, 1, 1] = -1.0
    return h_a, h_b


def difference_covariance(
    state: JointState, pairs: list[Duplicate], floor: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """The stacked differences d (2k,) of ``pairs`` and their joint covariance (2k × 2k) from
    P, cross terms between every feature involved included (plus ``floor`` on each pair)."""
    a = np.array([p.a for p in pairs], dtype=int)
    b = np.array([p.b for p in pairs], dtype=int)
    features = np.unique(np.concatenate([a, b]))
    where = {int(f): i for i, f in enumerate(features)}
    rows = (JointState.offset(0) + 2 * features[:, None] + np.arange(2)).ravel()
    block = state.covariance_block(rows)
    d, sign = chart_differences(state.feature_values(a), state.feature_values(b))
    h_a, h_b = _jacobians(sign)
    h = np.zeros((2 * len(pairs), 2 * features.size))
    for e in range(len(pairs)):
        h[2 * e : 2 * e + 2, 2 * where[int(a[e])] : 2 * where[int(a[e])] + 2] = h_a[e]
        h[2 * e : 2 * e + 2, 2 * where[int(b[e])] : 2 * where[int(b[e])] + 2] = h_b[e]
    cov = h @ block @ h.T
    if floor is not None:
        cov += np.kron(np.eye(len(pairs)), floor)
    return d.ravel(), 0.5 * (cov + cov.T)


def _mahalanobis(d: FloatArray, cov: FloatArray) -> float:
    try:
        return float(d @ np.linalg.solve(cov, d))
    except np.linalg.LinAlgError:
        return np.inf


def _near_pairs(state: JointState, lines: np.ndarray, settings: FuseSettings) -> np.ndarray:
    """Index pairs (k, 2) into ``lines`` that may pass the χ² gate: a conservative per-axis
    test with the marginal σ (σ of a difference ≤ σ_a + σ_b whatever the correlation)."""
    values = state.feature_values(lines)
    sigma = np.sqrt(np.maximum(np.diagonal(state.feature_covariances(lines), axis1=1, axis2=2), 0))
    limit = np.sqrt(chi2_threshold(settings.confidence, 2))
    floor = np.array([settings.floor_rho_m, settings.floor_phi_rad])
    ia, ib = axis_neighbours(values[:, 1], limit * sigma[:, 1], limit * settings.floor_phi_rad)
    d, _ = chart_differences(values[ia], values[ib])
    bound = limit * (sigma[ia] + sigma[ib] + floor)
    near = np.all(np.abs(d) <= bound, axis=1)
    return np.column_stack([ia[near], ib[near]])


def axis_neighbours(
    phi: FloatArray, reach: FloatArray, floor: float
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (a < b, in ``np.triu_indices`` order) that include every pair whose normals'
    axes (φ mod π, the chart difference of :func:`chart_differences`) are at most
    reach_a + reach_b + floor apart; usually far fewer than all pairs.

    A pair is looked for from its line of larger reach r, within 2r + floor of it (and a
    1e-9 margin for the rounding of the two ways of taking the difference), by a binary
    search over the sorted axes (three copies, a period apart, for the wrap-around).
    """
    n = phi.shape[0]
    if n < 2 or not (np.all(np.isfinite(phi)) and np.all(np.isfinite(reach))):
        ia, ib = np.triu_indices(n, 1)
        return ia, ib
    axis = np.mod(phi, np.pi)
    window = np.minimum(2.0 * reach + floor + 1e-9, 0.5 * np.pi)
    order = np.argsort(axis, kind="stable")
    ordered = axis[order]
    copies = np.concatenate([ordered - np.pi, ordered, ordered + np.pi])
    lo = np.searchsorted(copies, axis - window, side="left")
    hi = np.searchsorted(copies, axis + window, side="right")
    counts = hi - lo
    owner = np.repeat(np.arange(n), counts)
    offset = np.arange(owner.size) - np.repeat(np.cumsum(counts) - counts, counts)
    other = order[(np.repeat(lo, counts) + offset) % n]
    keep = (other != owner) & (reach[other] <= reach[owner])
    a, b = np.minimum(owner, other)[keep], np.maximum(owner, other)[keep]
    key = np.unique(a * n + b)
    return key // n, key % n


def extent_gaps(extents_a: FloatArray, extents_b: FloatArray, lines_a: FloatArray) -> FloatArray:
    """Gap (k,) along line a_k between the extents (k, 2, 2) of a_k and b_k, 0 when they
    overlap: :func:`lineslam.geometry.segment_gaps` for pairs rather than all against all."""
    direction = np.column_stack([-np.sin(lines_a[:, 1]), np.cos(lines_a[:, 1])])
    t_a = np.einsum("kpd,kd->kp", extents_a, direction)
    t_b = np.einsum("kpd,kd->kp", extents_b, direction)
    lo_a, hi_a = t_a.min(axis=1), t_a.max(axis=1)
    lo_b, hi_b = t_b.min(axis=1), t_b.max(axis=1)
    return np.maximum(0.0, np.maximum(lo_b - hi_a, lo_a - hi_b))


def find_duplicates(state: JointState, settings: FuseSettings) -> list[Duplicate]:
    """Pairs of confirmed lines that pass the joint χ²(2) gate (cross terms included) and whose
    extents lie within ``settings.max_gap_m`` of each other along the line, by D²."""
    lines = state.indices_of_kind(FeatureKind.LINE, confirmed=True)
    lines = np.array([j for j in lines if state.features[int(j)].extent is not None], dtype=int)
    if lines.size < 2:
        return []
    near = _near_pairs(state, lines, settings)
    if near.size == 0:
        return []
    a, b = lines[near[:, 0]], lines[near[:, 1]]
    extents = np.array([state.features[int(j)].extent for j in lines])
    gaps = extent_gaps(extents[near[:, 0]], extents[near[:, 1]], state.feature_values(a))
    close = gaps <= settings.max_gap_m
    if settings.skip_seen_together:
        seen = np.array([state.features[int(j)].last_seen_step for j in lines])
        close &= seen[near[:, 0]] != seen[near[:, 1]]
    a, b = a[close], b[close]
    d2, signs = pair_distances(state, a, b, settings.floor)
    keep = d2 < chi2_threshold(settings.confidence, 2)
    found = [
        Duplicate(ja, jb, sign, dd)
        for ja, jb, sign, dd in zip(
            a[keep].tolist(), b[keep].tolist(), signs[keep].tolist(), d2[keep].tolist(), strict=True
        )
    ]
    return sorted(found, key=lambda p: p.d2)


def pair_distances(
    state: JointState, a: np.ndarray, b: np.ndarray, floor: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """D² (k,) of d = f_a − T(f_b) under C = P_aa − P_ab Jᵀ − J P_ba + J P_bb Jᵀ (+ floor),
    J = ∂T, for pairs of features (a_k, b_k); and the chart signs (k,)."""
    d, sign = chart_differences(state.feature_values(a), state.feature_values(b))
    j = np.zeros((a.size, 2, 2))
    j[:, 0, 0], j[:, 1, 1] = sign, 1.0
    p_ab = feature_cross_covariances(state, a, b)
    jt = j.transpose(0, 2, 1)
    cov = (
        state.feature_covariances(a)
        + j @ state.feature_covariances(b) @ jt
        - p_ab @ jt
        - j @ p_ab.transpose(0, 2, 1)
    )
    if floor is not None:
        cov = cov + floor
    det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] * cov[:, 1, 0]
    quad = (
        cov[:, 1, 1] * d[:, 0] ** 2
        - (cov[:, 0, 1] + cov[:, 1, 0]) * d[:, 0] * d[:, 1]
        + cov[:, 0, 0] * d[:, 1] ** 2
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        d2 = np.where(det > 0.0, quad / det, np.inf)
    return d2, sign


def jointly_compatible(
    state: JointState, candidates: list[Duplicate], settings: FuseSettings
) -> list[Duplicate]:
    """The pairs to fuse at once: taken by increasing D² as a forest (a pair whose lines are
    already joined adds nothing), each kept only if all kept so far stay jointly compatible
    (D² of the stacked differences under the χ² quantile with 2 dof per pair)."""
    parent: dict[int, int] = {}

    def root(i: int) -> int:
        while parent.setdefault(i, i) != i:
            i = parent[i]
        return i

    kept: list[Duplicate] = []
    for pair in candidates:
        ra, rb = root(pair.a), root(pair.b)
        if ra == rb:
            continue
        trial = [*kept, pair]
        d, cov = difference_covariance(state, trial, settings.floor)
        if _mahalanobis(d, cov) < chi2_threshold(settings.confidence, 2 * len(trial)):
            kept.append(pair)
            parent[ra] = rb
    return kept


def _groups(state: JointState, pairs: list[Duplicate]) -> list[list[int]]:
    """The fused groups (state indices), each sorted oldest first (the survivor)."""
    parent: dict[int, int] = {}

    def root(i: int) -> int:
        while parent.setdefault(i, i) != i:
            i = parent[i]
        return i

    for p in pairs:
        parent[root(p.a)] = root(p.b)
    members: dict[int, list[int]] = {}
    for i in list(parent):
        members.setdefault(root(i), []).append(i)

    def age(j: int) -> tuple[int, int]:
        return state.features[j].created_step, state.features[j].id

    return [sorted(g, key=age) for g in members.values()]


def fuse(state: JointState, pairs: list[Duplicate]) -> list[int]:
    """Apply "these lines coincide" for every pair as one EKF update, then keep the oldest line
    of each group (its extent grown by the others', their counters merged) and delete the
    rest. Returns the deleted features' ids."""
    if not pairs:
        return []
    a = np.array([p.a for p in pairs], dtype=int)
    b = np.array([p.b for p in pairs], dtype=int)
    d, sign = chart_differences(state.feature_values(a), state.feature_values(b))
    h_a, h_b = _jacobians(sign)
    r = np.broadcast_to(np.diag(np.square(COINCIDENT_SIGMA)), (len(pairs), 2, 2))
    constrain_features(state, (a, b), -d, np.stack([h_a, h_b]), r)
    drop: list[int] = []
    for group in _groups(state, pairs):
        survivor = state.features[group[0]]
        for j in group[1:]:
            copy = state.features[j]
            if copy.extent is not None:
                grow_extent(state, group[0], np.asarray(copy.extent))
            survivor.observed += copy.observed
            survivor.last_seen_step = max(survivor.last_seen_step, copy.last_seen_step)
            survivor.misses = min(survivor.misses, copy.misses)
            if survivor.truth_id < 0:
                survivor.truth_id = copy.truth_id
            drop.append(j)
    ids = [state.features[j].id for j in drop]
    state.remove(drop)
    return ids


def fuse_duplicates(state: JointState, step: int, config: Config, closed: bool) -> list[int]:
    """The step's fusion (``association.fuse``): every ``fuse_every_steps`` steps and right
    after a revisit closed a loop. Run after every other change of the step's map (removal
    renumbers features). Returns the ids of the copies deleted."""
    cfg = config.association
    if not cfg.fuse or (not closed and step % cfg.fuse_every_steps != 0):
        return []
    settings = FuseSettings.from_config(config)
    candidates = find_duplicates(state, settings)
    if not candidates:
        return []
    return fuse(state, jointly_compatible(state, candidates, settings))
