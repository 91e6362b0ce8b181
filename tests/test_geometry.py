"""Geometry: values against hand-made cases and every Jacobian against central differences."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lineslam import geometry as g
from tests.jacobians import numerical_jacobian

RNG = np.random.default_rng(7)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi)])


def random_line(rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(0.2, 6.0), rng.uniform(-np.pi, np.pi)])


@given(st.floats(-50, 50))
def test_wrap_angle_range_and_equivalence(a: float) -> None:
    w = float(g.wrap_angle(a))
    assert -np.pi < w <= np.pi
    assert np.isclose(np.cos(w), np.cos(a)) and np.isclose(np.sin(w), np.sin(a))


def test_wrap_angle_pi_maps_to_pi() -> None:
    assert g.wrap_angle(np.pi) == pytest.approx(np.pi)
    assert g.wrap_angle(-np.pi) == pytest.approx(np.pi)


def test_compound_and_inverse_are_consistent() -> None:
    for _ in range(50):
        a, b = random_pose(RNG), random_pose(RNG)
        ab = g.compose(a, b)
        back = g.compose(g.inverse(a)[0], ab)
        np.testing.assert_allclose(back[:2], b[:2], atol=1e-12)
        assert g.wrap_angle(back[2] - b[2]) == pytest.approx(0.0, abs=1e-12)
        ident = g.compose(a, g.inverse(a)[0])
        np.testing.assert_allclose(ident, 0.0, atol=1e-12)


def test_compound_jacobians_match_central_differences() -> None:
    for _ in range(50):
        a, b = random_pose(RNG), random_pose(RNG)
        _, j1, j2 = g.compound(a, b)
        np.testing.assert_allclose(
            j1, numerical_jacobian(lambda p: g.compose(p, b), a, [2]), atol=1e-7
        )
        np.testing.assert_allclose(
            j2, numerical_jacobian(lambda p: g.compose(a, p), b, [2]), atol=1e-7
        )


def test_inverse_jacobian_matches_central_differences() -> None:
    for _ in range(50):
        a = random_pose(RNG)
        _, jac = g.inverse(a)
        np.testing.assert_allclose(
            jac, numerical_jacobian(lambda p: g.inverse(p)[0], a, [2]), atol=1e-7
        )


def test_transform_line_maps_points_on_the_line() -> None:
    for _ in range(50):
        pose, line_b = random_pose(RNG), random_line(RNG)
        line_a = g.transform_line(pose, line_b)[0]
        assert line_a[0] >= 0 and -np.pi < line_a[1] <= np.pi
        # Two points of the line in frame B, moved to frame A, lie on line_a.
        n = np.array([np.cos(line_b[1]), np.sin(line_b[1])])
        d = np.array([-n[1], n[0]])
        pts_b = np.array([line_b[0] * n + t * d for t in (-2.0, 3.0)])
        pts_a = g.transform_points(pose, pts_b)
        np.testing.assert_allclose(g.point_line_distance(pts_a, line_a), 0.0, atol=1e-9)


def test_transform_line_jacobians_match_central_differences() -> None:
    for _ in range(100):
        pose, line_b = random_pose(RNG), random_line(RNG)
        _, f1, f2 = g.transform_line(pose, line_b)
        num1 = numerical_jacobian(lambda p: g.transform_line(p, line_b)[0], pose, [1])
        num2 = numerical_jacobian(lambda z: g.transform_line(pose, z)[0], line_b, [1])
        np.testing.assert_allclose(f1, num1, atol=1e-6)
        np.testing.assert_allclose(f2, num2, atol=1e-6)


@pytest.mark.parametrize("side", [+1.0, -1.0])
def test_transform_line_jacobians_near_rho_zero(side: float) -> None:
    """The frame origin just on either side of the line: ρ ≈ 1e-3 after the transform."""
    line_b = np.array([2.0, 0.3])
    n = np.array([np.cos(0.3), np.sin(0.3)])
    for theta in (0.0, 1.0, -2.5, np.pi - 1e-3):
        # Choose the translation so that ρ_a = side · 1e-3 before normalization.
        phi_a = 0.3 + theta
        na = np.array([np.cos(phi_a), np.sin(phi_a)])
        t = (side * 1e-3 - 2.0) * na + 0.7 * np.array([-na[1], na[0]])
        pose = np.array([t[0], t[1], theta])
        line_a, f1, f2 = g.transform_line(pose, line_b)
        assert line_a[0] == pytest.approx(1e-3, abs=1e-9)
        num1 = numerical_jacobian(lambda p: g.transform_line(p, line_b)[0], pose, [1], eps=1e-7)
        num2 = numerical_jacobian(lambda z: g.transform_line(pose, z)[0], line_b, [1], eps=1e-7)
        np.testing.assert_allclose(f1, num1, atol=1e-5)
        np.testing.assert_allclose(f2, num2, atol=1e-5)
    del n


def test_transform_line_jacobians_at_angle_wrap() -> None:
    """φ_a lands next to ±π, where a naive difference would jump by 2π."""
    pose = np.array([0.4, -0.3, 0.5])
    for phi_b in (np.pi - 0.5 + 1e-9, np.pi - 0.5 - 1e-9):
        line_b = np.array([3.0, phi_b])
        _, f1, f2 = g.transform_line(pose, line_b)
        np.testing.assert_allclose(
            f1, numerical_jacobian(lambda p: g.transform_line(p, line_b)[0], pose, [1]), atol=1e-6
        )
        np.testing.assert_allclose(
            f2, numerical_jacobian(lambda z: g.transform_line(pose, z)[0], line_b, [1]), atol=1e-6
        )


def test_observe_line_is_the_inverse_transform() -> None:
    for _ in range(100):
        pose, line_w = random_pose(RNG), random_line(RNG)
        z, h_r, h_f = g.observe_line(pose, line_w)
        expected = g.transform_line(g.inverse(pose)[0], line_w)[0]
        np.testing.assert_allclose(z[0], expected[0], atol=1e-12)
        assert g.wrap_angle(z[1] - expected[1]) == pytest.approx(0.0, abs=1e-12)
        # Seen from the robot and put back into the world, the line is unchanged.
        back = g.transform_line(pose, z)[0]
        np.testing.assert_allclose(back[0], line_w[0], atol=1e-9)
        assert g.wrap_angle(back[1] - line_w[1]) == pytest.approx(0.0, abs=1e-9)
        np.testing.assert_allclose(
            h_r, numerical_jacobian(lambda p: g.observe_line(p, line_w)[0], pose, [1]), atol=1e-6
        )
        np.testing.assert_allclose(
            h_f, numerical_jacobian(lambda f: g.observe_line(pose, f)[0], line_w, [1]), atol=1e-6
        )


def test_line_residual_is_small_across_the_flip() -> None:
    # The same line in its two representations gives a zero residual.
    v, sign = g.line_residual([0.01, 0.2 + np.pi], [-0.01, 0.2])
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    assert sign == -1.0
    v, sign = g.line_residual([1.0, np.pi - 0.01], [1.0, -np.pi + 0.01])
    np.testing.assert_allclose(v, [0.0, -0.02], atol=1e-12)
    assert sign == 1.0


def test_segment_to_line() -> None:
    line = g.line_from_points([1.0, 0.0], [1.0, 5.0])
    np.testing.assert_allclose(line, [1.0, 0.0], atol=1e-12)
    line = g.line_from_points([0.0, -2.0], [3.0, -2.0])
    np.testing.assert_allclose(line, [2.0, -np.pi / 2], atol=1e-12)
    with pytest.raises(ValueError, match="distinct"):
        g.line_from_points([1.0, 1.0], [1.0, 1.0])


@settings(max_examples=50)
@given(st.floats(-10, 10), st.floats(-10, 10), st.floats(-10, 10), st.floats(-10, 10))
def test_segment_line_contains_both_endpoints(x1: float, y1: float, x2: float, y2: float) -> None:
    if np.hypot(x2 - x1, y2 - y1) < 1e-3:
        return
    line = g.line_from_points([x1, y1], [x2, y2])
    assert line[0] >= 0 and -np.pi < line[1] <= np.pi
    assert g.line_distance([[x1, y1], [x2, y2]], line) == pytest.approx(0.0, abs=1e-9)


def test_line_distance_of_a_parallel_segment() -> None:
    assert g.line_distance([[2.0, -1.0], [2.0, 1.0]], [1.5, 0.0]) == pytest.approx(0.5)
    assert g.line_distance([[1.0, 0.0], [2.0, 0.0]], [0.0, np.pi / 2]) == pytest.approx(0.0)


@given(st.floats(-1e6, 1e6))
def test_wrap_scalar_is_wrap_angle_bit_for_bit(a: float) -> None:
    assert np.float64(g.wrap_scalar(a)).tobytes() == g.wrap_angle(a).tobytes()


def test_wrap_angle_of_arrays_is_the_mod_formula_bit_for_bit() -> None:
    """The fast path (a ``where`` instead of np.mod) gives np.mod's bits, in range and out of
    it, at the edges (±π, ±2π from π, signed zeros, subnormals) and for NaN and ±inf."""
    rng = np.random.default_rng(7)
    two_pi = 2.0 * np.pi
    steps = np.arange(-40, 41)
    edges = np.concatenate(
        [
            [0.0, -0.0, np.pi, -np.pi, two_pi, -two_pi, 5e-324, -5e-324, 1e-300, -1e-300],
            np.pi + steps * np.spacing(np.pi),
            -np.pi + steps * np.spacing(np.pi),
            np.pi - two_pi + steps * np.spacing(two_pi),
            np.pi + two_pi + steps * np.spacing(two_pi),
            [np.nan, np.inf, -np.inf],
        ]
    )
    samples = [
        rng.uniform(-np.pi, np.pi, 5000),
        rng.uniform(-4 * np.pi, 4 * np.pi, 5000),
        rng.normal(size=5000) * 1e-9,
        edges,
        np.concatenate([edges[:-3], rng.uniform(-np.pi, np.pi, 5000)]),  # edges, fast path
        rng.uniform(-np.pi, np.pi, (80, 60)),
        *(rng.uniform(-2 * np.pi, 2 * np.pi, size) for size in range(70)),
        *(rng.uniform(-np.pi, np.pi, g._WRAP_FAST_SIZE + d) for d in (-1, 0, 1)),
        # the in-range check, at its size threshold, and one angle just out of range
        *(rng.uniform(-np.pi, np.pi, g._WRAP_RANGE_SIZE + d) for d in (-1, 0, 1)),
        np.concatenate([rng.uniform(-np.pi, np.pi, g._WRAP_RANGE_SIZE), [np.nextafter(np.pi, 4)]]),
        np.concatenate([rng.uniform(-np.pi, np.pi, g._WRAP_RANGE_SIZE), [-np.pi, -0.0, np.pi]]),
    ]
    with np.errstate(invalid="ignore"):
        for a in samples:
            want = np.pi - np.mod(np.pi - a, two_pi)
            assert np.asarray(g.wrap_angle(a)).tobytes() == np.asarray(want).tobytes()


def test_compound_and_inverse_in_floats_match_the_array_formulas() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        a, b = random_pose(rng), random_pose(rng)
        c, s = np.cos(a[2]), np.sin(a[2])
        value = np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]])
        value[2] = g.wrap_angle(value[2])
        np.testing.assert_array_equal(g.compose(a, b), value)
        back = np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], float(g.wrap_angle(-a[2]))])
        np.testing.assert_array_equal(g.inverse(a)[0], back)


def test_stacked_segments_puts_nan_where_a_segment_is_missing() -> None:
    segments = [np.arange(4.0).reshape(2, 2), None, [[1.0, 2.0], [3.0, 4.0]]]
    out = g.stacked_segments(segments)
    assert out.shape == (3, 2, 2) and out.dtype == np.float64
    np.testing.assert_array_equal(out[0], segments[0])
    assert np.isnan(out[1]).all()
    np.testing.assert_array_equal(out[2], [[1.0, 2.0], [3.0, 4.0]])
    assert g.stacked_segments([]).shape == (0, 2, 2)
