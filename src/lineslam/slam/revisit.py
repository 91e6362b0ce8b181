"""Recognizing mapped walls on return: a wider joint-compatibility search at revisits.

When the robot comes back to a place it mapped long ago, its pose error has grown, but the
filter's pose covariance — optimistic after hundreds of steps of correlated scan-matching and
line errors — has not grown as much: the old walls fall outside their χ² gates, the scan's
lines are augmented as new features, and the map gets a second copy of the corridor.

Following the relocation step of Tardós et al. (2002) and JCBB (Neira & Tardós 2001), the scan's
unmatched lines are searched again among the *old* confirmed lines near the robot (last seen
more than ``revisit_after_steps`` steps ago), with the robot's covariance inflated by
``revisit_sigma_*`` (a pose error the filter may not know about), and accepted only as a
jointly compatible hypothesis of at least ``revisit_min_pairs`` pairings whose walls are not
all parallel (one direction alone cannot fix a pose). The accepted pairings are then applied
as an ordinary update with the filter's real covariance: the loop is closed by the EKF, and
the correlations carry the correction to the recent part of the map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lineslam.config import Config
from lineslam.features.base import FeatureKind
from lineslam.geometry import line_residual, observe_line, stacked_segments, wrap_angle
from lineslam.geometry import segment_gaps as line_segment_gaps
from lineslam.records import LineObservations
from lineslam.slam.associate import Association, compatibility, gate_by_extent, jcbb_search
from lineslam.slam.map import grow_extents
from lineslam.slam.state import POSE_DIM, JointState, pose_variance_added
from lineslam.slam.update import settling_updates, update_seen


@dataclass(frozen=True)
class Revisit:
    """Pairs (observation index, feature state index) found by the revisit search."""

    pairs: list[tuple[int, int]]
    #: False when the verification (``revisit_verify_gain_m``) rejected the pairs found.
    verified: bool = True


def _spread_deg(phis: np.ndarray) -> float:
    """Largest angle between two of the lines' directions (0 … 90°)."""
    if phis.size < 2:
        return 0.0
    d = np.abs(np.angle(np.exp(2j * (phis[:, None] - phis[None, :])))) / 2.0
    return float(np.rad2deg(d.max()))


def search_pose_variances(state: JointState, config: Config) -> np.ndarray:
    """What the revisit search adds to the robot's variances (x, y, θ): the fixed
    ``revisit_sigma_*`` and, with ``revisit_sigma_scale`` c > 1, (c² − 1) times the filter's
    own variances (its σ scaled by c, the correlations kept)."""
    cfg = config.association
    s_xy, s_th = cfg.revisit_sigma_xy_m, np.deg2rad(cfg.revisit_sigma_theta_deg)
    extra = np.array([s_xy**2, s_xy**2, s_th**2])
    if cfg.revisit_sigma_scale != 1.0:
        extra = extra + (cfg.revisit_sigma_scale**2 - 1.0) * np.diag(state.pose_covariance)
    return extra


def old_lines_near(state: JointState, step: int, after_steps: int, radius_m: float) -> np.ndarray:
    """Confirmed lines last seen ``after_steps`` or more steps ago whose observed extent comes
    within ``radius_m`` of the robot."""
    old = [
        (int(j), info.extent)
        for j in state.indices_of_kind(FeatureKind.LINE, confirmed=True).tolist()
        if step - (info := state.features[j]).last_seen_step >= after_steps
        and info.extent is not None
    ]
    if not old:
        return np.zeros(0, dtype=int)
    idx = np.array([j for j, _ in old], dtype=int)
    ext = stacked_segments([e for _, e in old])  # (k, 2, 2)
    xy = state.pose[:2]
    a, ab = ext[:, 0], ext[:, 1] - ext[:, 0]
    to_robot = xy - a
    along = to_robot[:, 0] * ab[:, 0] + to_robot[:, 1] * ab[:, 1]
    t = np.clip(along / np.maximum(ab[:, 0] ** 2 + ab[:, 1] ** 2, 1e-12), 0.0, 1.0)
    gap = a + t[:, None] * ab - xy
    return idx[np.hypot(gap[:, 0], gap[:, 1]) <= radius_m]


