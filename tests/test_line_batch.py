"""extract_lines_batch gives what extract_lines gives, scan for scan and segment for segment.

Random scenes cover what the batched code treats apart: scans of several geometries in one batch
(full 360° scans whose ends join, with a ring cluster; partial scans), scans with too few valid
readings, scans whose segment budget could bind (they take the scan-at-a-time split), beam
labels, a zero bearing sigma, a range cap, and many corners (deep splits, several merge rounds).
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from lineslam.frontend.bench import synthetic_room_scans
from lineslam.frontend.line_batch import extract_lines_batch
from lineslam.frontend.line_extraction import LineExtractionParams, extract_lines
from lineslam.records import LineObservations, ScanRecord
from tests.conftest import dataset
from tests.test_line_extraction import HALF_DEG, ROOM, cast_scan, read_flaser

# The batched code repeats every floating-point operation of the scan-at-a-time code; where it
# calls numpy's cos/sin for math's, libraries may round differently in the last bit.
TOLERANCE = 1e-12


def assert_same(expected: LineObservations, got: LineObservations) -> None:
    assert got.stamp == expected.stamp
    assert got.lines.shape == expected.lines.shape  # the same segments, none gained or lost
    for a, b in (
        (expected.lines, got.lines),
        (expected.covariances, got.covariances),
        (expected.endpoints, got.endpoints),
    ):
        np.testing.assert_allclose(b, a, rtol=TOLERANCE, atol=TOLERANCE)
    if expected.truth_ids is None:
        assert got.truth_ids is None
    else:
        assert got.truth_ids is not None
        np.testing.assert_array_equal(got.truth_ids, expected.truth_ids)


def assert_batch_matches(scans: list[ScanRecord], p: LineExtractionParams) -> int:
    got = extract_lines_batch(scans, p)
    assert len(got) == len(scans)
    for scan, obs in zip(scans, got, strict=True):
        assert_same(extract_lines(scan, p), obs)
    return sum(len(obs) for obs in got)


def zigzag(rng: np.random.Generator, corners: int) -> list[tuple[tuple[float, float], ...]]:
    """A polyline of ``corners`` random turns in front of the robot: deep splits."""
    pts = [(rng.uniform(1.0, 2.0), rng.uniform(-3.0, -2.0))]
    for _ in range(corners):
        x, y = pts[-1]
        pts.append((x + rng.uniform(-0.6, 0.6), y + rng.uniform(0.2, 0.8)))
    return list(itertools.pairwise(pts))


def random_scan(rng: np.random.Generator, kind: str) -> ScanRecord:
    walls: list = [*ROOM] if rng.random() < 0.5 else []
    walls += zigzag(rng, int(rng.integers(2, 12)))
    walls += [
        tuple(map(tuple, w)) for w in rng.uniform(-6.0, 6.0, size=(int(rng.integers(0, 4)), 2, 2))
    ]
    laser = (rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-math.pi, math.pi))
    if kind == "full":
        beams, inc, a0 = 720, 2 * math.pi / 720, -math.pi
    elif kind == "full_repeat":  # the last beam repeats the first direction
        beams, inc, a0 = 361, 2 * math.pi / 360, -math.pi
    else:
        beams, inc, a0 = 361, HALF_DEG, -math.pi / 2
    scan = cast_scan(
        walls, laser_pose=laser, beams=beams, increment=inc, angle_min=a0,
        range_sigma=float(rng.choice([0.0, 0.005, 0.02, 0.05])), rng=rng,
    )  # fmt: skip
    ranges = scan.ranges.copy()
    holes = rng.random(beams) < rng.uniform(0.0, 0.4)
    ranges[holes] = rng.choice([math.nan, math.inf, 0.0, 40.0])
    labels = scan.beam_labels if rng.random() < 0.5 else None
    return ScanRecord(
        float(rng.integers(0, 1000)), scan.angle_min, scan.angle_increment, ranges, 0.05, 30.0,
        scan.laser_pose, labels,
    )  # fmt: skip


def closed_room_scan(rng: np.random.Generator) -> ScanRecord:
    """A full turn inside a closed room: one cluster around the robot (a ring)."""
    box = [((-2.0, -1.5), (3.0, -1.5)), ((3.0, -1.5), (3.0, 2.0)),
           ((3.0, 2.0), (-2.0, 2.0)), ((-2.0, 2.0), (-2.0, -1.5))]  # fmt: skip
    return cast_scan(
        box, beams=720, increment=2 * math.pi / 720, angle_min=rng.uniform(-math.pi, 0.0),
        range_sigma=0.01, rng=rng,
    )  # fmt: skip


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("kinds", [("partial",), ("partial", "full", "full_repeat")])
def test_batches_of_random_scans_give_the_scan_at_a_time_lines(
    seed: int, kinds: tuple[str, ...]
) -> None:
    rng = np.random.default_rng(seed)
    scans = [random_scan(rng, str(rng.choice(kinds))) for _ in range(int(rng.integers(1, 9)))]
    if "full" in kinds:
        scans.insert(int(rng.integers(0, len(scans) + 1)), closed_room_scan(rng))
    lines = assert_batch_matches(scans, LineExtractionParams())
    assert lines > 0  # the scenes have walls: the comparison is not between empty results


@pytest.mark.parametrize(
    "overrides",
    [
        {"bearing_sigma_deg": 0.0},  # no bearing term in the weights
        {"max_valid_range_m": 5.0, "min_points": 3},
        {"split_distance_m": 0.02, "merge_confidence": 0.5},  # many cuts, few merges
        {"split_distance_m": 0.3, "merge_confidence": 0.9999},  # few cuts, many merges
        {"min_length_m": 0.0, "cluster_jump_m": 0.05, "max_gap_beams": 0},
        {"max_segments": 8},  # the budget can bind: those scans take the scan-at-a-time split
        {"max_segments": 60},  # some scans of a batch bind, others not
        {"end_trim_sigmas": 3.0},  # end beams trimmed, noise pooled per scan
        {"end_trim_sigmas": 1.0, "end_trim_beams": 4, "min_points": 4},  # many trims, lost lines
    ],
)
def test_parameters_change_nothing_between_batch_and_single_scans(overrides: dict) -> None:
    rng = np.random.default_rng(7)
    scans = [random_scan(rng, str(rng.choice(["partial", "full"]))) for _ in range(10)]
    scans.append(closed_room_scan(rng))
    assert assert_batch_matches(scans, LineExtractionParams(**overrides)) > 0


def test_scans_without_enough_readings_keep_their_place() -> None:
    rng = np.random.default_rng(3)
    good = random_scan(rng, "partial")
    blank = ScanRecord(5.0, good.angle_min, good.angle_increment, np.full(361, np.inf), 0.05, 30.0)
    few = good.ranges.copy()
    few[5:] = np.nan
    sparse = ScanRecord(6.0, good.angle_min, good.angle_increment, few, 0.05, 30.0)
    assert extract_lines_batch([], LineExtractionParams()) == []
    assert_batch_matches([blank], LineExtractionParams())
    assert assert_batch_matches([blank, good, sparse, good, blank], LineExtractionParams()) > 0


def test_a_scan_in_any_batch_gives_the_same_lines() -> None:
    scans = synthetic_room_scans(361, count=12, seed=4)
    p = LineExtractionParams()
    whole = extract_lines_batch(scans, p)
    for size in (1, 5):
        parts = [o for i in range(0, 12, size) for o in extract_lines_batch(scans[i : i + size], p)]
        for a, b in zip(whole, parts, strict=True):
            np.testing.assert_array_equal(a.lines, b.lines)
            np.testing.assert_array_equal(a.covariances, b.covariances)


@pytest.mark.parametrize("beams", [180, 682, 1080])
def test_benchmark_scans_give_the_scan_at_a_time_lines(beams: int) -> None:
    assert assert_batch_matches(synthetic_room_scans(beams, count=20), LineExtractionParams()) > 0


@pytest.mark.data
def test_intel_scans_give_the_scan_at_a_time_lines(data_dir: Path) -> None:
    scans = read_flaser(dataset(data_dir, "intel-lab/intel-raw.clf"), 910)
    p = LineExtractionParams(max_valid_range_m=81.0)
    for i in range(0, len(scans), 64):
        assert assert_batch_matches(scans[i : i + 64], p) > 0
