"""Correlated repeated sightings of a wall (slam/repeats.py, line_repeat_correlation)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from lineslam.config import Config
from lineslam.features import FeatureKind, model_for
from lineslam.records import LineObservations
from lineslam.slam.associate import Association, compatibility
from lineslam.slam.repeats import inflate_repeated_sightings, repeat_inflation
from lineslam.slam.state import JointState
from lineslam.slam.step import segment_model_error

STEP = 10


def _config(rho: float) -> Config:
    return Config.model_validate(
        {
            "association": {
                "line_sigma_rho_m": 0.02,
                "line_sigma_phi_deg": 0.5,
                "line_repeat_correlation": rho,
            }
        }
    )


def _scene(config: Config) -> tuple[JointState, LineObservations, np.ndarray, list[int]]:
    """Three walls seen from (3, 0.5, 0.2): x = 2 (behind: its observation has the other sign
    than the prediction), y = 4 and y = −3. The first two were updated at the previous step,
    the third three steps ago."""
    pose = np.array([3.0, 0.5, 0.2])
    state = JointState(pose, np.diag([0.01, 0.01, 0.001]))
    walls = np.array([[2.0, 0.0], [4.0, np.pi / 2], [3.0, -np.pi / 2]])
    ids = state.augment(walls, np.tile(np.eye(2) * 1e-4, (3, 1, 1)), FeatureKind.LINE, STEP - 3)
    for fid, last in zip(ids, (STEP - 1, STEP - 1, STEP - 3), strict=True):
        state.features[state.index_of(fid)].last_seen_step = last
    predicted, _, _ = model_for(FeatureKind.LINE).predict(pose, walls)
    z = predicted.copy()
    flip = z[:, 0] < 0
    z[flip, 0] *= -1.0
    z[flip, 1] += np.pi
    z[:, 1] = np.angle(np.exp(1j * z[:, 1]))
    # Segments 2 m long, off the lines' foot points (so the model error has a ρ–φ cross term).
    d = np.stack([-np.sin(z[:, 1]), np.cos(z[:, 1])], axis=1)
    foot = z[:, :1] * np.stack([np.cos(z[:, 1]), np.sin(z[:, 1])], axis=1)
    ends = np.stack([foot + 1.0 * d, foot + 3.0 * d], axis=1)
    fit = np.array([[[4e-5, 1e-5], [1e-5, 2e-5]]] * 3)
    raw = LineObservations(0.0, z, fit, ends)
    cfg = config.association
    error = segment_model_error(raw, cfg)
    lines = LineObservations(0.0, z, fit + error, ends)
    return state, lines, error, [state.index_of(f) for f in ids]


def test_consecutive_sightings_get_the_inflated_model_error_and_a_gap_does_not() -> None:
    rho = 0.4
    config = _config(rho)
    state, lines, error, idx = _scene(config)
    compat = compatibility(state, FeatureKind.LINE, lines.lines, lines.covariances, idx)
    assoc = Association(pairs=[(0, 0), (1, 1), (2, 2)])
    out = inflate_repeated_sightings(state, (assoc, compat), lines, error, STEP, config)
    assert out is not None
    r_new = out[1].observation_covariances
    r_old = compat.observation_covariances
    predicted, _, _ = model_for(FeatureKind.LINE).predict(state.pose, state.feature_values(idx))
    _, error_aligned = model_for(FeatureKind.LINE).innovations(lines.lines, error, predicted)
    f = repeat_inflation(rho)
    assert f == pytest.approx(1.4 / 0.6)
    for k in (0, 1):  # updated at the previous step: + (f − 1) × the aligned model error
        np.testing.assert_allclose(r_new[k, k], r_old[k, k] + (f - 1) * error_aligned[k, k])
    assert r_old[0, 0, 0, 1] * lines.covariances[0, 0, 1] < 0  # the wall behind is flipped
    np.testing.assert_array_equal(r_new[2, 2], r_old[2, 2])  # seen after a gap: as before
    off_pair = np.ones(r_new.shape[:2], dtype=bool)
    off_pair[[0, 1], [0, 1]] = False
    np.testing.assert_array_equal(r_new[off_pair], r_old[off_pair])
    # The gate's covariances are the marginal ones: untouched.
    np.testing.assert_array_equal(out[1].covariances, compat.covariances)
    np.testing.assert_array_equal(out[1].d2, compat.d2)


def test_off_returns_the_association_itself() -> None:
    config = _config(0.0)
    state, lines, error, idx = _scene(config)
    compat = compatibility(state, FeatureKind.LINE, lines.lines, lines.covariances, idx)
    item = (Association(pairs=[(0, 0), (1, 1)]), compat)
    assert inflate_repeated_sightings(state, item, lines, error, STEP, config) is item
    on = _config(0.5)
    assert inflate_repeated_sightings(state, item, lines, error, STEP + 5, on) is item  # no repeat


@pytest.mark.parametrize("rho", [0.2, 0.5, 0.8])
@pytest.mark.parametrize("n", [1, 2, 5, 30])
def test_the_rule_gives_the_information_of_an_ar1_sequence(rho: float, n: int) -> None:
    """N sightings of one value with AR(1) errors of correlation ρ and unit variance carry
    1ᵀ Σ⁻¹ 1 of information; the first at σ² and the rest at σ² (1 + ρ)/(1 − ρ) as many."""
    lags = np.abs(np.subtract.outer(np.arange(n), np.arange(n)))
    exact = np.ones(n) @ np.linalg.solve(rho**lags, np.ones(n))
    assert 1.0 + (n - 1) / repeat_inflation(rho) == pytest.approx(exact)


def test_the_correlation_decays_with_the_distance_moved() -> None:
    from lineslam.slam.repeats import repeat_correlation

    fixed = _config(0.5)
    assert repeat_correlation(fixed, 0.0) == repeat_correlation(fixed, 3.0) == 0.5
    decaying = fixed.model_copy(
        update={"association": fixed.association.model_copy(update={"line_repeat_length_m": 1.5})}
    )
    values = [repeat_correlation(decaying, d) for d in (0.0, 0.5, 1.5, 6.0)]
    assert values[0] == 0.5 and values[2] == pytest.approx(0.5 / np.e)
    assert all(a > b for a, b in itertools.pairwise(values)) and values[-1] < 0.01
    # A stretch of wall far behind: the sighting is nearly independent, so nearly no inflation.
    state, lines, error, idx = _scene(decaying)
    compat = compatibility(state, FeatureKind.LINE, lines.lines, lines.covariances, idx)
    item = (Association(pairs=[(1, 1)]), compat)
    near = inflate_repeated_sightings(state, item, lines, error, STEP, decaying, 0.1)
    far = inflate_repeated_sightings(state, item, lines, error, STEP, decaying, 6.0)
    assert near is not None and far is not None
    gain_near = near[1].observation_covariances[1, 1] - compat.observation_covariances[1, 1]
    gain_far = far[1].observation_covariances[1, 1] - compat.observation_covariances[1, 1]
    assert gain_near[1, 1] > 50 * gain_far[1, 1] > 0
