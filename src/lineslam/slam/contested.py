"""Pairings the scan does not decide: withhold them rather than guess (lines only).

Nearest neighbour pairs each sighting with its closest compatible line and each line with its
closest sighting. Among nearly parallel walls a few tenths of D² decide which, and a pairing
taken at the gate's edge can turn the heading by a degree and decide whether a loop closes
later (issue 11: Belgioioso step 344, D² 5.7 against a gate of 5.99, three nearly parallel
short segments). Two contests are decided jointly here, after the scan's association:

- **A sighting inside the gates of two lines the map tells apart** (``contested_lines``):
  the two lines' own difference is not χ²(2)-compatible with zero under the joint covariance
  (``fuse_confidence``, the duplicate-fusion test of slam/fuse.py), so they are two walls, and
  the sighting, fitting both, cannot say which it is (with ``contested_margin`` δ: unless
  the other's D² exceeds the pick's by δ or more, a likelihood ratio e^(δ/2)). Two copies
  of one wall (a difference compatible with zero) are no contest: the nearer copy takes it,
  as before.
- **A line inside the gates of two sightings that overlap along it** (``contested_segments``):
  one wall seen as two parallel segments side by side — a wall and a shelf, a door recess, a
  glass front — fits at most one of them. Collinear pieces (a wall broken by a door) do not
  overlap and stay paired.

A withheld sighting is ambiguous: neither paired nor made a new feature (it lies inside a
gate). Its rival sighting, when NN left it unpaired, was ambiguous already.
"""

from __future__ import annotations

import numpy as np

from lineslam.config import Config
from lineslam.features.base import FloatArray
from lineslam.geometry import transform_points
from lineslam.slam.associate import Association, Compatibility, chi2_threshold
from lineslam.slam.fuse import pair_distances
from lineslam.slam.state import JointState


def _distinct_walls(state: JointState, a: np.ndarray, b: np.ndarray, gate: float) -> np.ndarray:
    """(k,) True where lines a_k, b_k differ by more than the fusion gate (two walls)."""
    if a.size == 0:
        return np.zeros(0, dtype=bool)
    d2, _ = pair_distances(state, a, b)
    return np.asarray(d2 >= gate)


def _overlap_along(world: FloatArray, i: int, k: int, phi: float) -> float:
    """Overlap (m; ≤ 0: none) of segments i and k (world ends, (m, 2, 2)) along direction φ."""
    d = np.array([-np.sin(phi), np.cos(phi)])
    ti, tk = world[i] @ d, world[k] @ d
    return float(min(ti.max(), tk.max()) - max(ti.min(), tk.min()))


def contested_observations(
    assoc: Association,
    compat: Compatibility,
    state: JointState,
    endpoints: FloatArray,
    config: Config,
) -> set[int]:
    """The paired observations whose pairing the scan does not decide (module docstring)."""
    cfg = config.association
    gated = compat.d2 < chi2_threshold(cfg.confidence, 2)
    withheld: set[int] = set()
    if cfg.contested_lines:
        fuse_gate = chi2_threshold(cfg.fuse_confidence, 2)
        for i, col in assoc.pairs:
            others = np.flatnonzero(gated[i])
            others = others[others != col]
            if cfg.contested_margin is not None:  # a rival clearly worse than the pick is none
                others = others[compat.d2[i, others] - compat.d2[i, col] < cfg.contested_margin]
            if others.size == 0:
                continue
            picked = np.full(others.size, compat.feature_indices[col])
            if _distinct_walls(state, picked, compat.feature_indices[others], fuse_gate).any():
                withheld.add(i)
    if cfg.contested_segments:
        world = transform_points(state.pose, endpoints.reshape(-1, 2)).reshape(-1, 2, 2)
        for i, col in assoc.pairs:
            rivals = [int(k) for k in np.flatnonzero(gated[:, col]) if k != i]
            if not rivals:
                continue
            phi = float(state.feature_values([int(compat.feature_indices[col])])[0, 1])
            if any(_overlap_along(world, i, k, phi) > 0.0 for k in rivals):
                withheld.add(i)
    return withheld


def withhold_contested(
    assoc: Association,
    compat: Compatibility,
    state: JointState,
    endpoints: FloatArray,
    config: Config,
) -> Association:
    """``assoc`` with the contested pairings (:func:`contested_observations`) made ambiguous."""
    cfg = config.association
    if not (cfg.contested_lines or cfg.contested_segments) or not assoc.pairs:
        return assoc
    withheld = contested_observations(assoc, compat, state, endpoints, config)
    if not withheld:
        return assoc
    return Association(
        pairs=[(i, c) for i, c in assoc.pairs if i not in withheld],
        new=list(assoc.new),
        ambiguous=sorted([*assoc.ambiguous, *withheld]),
    )
