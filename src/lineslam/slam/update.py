"""Pairs → one batched update: the only place that turns associations into ``state.update``.

Each pair (observation i, column c) of a :class:`Compatibility` contributes the innovation
v_ic, the Jacobians H_r, H_f of feature c and the observation covariance R_i aligned to the
prediction; the pairs of every kind observed at one instant are stacked into one update
(the joint NIS is then that of the whole instant).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from lineslam.config import Config
from lineslam.features.base import FeatureKind
from lineslam.geometry import wrap_angle
from lineslam.slam.associate import Compatibility
from lineslam.slam.state import JointState, UpdateReport

Pairs = Sequence[tuple[int, int]]


def update_with_pairs(
    state: JointState, groups: Iterable[tuple[Compatibility, Pairs]]
) -> tuple[list[int], UpdateReport | None]:
    """One batched EKF update with the pairs of every group (a compatibility and its pairs),
    stacked in order. Returns the updated features' state indices (in that order) and the
    update's report (None when there was no pair: the state is unchanged)."""
    feat: list[int] = []
    v, h_r, h_f, r = [], [], [], []
    for compat, pairs in groups:
        if not pairs:
            continue
        rows = np.fromiter((i for i, _ in pairs), dtype=np.intp, count=len(pairs))
        cols = np.fromiter((c for _, c in pairs), dtype=np.intp, count=len(pairs))
        feat += compat.feature_indices[cols].tolist()
        at = compat.slots(cols)  # the columns' places in the term arrays
        v.append(compat.innovations[rows, at])
        h_r.append(compat.h_r[at])
        h_f.append(compat.h_f[at])
        r.append(compat.observation_covariances[rows, at])
    if not feat:
        return feat, None
    if len(v) == 1:
        report = state.update(feat, v[0], h_r[0], h_f[0], r[0])
    else:
        report = state.update(
            feat, np.concatenate(v), np.concatenate(h_r), np.concatenate(h_f), np.concatenate(r)
        )
    return feat, report


def confirm_with_pairs(
    state: JointState, groups: Iterable[tuple[Compatibility, Pairs]], config: Config
) -> None:
    """The confirming update of tentative features (:func:`update_with_pairs`: they only
    counted their sightings so far); their first estimates settle as after any update."""
    settled, _ = update_with_pairs(state, groups)
    settle_first_estimates(state, settled, settling_updates(config))


def update_seen(
    state: JointState,
    groups: Sequence[tuple[Compatibility, Pairs]],
    step: int,
    settle_updates: Settling | None = None,
) -> UpdateReport | None:
    """:func:`update_with_pairs`, then every updated feature counts as seen at ``step`` (and
    its first estimate settles: :func:`settle_first_estimates`)."""
    feat, report = update_with_pairs(state, groups)
    for j in feat:
        state.features[j].seen(step)
    settle_first_estimates(state, feat, settle_updates)
    return report


@dataclass(frozen=True)
class Settling:
    """How long a feature's FEJ linearization point follows its estimate: through its first
    ``updates`` updates and, for a line, while its φ's σ exceeds ``sigma_rad`` or its
    Jacobian's lever error at 1σ, σφ·|ρ − ρ_robot|, exceeds ``lever_m``."""

    updates: int = 0
    sigma_rad: float | None = None
    lever_m: float | None = None

    @property
    def active(self) -> bool:
        return self.updates > 0 or self.sigma_rad is not None or self.lever_m is not None

    def unsettled_line(self, state: JointState, j: int) -> bool:
        """Line ``j``'s φ still too uncertain to fix its linearization point."""
        var = float(state.feature_covariances([j])[0, 1, 1])
        if self.sigma_rad is not None and var > self.sigma_rad**2:
            return True
        if self.lever_m is None:
            return False
        x, y = state.pose[:2].tolist()
        phi = float(state.feature_values([j])[0, 1])
        lever = abs(x * np.cos(phi) + y * np.sin(phi))  # ρ − ρ_robot
        return var * lever * lever > self.lever_m**2


def settling_updates(config: Config) -> Settling:
    """The settling rule of ``config`` (none without FEJ, where first estimates are unused)."""
    ekf = config.ekf
    if ekf.jacobians == "standard":
        return Settling()
    deg = ekf.first_estimate_sigma_deg
    return Settling(
        ekf.first_estimate_updates,
        None if deg is None else float(np.deg2rad(deg)),
        ekf.first_estimate_lever_m,
    )


def settle_first_estimates(
    state: JointState, feat: Sequence[int], settle_updates: Settling | None
) -> None:
    """Features still settling (``settle_updates``) take their updated estimate as their first
    estimate (the FEJ linearization point): one fixed point per feature once settled, but not
    its rough first sighting."""
    if settle_updates is None or not settle_updates.active:
        return
    for j in feat:
        info = state.features[j]
        if info.settled:
            continue
        info.settling_updates += 1
        info.first_estimate = state.feature_values([j])[0].copy()
        wide = info.kind == FeatureKind.LINE and settle_updates.unsettled_line(state, j)
        info.settled = info.settling_updates >= settle_updates.updates and not wide


def reanchor_first_estimates(state: JointState, config: Config) -> int:
    """Lines whose estimate moved too far from their first estimate (ekf.reanchor_deg, or the
    lever-arm error ekf.reanchor_lever_m at the robot's pose) take it as their new first
    estimate. Returns how many were re-anchored."""
    ekf = config.ekf
    if ekf.jacobians == "standard" or (ekf.reanchor_deg is None and ekf.reanchor_lever_m is None):
        return 0
    idx = state.indices_of_kind(FeatureKind.LINE)
    if idx.size == 0:
        return 0
    current = state.feature_values(idx)
    first = np.array([state.features[j].first_estimate for j in idx], dtype=float)
    turn = np.abs(wrap_angle(first[:, 1] - current[:, 1]))
    turn = np.minimum(turn, np.pi - turn)  # the other chart of the same line
    moved = np.zeros(idx.size, dtype=bool)
    if ekf.reanchor_deg is not None:
        moved |= turn > np.deg2rad(ekf.reanchor_deg)
    if ekf.reanchor_lever_m is not None:
        x, y = state.pose[:2]
        normal = x * np.cos(current[:, 1]) + y * np.sin(current[:, 1])  # ρ − ρ_robot
        moved |= turn * np.abs(normal) > ekf.reanchor_lever_m
    for j, value in zip(idx[moved].tolist(), current[moved], strict=True):
        state.features[j].first_estimate = value.copy()
    return int(moved.sum())
