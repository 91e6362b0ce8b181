"""The wall model error (slam/step.py with_model_error): an offset across the wall and a turn
about the middle of the observed segment, whatever the segment's distance along its line."""

from __future__ import annotations

import numpy as np

from lineslam.config import load_config
from lineslam.frontend.line_extraction import LineExtractionParams, extract_lines
from lineslam.records import LineObservations, ScanRecord
from lineslam.slam.step import with_model_error


def _wall(t_middle: float) -> LineObservations:
    """The line x = 2 (ρ = 2, φ = 0), seen as a 2 m segment centred ``t_middle`` along it."""
    ends = np.array([[[2.0, t_middle - 1.0], [2.0, t_middle + 1.0]]])
    return LineObservations(0.0, np.array([[2.0, 0.0]]), np.zeros((1, 2, 2)), ends)


def _config(about: str):
    return load_config(
        None,
        {
            "association": {
                "line_sigma_rho_m": 0.02,
                "line_sigma_phi_deg": 0.5,
                "line_model_error_about": about,
            }
        },
    )


def _offset_variance_at(lines: LineObservations, t: float) -> float:
    """Variance of the wall's offset at the point t along it: δ = t δφ − δρ."""
    c = lines.covariances[0]
    return float(c[0, 0] - 2.0 * t * c[0, 1] + t * t * c[1, 1])


def test_a_far_segment_keeps_the_walls_offset_where_it_was_seen() -> None:
    sigma_phi = np.deg2rad(0.5)
    far = with_model_error(_wall(30.0), _config("segment"))
    assert far is not None
    # At the segment the offset is uncertain by the wall's 2 cm only, and the turn by 0.5°.
    np.testing.assert_allclose(_offset_variance_at(far, 30.0), 0.02**2, rtol=1e-9)
    np.testing.assert_allclose(far.covariances[0, 1, 1], sigma_phi**2, rtol=1e-12)
    # A turn about the foot point puts 30 m · 0.5° = 26 cm on the offset where the wall is.
    foot = with_model_error(_wall(30.0), _config("foot"))
    assert foot is not None
    assert np.sqrt(_offset_variance_at(foot, 30.0)) > 0.25


def test_a_segment_around_its_foot_point_gets_the_same_error_either_way() -> None:
    near_segment = with_model_error(_wall(0.0), _config("segment"))
    near_foot = with_model_error(_wall(0.0), _config("foot"))
    assert near_segment is not None and near_foot is not None
    np.testing.assert_allclose(near_segment.covariances, near_foot.covariances, atol=1e-15)
    np.testing.assert_allclose(
        near_segment.covariances[0], np.diag([0.02**2, np.deg2rad(0.5) ** 2]), atol=1e-15
    )


def _scan_of_wall(half_width_m: float) -> ScanRecord:
    """A 1° scan of the wall x = 3 between y = ±``half_width_m`` (nothing else in view)."""
    bearings = np.deg2rad(np.arange(-89.0, 90.0, 1.0))
    ranges = 3.0 / np.cos(bearings)
    ranges[np.abs(3.0 * np.tan(bearings)) > half_width_m] = np.inf
    return ScanRecord(0.0, float(bearings[0]), float(np.deg2rad(1.0)), ranges, 0.05, 30.0)


def _uneven_config(unevenness_m: float):
    return load_config(
        None,
        {
            "association": {
                "line_sigma_rho_m": 0.02,
                "line_sigma_phi_deg": 0.3,
                "line_unevenness_m": unevenness_m,
            }
        },
    )


def test_the_walls_unevenness_tilts_a_short_segment_more_than_a_long_one() -> None:
    params = LineExtractionParams(range_sigma_m=0.04)
    added = []
    for half_width in (0.4, 1.0, 2.5):
        lines = extract_lines(_scan_of_wall(half_width), params)
        assert len(lines) == 1
        length = float(np.linalg.norm(lines.endpoints[0, 1] - lines.endpoints[0, 0]))
        uneven = with_model_error(lines, _uneven_config(0.02))
        flat = with_model_error(lines, _uneven_config(0.0))
        assert uneven is not None and flat is not None
        extra = uneven.covariances[0, 1, 1] - flat.covariances[0, 1, 1]
        # (δ / L)² on top of the fit's own φ variance and the 0.3° floor.
        np.testing.assert_allclose(extra, (0.02 / length) ** 2, rtol=1e-9)
        # Still a turn about the segment's middle: the offset there keeps the wall's 2 cm.
        phi = lines.lines[0, 1]
        middle = float(lines.endpoints[0].mean(axis=0) @ [-np.sin(phi), np.cos(phi)])
        offset_extra = _offset_variance_at(uneven, middle) - _offset_variance_at(flat, middle)
        np.testing.assert_allclose(offset_extra, 0.0, atol=1e-12)
        added.append(extra)
    assert added[0] > added[1] > added[2]
    # A 0.8 m piece of the wall gets over a degree, a 5 m one under a quarter of one.
    assert np.rad2deg(np.sqrt(added[0])) > 1.0 > 0.25 > np.rad2deg(np.sqrt(added[2]))


def test_no_unevenness_leaves_the_model_error_as_it_was() -> None:
    lines = _wall(5.0)
    plain = load_config(
        None, {"association": {"line_sigma_rho_m": 0.02, "line_sigma_phi_deg": 0.3}}
    )
    a = with_model_error(lines, plain)
    b = with_model_error(lines, _uneven_config(0.0))
    assert a is not None and b is not None
    np.testing.assert_array_equal(a.covariances, b.covariances)
    c = with_model_error(lines, _uneven_config(0.02))
    assert c is not None
    assert c.covariances[0, 1, 1] > a.covariances[0, 1, 1]