def revisit_search(
    state: JointState, lines: LineObservations, unmatched: list[int], step: int, config: Config
) -> Revisit:
    """Pairs of unmatched observations with old lines that are jointly compatible under an
    inflated pose covariance (see the module docstring); empty when none is convincing."""
    cfg = config.association
    if len(unmatched) < cfg.revisit_min_pairs:
        return Revisit([])
    radius = config.map.view_range_m if cfg.revisit_radius_m is None else cfg.revisit_radius_m
    old = old_lines_near(state, step, cfg.revisit_after_steps, radius)
    if old.size < cfg.revisit_min_pairs:
        return Revisit([])
    extra = search_pose_variances(state, config)
    # The extents' slack is 2σ of the search's position σ (the fixed one when unscaled).
    s_xy = cfg.revisit_sigma_xy_m
    if cfg.revisit_sigma_scale != 1.0:
        s_xy = float(np.sqrt(max(extra[0], extra[1])))
    rows = np.asarray(unmatched, dtype=int)
    # The search sees the inflated pose covariance; the state is as before once it is done.
    with pose_variance_added(state, extra.tolist()):
        # Only a search (close_loops updates with the state's own Jacobians): with
        # ekf.gate_jacobians current, all of it, joint S too, at the current estimate.
        compat = compatibility(
            state,
            FeatureKind.LINE,
            lines.lines[rows],
            lines.covariances[rows],
            feature_indices=old,
            linearization="current" if config.ekf.gate_jacobians == "current" else None,
        )
        if cfg.max_segment_gap_m is not None:
            # The extents are placed with the pose error too: allow the inflated σ on top.
            compat = gate_by_extent(
                compat, state, lines.endpoints[rows], cfg.max_segment_gap_m + 2.0 * s_xy
            )
        search = jcbb_search(compat, state, cfg.confidence, cfg.jcbb_max_nodes)
    if search.exhausted or len(search.pairs) < cfg.revisit_min_pairs:
        return Revisit([])
    cols = np.array([c for _, c in search.pairs], dtype=int)
    phis = state.feature_values(compat.feature_indices[cols])[:, 1]
    if _spread_deg(phis) < cfg.revisit_min_spread_deg:
        return Revisit([])
    pairs = [(int(rows[i]), int(compat.feature_indices[c])) for i, c in search.pairs]
    verify = cfg.revisit_verify_gain_m is not None
    if verify and not verify_revisit(state, lines, pairs, unmatched, config):
        return Revisit(pairs, verified=False)
    return Revisit(pairs)


def close_loops(
    state: JointState, lines: LineObservations, assoc: Association, step: int, config: Config
) -> list[tuple[int, int]]:
    """The revisit search on the lines no feature took: its pairings are one more update, and
    those lines are no longer new (removed from ``assoc.new``). Returns the pairs as
    (observation index, feature id); empty when no loop was closed."""
    found = revisit_search(state, lines, assoc.new, step, config)
    if not found.pairs or not found.verified:
        return []
    rows = np.array([i for i, _ in found.pairs], dtype=int)
    features = np.array([j for _, j in found.pairs], dtype=int)
    compat = compatibility(
        state, FeatureKind.LINE, lines.lines[rows], lines.covariances[rows], features
    )
    update_seen(
        state, [(compat, [(k, k) for k in range(rows.size)])], step, settling_updates(config)
    )
    grow_extents(state, lines, found.pairs)
    taken = set(rows.tolist())
    assoc.new = [i for i in assoc.new if i not in taken]
    return [(i, state.features[j].id) for i, j in found.pairs]


# -- verification of a revisit hypothesis before it is applied -----------------------------------


