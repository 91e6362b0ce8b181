"""Victoria Park reader: counts, per-pose structure, the polar conversion and its Jacobian."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from lineslam.errors import SourceError
from lineslam.records import MotionRecord, PointObservations, Record
from lineslam.sources import SourceOptions
from lineslam.sources.victoria import VictoriaSource, polar_from_cartesian
from tests.conftest import dataset

FILE = "victoria-park/victoria_park.txt"


def read(path: Path, **kwargs: object) -> list[Record]:
    with VictoriaSource(path, **kwargs) as source:  # type: ignore[arg-type]
        return list(source)


@pytest.fixture(scope="module")
def victoria(data_dir: Path) -> list[Record]:
    return read(dataset(data_dir, FILE))


def test_counts(victoria: list[Record]) -> None:
    counts = Counter(type(r) for r in victoria)
    assert counts[MotionRecord] == 6968
    observations = [r for r in victoria if isinstance(r, PointObservations)]
    assert sum(len(r) for r in observations) == 3640
    ids = np.concatenate([r.ids for r in observations if r.ids is not None])
    assert len(set(ids.tolist())) == 151
    assert np.all(np.diff([r.stamp for r in victoria]) >= 0.0)


def test_observations_follow_the_motion_to_their_pose(victoria: list[Record]) -> None:
    last_motion: MotionRecord | None = None
    previous: Record | None = None
    for record in victoria:
        if isinstance(record, PointObservations):
            assert last_motion is not None and record.stamp == last_motion.stamp
            assert isinstance(previous, MotionRecord)  # at most one observation record per pose
        else:
            assert isinstance(record, MotionRecord)
            last_motion = record
        previous = record


def test_first_sighting_and_noise(victoria: list[Record]) -> None:
    # "ODOMETRY 3 4 ..." then "LANDMARK 4 5 11.5387 -3.2007 0.4 0 0.4"
    first = next(r for r in victoria if isinstance(r, PointObservations))
    assert first.stamp == 4.0 and first.ids is not None and first.ids.tolist() == [5]
    rng, bearing = first.measurements[0]
    np.testing.assert_allclose(
        [rng * math.cos(bearing), rng * math.sin(bearing)], [11.5387, -3.2007], atol=1e-12
    )
    cov = first.covariances[0]
    np.testing.assert_allclose(cov, cov.T, atol=0.0)
    assert cov[0, 0] == pytest.approx(0.4)  # isotropic xy noise: range variance unchanged
    assert cov[1, 1] == pytest.approx(0.4 / rng**2)
    motion = next(r for r in victoria if isinstance(r, MotionRecord))
    assert motion.covariance is not None
    np.testing.assert_allclose(motion.covariance, np.diag([1e-4, 4e-6, 4e-6]))


def test_odometry_sigma_scale_scales_the_increment_covariance(data_dir: Path) -> None:
    options = SourceOptions(max_scans=1, victoria_odometry_sigma_scale=3.0)
    records = read(dataset(data_dir, FILE), options=options)
    motion = next(r for r in records if isinstance(r, MotionRecord))
    assert motion.covariance is not None
    np.testing.assert_allclose(motion.covariance, 9.0 * np.diag([1e-4, 4e-6, 4e-6]))
    sighting = next(r for r in records if isinstance(r, PointObservations))
    plain = next(r for r in read(dataset(data_dir, FILE)) if isinstance(r, PointObservations))
    np.testing.assert_allclose(sighting.covariances, plain.covariances)


def test_information_mode_inverts(data_dir: Path) -> None:
    records = read(
        dataset(data_dir, FILE), options=SourceOptions(max_scans=1), noise_terms="information"
    )
    motion = next(r for r in records if isinstance(r, MotionRecord))
    assert motion.covariance is not None
    np.testing.assert_allclose(motion.covariance, np.diag([1e4, 2.5e5, 2.5e5]))


@pytest.mark.parametrize(("x", "y"), [(11.5, -3.2), (-0.3, 0.01), (0.0, 2.0), (-5.0, -1e-9)])
def test_polar_jacobian_matches_central_differences(x: float, y: float) -> None:
    cov_xy = np.array([[0.4, 0.05], [0.05, 0.2]])
    z, cov = polar_from_cartesian(x, y, cov_xy)
    assert z[0] == pytest.approx(math.hypot(x, y)) and z[1] == pytest.approx(math.atan2(y, x))
    eps = 1e-6
    jac = np.empty((2, 2))
    for j, d in enumerate(np.eye(2) * eps):
        hi = polar_from_cartesian(x + d[0], y + d[1], cov_xy)[0]
        lo = polar_from_cartesian(x - d[0], y - d[1], cov_xy)[0]
        diff = hi - lo
        diff[1] = (diff[1] + math.pi) % (2 * math.pi) - math.pi
        jac[:, j] = diff / (2 * eps)
    np.testing.assert_allclose(cov, jac @ cov_xy @ jac.T, rtol=1e-6, atol=1e-9)


# -- bad input ----------------------------------------------------------------------------


def fails(path: Path, *words: str) -> None:
    with pytest.raises(SourceError) as err:
        read(path)
    message = str(err.value)
    assert "\n" not in message
    for word in words:
        assert word in message, message


def test_truncated_copy(data_dir: Path, tmp_path: Path) -> None:
    data = dataset(data_dir, FILE).read_bytes()
    cut = tmp_path / "victoria_park.txt"
    cut.write_bytes(data[: len(data) // 3])
    lineno = cut.read_bytes().count(b"\n") + 1
    fails(cut, f"victoria_park.txt:{lineno}:", "fields, expected")


@pytest.mark.parametrize(
    ("lines", "words"),
    [
        (["VERTEX2 0 0 0 0"], ["victoria.txt:1:", "unknown line type"]),
        (
            ["ODOMETRY 0 1 0.1 0 0 0.0001 0 0 4e-06 0 4e-06", "ODOMETRY 2 3 0.1 0 0 1 0 0 1 0 1"],
            ["victoria.txt:2:", "does not continue from pose 1"],
        ),
        (
            ["ODOMETRY 0 1 0.1 0 0 0.0001 0 0 4e-06 0 4e-06", "LANDMARK 0 5 1 2 0.4 0 0.4"],
            ["victoria.txt:2:", "LANDMARK of pose 0 after pose 1"],
        ),
        (["ODOMETRY 0 1 0.1 0 zero 0.0001 0 0 4e-06 0 4e-06"], ["'zero' is not a number"]),
        (["ODOMETRY 0 1 0.1 0 0 -1 0 0 1 0 1"], ["not positive definite"]),
        (["ODOMETRY a 1 0.1 0 0 1 0 0 1 0 1"], ["are not integers"]),
        (["LANDMARK 0 5 0 0 0.4 0 0.4"], ["no range/bearing"]),
        (["# nothing"], ["no ODOMETRY or LANDMARK lines"]),
    ],
)
def test_bad_lines(tmp_path: Path, lines: list[str], words: list[str]) -> None:
    path = tmp_path / "victoria.txt"
    path.write_text("\n".join(lines) + "\n")
    fails(path, "victoria.txt", *words)


def test_random_bytes(tmp_path: Path) -> None:
    path = tmp_path / "victoria.txt"
    path.write_bytes(np.random.default_rng(2).integers(0, 256, 2000, dtype=np.uint8).tobytes())
    fails(path, "victoria.txt:")
