"""`lineslam bench`: per-step filter cost against a bare rank-10 covariance update.

The reference operation is P − K S Kᵀ for an N×N P and a 10-row update (m = 5 line
observations): the irreducible O(m·N²) part of any EKF update. A whole lineslam step
(predict, associate, update, augment one new line) should cost a small multiple of it.
Each repetition starts from a fresh copy of the same state, so sizes stay fixed.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from lineslam.association import chi2_threshold, compatibility, nearest_neighbour
from lineslam.features.base import FeatureKind
from lineslam.features.lines import LINE_MODEL
from lineslam.geometry import compose
from lineslam.state import JointState

STAGES = ("predict", "associate", "update", "augment", "step")


def _random_map(n: int, rng: np.random.Generator) -> JointState:
    state = JointState([0.0, 0.0, 0.0], covariance=np.diag([1e-3, 1e-3, 1e-4]), capacity=n + 16)
    z = np.column_stack([rng.uniform(0.5, 30.0, n), rng.uniform(-np.pi, np.pi, n)])
    r = np.tile(np.diag([1e-3, 1e-4]), (n, 1, 1))
    state.augment(z, r, FeatureKind.LINE)
    for _ in range(3):  # correlate the map with the robot like a real run does
        state.predict(np.array([0.1, 0.0, 0.01]), np.diag([1e-4, 1e-4, 1e-5]))
    return state


def _median_ms(base: JointState, work: Callable[[JointState], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        state = base.copy()  # not timed
        t0 = time.perf_counter()
        work(state)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def filter_step_row(n: int, m: int = 5, repeats: int = 30, seed: int = 0) -> dict[str, Any]:
    """Median time (ms) of each stage and of a whole step, n features, m observed lines."""
    rng = np.random.default_rng(seed)
    base = _random_map(n, rng)
    gate = chi2_threshold(0.95)
    q = np.diag([1e-4, 1e-4, 1e-5])
    u = np.array([0.1, 0.0, 0.01])
    seen = rng.choice(n, size=m, replace=False)
    r_obs = np.tile(np.diag([1e-3, 1e-4]), (m + 1, 1, 1))
    # m observations of mapped lines from the predicted pose, plus one new line.
    pose = compose(base.pose, u)
    z_seen = LINE_MODEL.predict(pose, base.feature_values(seen))[0]
    z_seen[:, 0] = np.abs(z_seen[:, 0])
    z = np.vstack([z_seen + rng.normal(size=(m, 2)) * [0.005, 0.002], [[40.0, 0.5]]])

    predicted = base.copy()
    predicted.predict(u, q)
    compat = compatibility(predicted, FeatureKind.LINE, z, r_obs)
    assoc = nearest_neighbour(compat, gate)

    def update_with(state: JointState, c: Any, a: Any) -> None:
        obs = [i for i, _ in a.pairs]
        cols = [col for _, col in a.pairs]
        state.update(
            c.feature_indices[cols],
            c.innovations[obs, cols],
            c.h_r[cols],
            c.h_f[cols],
            c.observation_covariances[obs, cols],
        )

    def whole_step(state: JointState) -> None:
        state.predict(u, q)
        c = compatibility(state, FeatureKind.LINE, z, r_obs)
        a = nearest_neighbour(c, gate)
        update_with(state, c, a)
        state.augment(z[a.new], r_obs[a.new], FeatureKind.LINE)

    row: dict[str, Any] = {"n": n, "N": base.dim, "m": m, "paired": len(assoc.pairs)}
    row["predict_ms"] = _median_ms(base, lambda s: s.predict(u, q), repeats)
    row["associate_ms"] = _median_ms(
        predicted,
        lambda s: nearest_neighbour(compatibility(s, FeatureKind.LINE, z, r_obs), gate),
        repeats,
    )
    row["update_ms"] = _median_ms(predicted, lambda s: update_with(s, compat, assoc), repeats)
    row["augment_ms"] = _median_ms(
        predicted, lambda s: s.augment(z[assoc.new], r_obs[assoc.new], FeatureKind.LINE), repeats
    )
    row["step_ms"] = _median_ms(base, whole_step, repeats)

    dim = base.dim
    p = rng.normal(size=(dim, dim))
    p = p @ p.T
    k = rng.normal(size=(dim, 2 * m))
    s = rng.normal(size=(2 * m, 2 * m))
    s = s @ s.T + np.eye(2 * m)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.subtract(p, k @ s @ k.T, out=p)
        times.append(time.perf_counter() - t0)
    row["bare_rank10_ms"] = float(np.median(times) * 1e3)
    row["step_over_bare"] = row["step_ms"] / row["bare_rank10_ms"]
    return row


def filter_step_table(sizes: list[int], repeats: int = 30) -> list[dict[str, Any]]:
    return [filter_step_row(n, repeats=repeats) for n in sizes]


def format_filter_table(rows: list[dict[str, Any]]) -> Any:
    from rich.table import Table

    table = Table(title="filter step cost (median ms); m = 5 observed lines + 1 new")
    cols = [
        "n",
        "N",
        "predict_ms",
        "associate_ms",
        "update_ms",
        "augment_ms",
        "step_ms",
        "bare_rank10_ms",
        "step_over_bare",
    ]
    heads = [
        "n",
        "N",
        "predict",
        "associate",
        "update",
        "augment",
        "step",
        "bare P−KSKᵀ",
        "step/bare",
    ]
    for h in heads:
        table.add_column(h, justify="right")
    for r in rows:
        table.add_row(*[str(r[c]) if isinstance(r[c], int) else f"{r[c]:.3f}" for c in cols])
    return table
