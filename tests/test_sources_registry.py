"""The registry, the guess from the path, open_source, SourceOptions, the Protocol's promises."""

from __future__ import annotations

import typing
from pathlib import Path

import numpy as np
import pydantic
import pytest

from lineslam.errors import SourceError
from lineslam.records import LineObservations, PointObservations, ScanRecord
from lineslam.sources import (
    SOURCE_KINDS,
    CarmenSource,
    MrclamSource,
    RosbagSource,
    SourceOptions,
    VictoriaSource,
    guess_kind,
    open_source,
)
from lineslam.sources.base import SourceKind
from tests.conftest import dataset

SHARED = [
    ("intel-lab/intel-raw.clf", "carmen", CarmenSource),
    ("freiburg-079/freiburg-079-corrected.log.gz", "carmen", CarmenSource),
    ("mrpt-sena/sena.bag", "rosbag", RosbagSource),
    ("mines/exp1.bag", "rosbag", RosbagSource),
    ("mrclam/MRCLAM_Dataset6", "mrclam", MrclamSource),
    ("victoria-park/victoria_park.txt", "victoria", VictoriaSource),
]


def test_registry_covers_every_kind() -> None:
    kinds = set(typing.get_args(SourceKind)) - {"auto"}
    assert set(SOURCE_KINDS) == kinds


@pytest.mark.parametrize(("relative", "kind", "cls"), SHARED)
def test_shared_data_is_guessed_and_opened(
    data_dir: Path, relative: str, kind: str, cls: type
) -> None:
    path = dataset(data_dir, relative)
    assert guess_kind(path) == kind
    source = open_source(path, SourceOptions(max_scans=3))
    assert isinstance(source, cls)
    assert source.name == path.name and source.path == path
    with source as entered:
        assert entered is source
        records = list(source)
    exteroceptive = [r for r in records if isinstance(r, ScanRecord | PointObservations)]
    assert len(exteroceptive) == 3
    assert np.all(np.diff([r.stamp for r in records]) >= 0.0)


def test_guess_from_suffix_and_contents(tmp_path: Path) -> None:
    for name, kind in [
        ("a.clf", "carmen"),
        ("a.log", "carmen"),
        ("a.clf.gz", "carmen"),
        ("a.bag", "rosbag"),
        ("a.db3", "rosbag"),
        ("a.mcap", "rosbag"),
    ]:
        (tmp_path / name).write_bytes(b"")
        assert guess_kind(tmp_path / name) == kind, name
    ros2 = tmp_path / "ros2bag"
    ros2.mkdir()
    (ros2 / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    assert guess_kind(ros2) == "rosbag"
    mrclam = tmp_path / "MRCLAM_Dataset1"
    mrclam.mkdir()
    (mrclam / "Robot1_Odometry.dat").write_text("# t v w\n")
    assert guess_kind(mrclam) == "mrclam"
    vic = tmp_path / "park.txt"
    vic.write_text("# comment\n\nLANDMARK 0 1 2 3 0.4 0 0.4\n")
    assert guess_kind(vic) == "victoria"
    carmen = tmp_path / "robot.txt"
    carmen.write_text("# CARMEN\nPARAM a b 1 host 1\n")
    assert guess_kind(carmen) == "carmen"
    assert guess_kind(None) == "sim"


@pytest.mark.parametrize(
    ("make", "words"),
    [
        (lambda p: p / "absent.clf", ["absent.clf", "no such file"]),
        (lambda p: p, ["neither a ROS 2 bag", "nor an MRCLAM dataset"]),
    ],
)
def test_unknown_paths(
    tmp_path: Path, make: typing.Callable[[Path], Path], words: list[str]
) -> None:
    with pytest.raises(SourceError) as err:
        open_source(make(tmp_path), SourceOptions())
    assert "\n" not in str(err.value)
    for word in words:
        assert word in str(err.value)


def test_unrecognised_files(tmp_path: Path) -> None:
    text = tmp_path / "notes.txt"
    text.write_text("hello world\n")
    with pytest.raises(SourceError, match=r"notes\.txt: cannot tell the kind.*'hello world'"):
        open_source(text)
    blob = tmp_path / "blob.dat"
    blob.write_bytes(np.random.default_rng(0).integers(0, 256, 1000, dtype=np.uint8).tobytes())
    with pytest.raises(SourceError, match=r"blob\.dat: not a text file"):
        open_source(blob)


def test_explicit_kind_overrides_the_guess(tmp_path: Path) -> None:
    path = tmp_path / "scans.dat"
    path.write_text("FLASER 2 1.0 2.0 0 0 0 0 0 0 5.0 host 5.0\n")
    with open_source(path, SourceOptions(kind="carmen")) as source:
        assert isinstance(source, CarmenSource)
        assert [type(r).__name__ for r in source] == ["OdometryRecord", "ScanRecord"]
    with pytest.raises(SourceError, match="needs a path"):
        open_source(None, SourceOptions(kind="carmen"))


def test_sim_is_the_default_and_honours_the_window() -> None:
    source = open_source(None, SourceOptions())
    assert source.name and source.truth_map is not None
    with open_source(None, SourceOptions(max_scans=4)) as windowed:
        records = list(windowed)
    observations = [r for r in records if isinstance(r, ScanRecord | LineObservations)]
    assert len(observations) == 4
    assert np.all(np.diff([r.stamp for r in records]) >= 0.0)


def test_source_options_validate() -> None:
    options = SourceOptions()
    assert (options.kind, options.scan_topic, options.robot, options.laser_frame) == (
        "auto",
        "/scan",
        1,
        None,
    )
    with pytest.raises(pydantic.ValidationError):
        options.robot = 2  # type: ignore[misc]  # frozen
    for bad in ({"colour": 1}, {"robot": 6}, {"kind": "csv"}, {"start": 5.0, "end": 1.0}):
        with pytest.raises(pydantic.ValidationError):
            SourceOptions(**bad)
