"""The geometry drawn by the frames and the Rerun recording (viz/shapes.py)."""

from __future__ import annotations

import numpy as np

from lineslam.features.base import FeatureKind
from lineslam.geometry import point_line_distance
from lineslam.viz.shapes import (
    CHI2_2_95_SQRT,
    association_links,
    band_segments,
    decimate,
    ellipse_polyline,
    ellipse_polylines,
    feature_segments,
    line_segments,
    position_sigma,
    tentative_segments,
    world_segments,
)


def _cov(rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(size=(2, 2))
    return a @ a.T + 0.01 * np.eye(2)


def test_ellipse_points_lie_on_the_95_percent_contour() -> None:
    rng = np.random.default_rng(1)
    for _ in range(5):
        mean, cov = rng.normal(size=2), _cov(rng)
        pts = ellipse_polyline(mean, cov)
        d = pts - mean
        m2 = np.einsum("ij,jk,ik->i", d, np.linalg.inv(cov), d)
        np.testing.assert_allclose(m2, CHI2_2_95_SQRT**2, rtol=1e-9)
        np.testing.assert_allclose(pts[0], pts[-1])  # closed


def test_batched_ellipses_match_the_single_ones() -> None:
    rng = np.random.default_rng(2)
    means = rng.normal(size=(4, 2))
    covs = np.stack([_cov(rng) for _ in range(4)])
    batch = ellipse_polylines(means, covs, n=24)
    for k in range(4):
        np.testing.assert_allclose(batch[k], ellipse_polyline(means[k], covs[k], n=24))
    assert ellipse_polylines(np.zeros((0, 2)), np.zeros((0, 2, 2))).shape == (0, 25, 2)


def test_segments_without_extent_sit_on_their_line() -> None:
    lines = np.array([[2.0, 0.3], [1.0, -2.0]])
    extents = np.full((2, 2, 2), np.nan)
    extents[0] = [[0.0, 0.0], [1.0, 1.0]]
    segs = line_segments(lines, extents, half=1.5)
    np.testing.assert_allclose(segs[0], extents[0])  # an observed extent is kept as is
    np.testing.assert_allclose(point_line_distance(segs[1], lines[1]), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(segs[1, 1] - segs[1, 0]), 3.0)


def test_band_is_two_sigma_of_rho_either_side() -> None:
    line = np.array([[3.0, 0.7]])
    seg = line_segments(line, np.full((1, 2, 2), np.nan))
    cov = np.array([[[0.04, 0.0], [0.0, 1e-4]]])  # σρ = 0.2
    band = band_segments(seg, line, cov)
    assert band.shape == (2, 2, 2)
    for piece, sign in zip(band, (1.0, -1.0), strict=True):
        offset = piece @ np.array([np.cos(0.7), np.sin(0.7)]) - 3.0
        np.testing.assert_allclose(offset, sign * 0.4, atol=1e-12)


def test_tentative_piece_is_centred_at_the_robots_foot_point() -> None:
    pose = np.array([1.0, 2.0, 0.4])
    line = np.array([[4.0, 0.0]])  # x = 4
    seg = tentative_segments(line, pose, half=0.5)[0]
    np.testing.assert_allclose(seg.mean(axis=0), [4.0, 2.0])
    np.testing.assert_allclose(np.linalg.norm(seg[1] - seg[0]), 1.0)


def test_association_links_join_observation_and_its_feature() -> None:
    pose = np.array([0.0, 0.0, np.pi / 2])
    obs_robot = np.array([[[1.0, -1.0], [1.0, 1.0]], [[2.0, 0.0], [3.0, 0.0]]])
    obs_world = world_segments(pose, obs_robot)
    np.testing.assert_allclose(obs_world[0], [[1.0, 1.0], [-1.0, 1.0]], atol=1e-12)
    ids = np.array([7, 9])
    drawn = np.array([[[-4.0, 1.0], [2.0, 1.0]], [[0.0, 5.0], [1.0, 5.0]]])
    links, matched = association_links(obs_world, np.array([[0, 7], [1, 42]]), ids, drawn)
    assert matched.tolist() == [0]  # feature 42 is not in the map: no link
    np.testing.assert_allclose(links[0], [[0.0, 1.0], [-1.0, 1.0]], atol=1e-12)


def test_feature_segments_and_helpers() -> None:
    kinds = np.array([FeatureKind.LINE, FeatureKind.POINT])
    values = np.array([[1.0, 0.0], [3.0, 4.0]])
    extents = np.full((2, 2, 2), np.nan)
    segs = feature_segments(kinds, values, extents)
    np.testing.assert_allclose(segs[1], [[3.0, 4.0], [3.0, 4.0]])
    path = np.arange(30.0).reshape(10, 3)
    short = decimate(path, 4)
    assert len(short) <= 4 and np.array_equal(short[-1], path[-1])
    assert position_sigma(np.diag([4.0, 1.0, 9.0])) == 2.0
