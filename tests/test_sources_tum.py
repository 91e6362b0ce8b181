"""TUM trajectories and relations: exact round trips, the shared Intel files, bad files."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lineslam.errors import OutputError, SourceError
from lineslam.geometry import wrap_angle
from lineslam.records import ScanRecord
from lineslam.sources.carmen import CarmenSource
from lineslam.sources.tum import read_relations, read_tum, write_tum
from tests.conftest import dataset


def assert_round_trip(path: Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    write_tum(path, stamps, poses)
    t, p = read_tum(path)
    np.testing.assert_array_equal(t, stamps)  # bit for bit
    np.testing.assert_array_equal(p[:, :2], poses[:, :2])
    dyaw = wrap_angle(p[:, 2] - poses[:, 2])
    assert np.all(np.abs(dyaw) < 1e-12)
    assert np.all((p[:, 2] > -math.pi) & (p[:, 2] <= math.pi))


def test_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    n = 500
    stamps = np.concatenate(
        [[976052890.244111, 1e-9, 0.0, 1.7e9 + 1 / 3], 1.7e9 + np.cumsum(rng.uniform(0, 0.1, n))]
    )
    poses = np.column_stack(
        [
            rng.normal(0, 1e3, stamps.size),
            rng.normal(0, 1e-3, stamps.size),
            np.concatenate([[math.pi, -math.pi + 1e-12, 7.0, 0.0], rng.uniform(-10, 10, n)]),
        ]
    )
    assert_round_trip(tmp_path / "traj.tum", stamps, poses)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(0, 4e9, allow_nan=False),
            st.floats(-1e6, 1e6, allow_nan=False),
            st.floats(-1e6, 1e6, allow_nan=False),
            st.floats(-20, 20, allow_nan=False),
        ),
        min_size=1,
        max_size=20,
    )
)
def test_round_trip_property(tmp_path_factory: pytest.TempPathFactory, rows: list) -> None:
    table = np.array(rows, dtype=np.float64)
    path = tmp_path_factory.mktemp("tum") / "t.tum"
    assert_round_trip(path, table[:, 0], table[:, 1:])


def test_write_is_atomic_and_replaces(tmp_path: Path) -> None:
    path = tmp_path / "a.tum"
    path.write_text("old content\n")
    write_tum(path, [1.0, 2.0], [[0, 0, 0], [1, 1, 1]])
    assert read_tum(path)[0].tolist() == [1.0, 2.0]
    assert sorted(os.listdir(tmp_path)) == ["a.tum"]  # no temporary file left behind
    with pytest.raises(OutputError) as err:
        write_tum(tmp_path / "missing" / "b.tum", [1.0], [[0, 0, 0]])
    assert "b.tum" in str(err.value)
    with pytest.raises(ValueError):
        write_tum(path, [1.0, 2.0], [[0, 0, 0]])


def test_intel_reference_stamps_are_the_scan_stamps(data_dir: Path) -> None:
    stamps, poses = read_tum(dataset(data_dir, "intel-lab/intel-reference.tum"))
    assert stamps.shape == (910,) and poses.shape == (910, 3)
    with CarmenSource(dataset(data_dir, "intel-lab/intel-raw.clf")) as source:
        scan_stamps = np.array([r.stamp for r in source if isinstance(r, ScanRecord)])
    np.testing.assert_array_equal(stamps, scan_stamps)
    assert poses[0, 0] == pytest.approx(0.600266)
    assert poses[0, 2] == pytest.approx(2 * math.atan2(-0.176404537, 0.984317753))


def test_intel_relations(data_dir: Path) -> None:
    relations = read_relations(dataset(data_dir, "intel-lab/intel.relations"))
    assert relations.t1.shape == relations.t2.shape == (2984,)
    assert relations.delta.shape == (2984, 3)
    np.testing.assert_allclose(relations.delta[0], [-0.056990, -0.128430, -1.682210])
    stamps, _ = read_tum(dataset(data_dir, "intel-lab/intel-reference.tum"))
    both = np.isin(relations.t1, stamps) & np.isin(relations.t2, stamps)
    assert int(both.sum()) == 90


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("# ok\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0\n", ["t.tum:3:", "6 fields, expected 8"]),
        ("1 0 0 0 0 0 0 1\n2 0 x 0 0 0 0 1\n", ["t.tum:2:", "field 3 'x' is not a number"]),
        ("1 0 0 0 0 0 0 2\n", ["t.tum", "norm 2"]),
        ("1 0 0 0 0 0 0 nan\n", ["t.tum:1:", "non-finite"]),
    ],
)
def test_bad_tum_files(tmp_path: Path, text: str, words: list[str]) -> None:
    path = tmp_path / "t.tum"
    path.write_text(text)
    with pytest.raises(SourceError) as err:
        read_tum(path)
    assert "\n" not in str(err.value)
    for word in words:
        assert word in str(err.value), str(err.value)


def test_bad_relations_and_missing_files(tmp_path: Path) -> None:
    path = tmp_path / "r.relations"
    path.write_bytes(b"1 2 0 0 0 0 0 0\n\xff\xfe garbage\n")
    with pytest.raises(SourceError, match=r"r\.relations:2: not text"):
        read_relations(path)
    with pytest.raises(SourceError, match="no such file"):
        read_tum(tmp_path / "absent.tum")


def test_tum_files_get_the_permissions_of_every_other_result(tmp_path: Path) -> None:
    """TUM files used to be written 0600 by their own atomic writer (issue 12, item 9)."""
    from lineslam.files import atomic_write

    tum = write_tum(tmp_path / "t.tum", [1.0, 2.0], np.zeros((2, 3)))
    other = atomic_write(tmp_path / "m.json", "{}")
    assert tum.stat().st_mode & 0o777 == other.stat().st_mode & 0o777


def test_write_tum_refuses_nan(tmp_path: Path) -> None:
    with pytest.raises(OutputError):
        write_tum(tmp_path / "t.tum", [1.0], np.array([[math.nan, 0.0, 0.0]]))
    assert not (tmp_path / "t.tum").exists()
