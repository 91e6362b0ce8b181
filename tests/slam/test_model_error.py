"""The wall model error (slam/step.py with_model_error): an offset across the wall and a turn
about the middle of the observed segment, whatever the segment's distance along its line."""

from __future__ import annotations

import numpy as np

from lineslam.config import load_config
from lineslam.records import LineObservations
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