def hypothesis_pose(
    state: JointState,
    lines: LineObservations,
    pairs: list[tuple[int, int]],
    prior_covariance: np.ndarray | None = None,
    iterations: int = 5,
) -> tuple[np.ndarray, float]:
    """The robot pose that the hypothesis' pairings imply, the map held fixed (Gauss-Newton on
    the pairs' innovations, each weighted by R + H_f P_ff H_fᵀ), with the current pose as a
    prior of ``prior_covariance`` when given. Returns the pose and the pairings' χ² there."""
    start = state.pose
    prior = np.zeros((3, 3)) if prior_covariance is None else np.linalg.inv(prior_covariance)
    pose = start.copy()
    chi2 = float("inf")
    for _ in range(iterations):
        off = pose - start
        off[2] = float(wrap_angle(off[2]))
        info, grad, chi2 = prior.copy(), -prior @ off, 0.0
        for i, j in pairs:
            z_hat, h_r, h_f = observe_line(pose, state.feature_values([j])[0])
            v, sign = line_residual(lines.lines[i], z_hat)
            d = np.diag([sign, 1.0])
            p_ff = state.covariance_block([POSE_DIM + 2 * j, POSE_DIM + 2 * j + 1])
            s = d @ lines.covariances[i] @ d + h_f @ p_ff @ h_f.T
            w = np.linalg.inv(s)
            info += h_r.T @ w @ h_r
            grad += h_r.T @ w @ v
            chi2 += float(v @ w @ v)
        step = np.linalg.lstsq(info, grad, rcond=None)[0]
        pose = pose + step
        pose[2] = float(wrap_angle(pose[2]))
    return pose, chi2


def scan_support(
    state: JointState, endpoints: np.ndarray, pose: np.ndarray, tolerance_m: float, max_gap_m: float
) -> np.ndarray:
    """Which observed segments lie on a confirmed map line when placed at ``pose``: both
    endpoints within ``tolerance_m`` of the line and the segment within ``max_gap_m`` of its
    extent (along the line). Returns a boolean mask (m,)."""
    m = int(endpoints.shape[0])
    idx = state.indices_of_kind(FeatureKind.LINE, confirmed=True)
    if m == 0 or idx.size == 0:
        return np.zeros(m, dtype=bool)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    world = endpoints @ np.array([[c, s], [-s, c]]) + pose[:2]  # (m, 2, 2)
    values = state.feature_values(idx)
    normals = np.stack([np.cos(values[:, 1]), np.sin(values[:, 1])], axis=1)  # (n, 2)
    off = np.abs(world @ normals.T - values[:, 0])  # (m, 2, n)
    near = (off <= tolerance_m).all(axis=1)  # (m, n)
    extents = stacked_segments([state.features[j].extent for j in idx.tolist()])
    gaps = line_segment_gaps(world, values, extents)
    return (near & (gaps <= max_gap_m)).any(axis=1)


def verify_revisit(
    state: JointState,
    lines: LineObservations,
    pairs: list[tuple[int, int]],
    unmatched: list[int],
    config: Config,
) -> bool:
    """Does the hypothesis explain clearly more of the scan than the no-closure alternative?

    The pose the pairings imply (the current pose as a prior with the search's inflated
    covariance, the map held fixed) against the current pose: the length of the scan's
    unmatched segments lying on a confirmed map line (:func:`scan_support`: endpoints on the
    line, segment on its extent) must grow by ``revisit_verify_gain_m``. The segments the
    ordinary association took are left out: a true closure moves the recent map with the robot,
    so they say nothing about it. A false closure in clutter pairs short segments with walls
    whose (ρ, φ) agree under the inflated covariance but whose extents or endpoints do not (the
    geometric verification of a loop hypothesis on the sensor data, as in place recognition)."""
    cfg = config.association
    prior = state.pose_covariance + np.diag(search_pose_variances(state, config))
    moved, _ = hypothesis_pose(state, lines, pairs, prior)
    ends = lines.endpoints[np.asarray(unmatched, dtype=int)].reshape(-1, 2, 2)
    length = np.hypot(ends[:, 1, 0] - ends[:, 0, 0], ends[:, 1, 1] - ends[:, 0, 1])
    tol, gap = cfg.revisit_verify_tolerance_m, cfg.revisit_verify_gap_m
    before = float(length[scan_support(state, ends, state.pose, tol, gap)].sum())
    after = float(length[scan_support(state, ends, moved, tol, gap)].sum())
    assert cfg.revisit_verify_gain_m is not None
    return after >= before + cfg.revisit_verify_gain_m
