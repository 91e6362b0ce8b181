"""The end-beam trim of line extraction (``extraction.end_trim_sigmas``, issue 11).

At a corner the split keeps a beam of the neighbouring wall at a segment's end when it lies within
``split_distance_m`` of the segment's line. On a short stub wall that one beam turns the fitted
line by degrees while its covariance says a fraction of one. The scene here is the simulator's
(a 0.6 m stub standing on a long wall, 1° beams, the robot 1.5 m from the wall), swept along the
wall so that the junction beam falls at every offset from the corner.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from lineslam.frontend.line_batch import extract_lines_batch
from lineslam.frontend.line_extraction import LineExtractionParams, extract_lines
from lineslam.records import ScanRecord
from tests.test_line_extraction import cast_scan, mahalanobis2, truth_lines

OUTER = ((-8.0, 1.5), (12.0, 1.5))
STUB = ((2.0, 1.5), (2.0, 0.9))
CHI2_2_999 = float(stats.chi2.ppf(0.999, 2))


def stub_scan(x0: float, noise: float, seed: int) -> tuple[ScanRecord, np.ndarray]:
    """A full-turn 1° scan with the robot at (x0, 0) facing +x; the walls' true lines."""
    walls = [((a[0] - x0, a[1]), (b[0] - x0, b[1])) for a, b in (OUTER, STUB)]
    scan = cast_scan(
        walls, range_sigma=noise, rng=np.random.default_rng(seed),
        beams=360, increment=math.pi / 180, angle_min=-math.pi,
    )  # fmt: skip
    return scan, truth_lines(walls)


def stub_errors(noise: float, trim: float | None) -> tuple[np.ndarray, int]:
    """The stub lines' Mahalanobis errors against the truth over the sweep (the extraction's σ
    is the scans' true noise, so an honest covariance gives χ²(2)), and the long wall's count.
    """
    p = LineExtractionParams(range_sigma_m=noise, bearing_sigma_deg=0.0, end_trim_sigmas=trim)
    errors, walls = [], 0
    for i, x0 in enumerate(np.linspace(-2.5, 1.5, 81)):
        scan, truth = stub_scan(float(x0), noise, i)
        obs = extract_lines(scan, p)
        assert obs.truth_ids is not None
        walls += int(np.count_nonzero(obs.truth_ids == 0))
        for k in np.flatnonzero(obs.truth_ids == 1).tolist():
            errors.append(mahalanobis2(obs.lines[k], obs.covariances[k], truth[1]))
    return np.array(errors), walls


@pytest.mark.parametrize("noise", [0.002, 0.01])
def test_the_trim_takes_the_other_walls_beam_off_a_stub(noise: float) -> None:
    plain, plain_walls = stub_errors(noise, None)
    trimmed, trimmed_walls = stub_errors(noise, 3.0)
    # Without the trim the junction beam puts some stub lines many σ off the truth.
    assert plain.max() > CHI2_2_999
    # With it every stub line is within its covariance, and none is lost.
    assert trimmed.max() < CHI2_2_999
    assert trimmed.shape == plain.shape
    assert trimmed_walls == plain_walls


def test_the_trimmed_stub_covariance_is_honest() -> None:
    """Over the sweep with 1 cm noise the trimmed stub's errors are χ²(2) in their own
    covariance (mean 2), the untrimmed ones are not."""
    plain, _ = stub_errors(0.01, None)
    trimmed, _ = stub_errors(0.01, 3.0)
    assert 1.0 < trimmed.mean() < 3.0
    assert plain.mean() > 2.0 * trimmed.mean()


def test_the_trim_leaves_a_straight_wall_alone() -> None:
    """A clean wall's end beams are outliers at 3σ about 0.3% of the time each: the lines of
    almost every scan are unchanged (but for the refit's rounding), and a changed one moves by
    much less than its σ."""
    wall = [((2.0, -3.0), (2.0, 3.0))]
    changed = 0
    for seed in range(200):
        scan = cast_scan(wall, range_sigma=0.01, rng=np.random.default_rng(seed))
        plain = extract_lines(scan, LineExtractionParams())
        trimmed = extract_lines(scan, LineExtractionParams(end_trim_sigmas=3.0))
        assert trimmed.lines.shape == plain.lines.shape == (1, 2)
        e = trimmed.lines[0] - plain.lines[0]
        moved = float(e @ np.linalg.solve(plain.covariances[0], e))
        # The refit weighs the beams at the fitted normal: an untrimmed line moves by rounding.
        if moved > 1e-8:
            changed += 1
            assert moved < 1.0
    assert changed <= 10


