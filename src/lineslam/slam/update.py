"""Pairs → one batched update: the only place that turns associations into ``state.update``.

Each pair (observation i, column c) of a :class:`Compatibility` contributes the innovation
v_ic, the Jacobians H_r, H_f of feature c and the observation covariance R_i aligned to the
prediction; the pairs of every kind observed at one instant are stacked into one update
(the joint NIS is then that of the whole instant).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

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
        for i, col in pairs:
            feat.append(int(compat.feature_indices[col]))
            v.append(compat.innovations[i, col])
            h_r.append(compat.h_r[col])
            h_f.append(compat.h_f[col])
            r.append(compat.observation_covariances[i, col])
    if not feat:
        return feat, None
    report = state.update(feat, np.array(v), np.array(h_r), np.array(h_f), np.array(r))
    return feat, report


def update_seen(
    state: JointState, groups: Sequence[tuple[Compatibility, Pairs]], step: int
) -> UpdateReport | None:
    """:func:`update_with_pairs`, then every updated feature counts as seen at ``step``."""
    feat, report = update_with_pairs(state, groups)
    for j in feat:
        state.features[j].seen(step)
    return report
