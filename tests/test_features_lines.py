"""The line landmark model: vectorized h and g with Jacobians, and sign alignment."""

from __future__ import annotations

import numpy as np
import pytest

from lineslam import geometry as g
from lineslam.features.lines import LINE_MODEL
from tests.jacobians import numerical_jacobian

RNG = np.random.default_rng(3)


def test_predict_matches_observe_line_and_its_jacobians() -> None:
    for _ in range(30):
        pose = np.array([RNG.uniform(-4, 4), RNG.uniform(-4, 4), RNG.uniform(-np.pi, np.pi)])
        lines = np.column_stack([RNG.uniform(0.1, 6, 5), RNG.uniform(-np.pi, np.pi, 5)])
        pred, h_r, h_f = LINE_MODEL.predict(pose, lines)
        for j in range(5):
            z, _, _ = g.observe_line(pose, lines[j])
            # Same line, possibly in the other (signed) representation.
            v, _ = g.line_residual(z, pred[j])
            np.testing.assert_allclose(v, 0.0, atol=1e-12)

            def signed(p: np.ndarray, j: int = j) -> np.ndarray:
                return LINE_MODEL.predict(p, lines[j : j + 1])[0][0]

            def signed_f(f: np.ndarray) -> np.ndarray:
                return LINE_MODEL.predict(pose, f[None])[0][0]

            np.testing.assert_allclose(h_r[j], numerical_jacobian(signed, pose, [1]), atol=1e-6)
            np.testing.assert_allclose(
                h_f[j], numerical_jacobian(signed_f, lines[j], [1]), atol=1e-6
            )


def test_prediction_is_smooth_where_the_robot_crosses_the_line() -> None:
    line = np.array([2.0, 0.0])  # x = 2
    before = LINE_MODEL.predict(np.array([1.999, 0.0, 0.0]), line[None])[0][0]
    after = LINE_MODEL.predict(np.array([2.001, 0.0, 0.0]), line[None])[0][0]
    np.testing.assert_allclose(after - before, [-0.002, 0.0], atol=1e-12)


def test_innovations_align_flipped_observations() -> None:
    predicted = np.array([[-0.05, 0.4]])  # signed: the robot is just past the line
    z = np.array([[0.04, 0.4 + np.pi - 2 * np.pi]])  # observed with ρ ≥ 0 → flipped φ
    r = np.array([[[0.01, 0.002], [0.002, 0.03]]])
    v, r_aligned = LINE_MODEL.innovations(z, r, predicted)
    np.testing.assert_allclose(v[0, 0], [-0.04 + 0.05, 0.0], atol=1e-12)
    np.testing.assert_allclose(r_aligned[0, 0], [[0.01, -0.002], [-0.002, 0.03]])
    # Not flipped: unchanged covariance.
    v, r_aligned = LINE_MODEL.innovations(np.array([[0.04, 0.41]]), r, np.array([[0.05, 0.4]]))
    np.testing.assert_allclose(v[0, 0], [-0.01, 0.01], atol=1e-12)
    np.testing.assert_allclose(r_aligned[0, 0], r[0])


def test_initialize_jacobians() -> None:
    for _ in range(30):
        pose = np.array([RNG.uniform(-4, 4), RNG.uniform(-4, 4), RNG.uniform(-np.pi, np.pi)])
        z = np.array([RNG.uniform(0.1, 6), RNG.uniform(-np.pi, np.pi)])
        f, g_r, g_z = LINE_MODEL.initialize(pose, z)
        np.testing.assert_allclose(
            g_r, numerical_jacobian(lambda p: LINE_MODEL.initialize(p, z)[0], pose, [1]), atol=1e-6
        )
        np.testing.assert_allclose(
            g_z, numerical_jacobian(lambda q: LINE_MODEL.initialize(pose, q)[0], z, [1]), atol=1e-6
        )
        assert f[0] >= 0


def test_normalize_flips_negative_rho() -> None:
    f, d = LINE_MODEL.normalize(np.array([-1.0, 0.5]))
    np.testing.assert_allclose(f, [1.0, 0.5 - np.pi])
    np.testing.assert_allclose(d, np.diag([-1.0, 1.0]))
    f, d = LINE_MODEL.normalize(np.array([1.0, 4.0]))
    np.testing.assert_allclose(f, [1.0, 4.0 - 2 * np.pi])
    np.testing.assert_allclose(d, np.eye(2))


@pytest.mark.parametrize("with_negative_rho", [False, True])
def test_canonicalize_in_place_gives_canonical_bits(with_negative_rho: bool) -> None:
    """The in-place pass of the update equals ``canonical`` bit for bit (φ in and out of
    range, tiny φ where wrapping is not the identity), and reports the same sign flips."""
    from lineslam.features.points import POINT_MODEL

    rng = np.random.default_rng(4)
    lines = np.column_stack(
        [
            rng.uniform(0.0, 9.0, 400),
            np.concatenate([rng.uniform(-4, 4, 300), 1e-9 * rng.normal(size=100)]),
        ]
    )
    if with_negative_rho:
        lines[::7, 0] *= -1.0
    want, want_negate = LINE_MODEL.canonical(lines)
    got = lines.copy()
    negate = LINE_MODEL.canonicalize(got)
    assert got.tobytes() == want.tobytes()
    assert np.array_equal(np.zeros_like(want_negate) if negate is None else negate, want_negate)
    assert (negate is not None) == with_negative_rho
    points = lines.copy()
    assert POINT_MODEL.canonicalize(points) is None
    assert points.tobytes() == POINT_MODEL.canonical(lines)[0].tobytes()