def test_the_trim_needs_the_scans_own_noise_not_the_configured_sigma() -> None:
    """The configured σ of real logs (4 cm) covers more than the beams' noise; the trim's
    threshold comes from the scan's own scatter, so it still takes the junction beam off."""

    def worst_stub_phi_error_deg(params: LineExtractionParams) -> float:
        worst = 0.0
        for i, x0 in enumerate(np.linspace(-2.5, 1.5, 81)):
            scan, truth = stub_scan(float(x0), 0.01, i)
            obs = extract_lines(scan, params)
            assert obs.truth_ids is not None
            for k in np.flatnonzero(obs.truth_ids == 1).tolist():
                worst = max(worst, abs(math.degrees(obs.lines[k, 1] - truth[1, 1])))
        return worst

    worst = worst_stub_phi_error_deg(LineExtractionParams(range_sigma_m=0.04, end_trim_sigmas=3.0))
    worst_plain = worst_stub_phi_error_deg(LineExtractionParams(range_sigma_m=0.04))
    assert worst < 0.6 * worst_plain


def test_the_batch_trims_as_one_scan_at_a_time() -> None:
    scans = [stub_scan(float(x0), 0.01, i)[0] for i, x0 in enumerate(np.linspace(-2.5, 1.5, 30))]
    p = LineExtractionParams(end_trim_sigmas=3.0)
    for scan, got in zip(scans, extract_lines_batch(scans, p), strict=True):
        want = extract_lines(scan, p)
        np.testing.assert_allclose(got.lines, want.lines, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got.covariances, want.covariances, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got.endpoints, want.endpoints, rtol=1e-12, atol=1e-12)


def test_a_stub_too_short_to_trim_keeps_its_end_beam_with_its_pull_in_the_covariance() -> None:
    """With min_points at the stub's beam count no beam can go: the line stays, and its
    covariance grows by the junction beam's pull, so that it covers the error again."""
    plain, kept = [], []
    for i, x0 in enumerate(np.linspace(-2.5, 1.5, 81)):
        scan, truth = stub_scan(float(x0), 0.01, i)
        for trim, out in ((None, plain), (3.0, kept)):
            p = LineExtractionParams(
                range_sigma_m=0.01, bearing_sigma_deg=0.0, min_points=16, end_trim_sigmas=trim
            )
            obs = extract_lines(scan, p)
            assert obs.truth_ids is not None
            for k in np.flatnonzero(obs.truth_ids == 1).tolist():
                out.append(mahalanobis2(obs.lines[k], obs.covariances[k], truth[1]))
    assert max(plain) > CHI2_2_999
    assert kept and max(kept) < CHI2_2_999


def test_a_bump_that_is_no_line_is_not_reported_when_it_cannot_be_trimmed() -> None:
    """A 4 cm V within the split distance is one segment; when min_points leaves no beam to
    trim, its scatter says it is no line even under the configured beam σ (5 mm here)."""
    walls = [((2.0, -0.3), (2.04, 0.0)), ((2.04, 0.0), (2.0, 0.3)), ((-3.0, -4.0), (-3.0, 4.0))]
    scan = cast_scan(
        walls, range_sigma=0.002, rng=np.random.default_rng(1),
        beams=360, increment=math.pi / 180, angle_min=-math.pi,
    )  # fmt: skip
    assert scan.beam_labels is not None
    n_bump = int(np.count_nonzero(scan.beam_labels <= 1) - np.count_nonzero(scan.beam_labels < 0))
    p = LineExtractionParams(min_points=n_bump, range_sigma_m=0.005)
    plain = extract_lines(scan, p)
    trimmed = extract_lines(scan, p.model_copy(update={"end_trim_sigmas": 3.0}))
    assert plain.truth_ids is not None and trimmed.truth_ids is not None
    assert sorted(plain.truth_ids.tolist()) == [0, 2]
    assert trimmed.truth_ids.tolist() == [2]
