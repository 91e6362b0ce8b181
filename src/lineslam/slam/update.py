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
        if not pairs:
            continue
        rows = np.fromiter((i for i, _ in pairs), dtype=np.intp, count=len(pairs))
        cols = np.fromiter((c for _, c in pairs), dtype=np.intp, count=len(pairs))
        feat += compat.feature_indices[cols].tolist()
        v.append(compat.innovations[rows, cols])
        h_r.append(compat.h_r[cols])
        h_f.append(compat.h_f[cols])
        r.append(compat.observation_covariances[rows, cols])
    if not feat:
        return feat, None
    if len(v) == 1:
        report = state.update(feat, v[0], h_r[0], h_f[0], r[0])
    else:
        report = state.update(
            feat, np.concatenate(v), np.concatenate(h_r), np.concatenate(h_f), np.concatenate(r)
        )
    return feat, report


def update_seen(
    state: JointState, groups: Sequence[tuple[Compatibility, Pairs]], step: int
) -> UpdateReport | None:
    """:func:`update_with_pairs`, then every updated feature counts as seen at ``step``."""
    feat, report = update_with_pairs(state, groups)
    for j in feat:
        state.features[j].seen(step)
    return report
