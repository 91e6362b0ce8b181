"""Every reader survives corrupt input: the CI-sized run of the reader fuzzer (issue 12).

200 deterministic mutations of real seed files per reader, each read to the end in a worker
under a time limit, and 20 readable ones per reader through the whole filter. The benchmark
(benchmarks/fuzz_readers.py) runs the same cases at ≥ 10,000 per reader.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from lineslam.errors import SourceError
from lineslam.records import OdometryRecord, ScanRecord
from tests.fuzz import harness
from tests.fuzz.harness import READERS, Fuzzer, NonFinite, build_case, fuzz_reader, make_seeds

CASES = 200
FILTER_RUNS = 20
BAD = ("untyped", "typed_unclear", "nonfinite", "hang", "crash")


@pytest.fixture(scope="module")
def seeds(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return make_seeds(data_dir, tmp_path_factory.mktemp("seeds"))


@pytest.fixture(scope="module")
def fuzzer(seeds: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fuzzer]:
    f = Fuzzer(seeds, tmp_path_factory.mktemp("cases"), timeout_s=30.0)
    yield f
    f.close()


@pytest.mark.slow
@pytest.mark.parametrize("reader", READERS)
def test_reader_survives_corrupt_input(fuzzer: Fuzzer, reader: str) -> None:
    tally = harness.Tally()
    for _, tally in fuzz_reader(fuzzer, reader, range(CASES), FILTER_RUNS):  # noqa: B007
        pass
    assert tally.outcomes.total() == CASES
    found = {k: tally.outcomes[k] + tally.filter_runs[k] for k in BAD}
    assert not any(found.values()), f"{reader}: {found}; examples: {tally.examples}"
    # The mutations must leave enough inputs readable for the end-to-end part to mean
    # something, and reject enough to show they corrupt.
    assert tally.outcomes["typed"] >= CASES // 10
    assert tally.outcomes["read"] >= 10
    # Every readable case up to FILTER_RUNS went through the whole filter and kept it sound.
    assert tally.filter_runs["read"] == min(FILTER_RUNS, tally.outcomes["read"])


def test_cases_are_deterministic(seeds: dict[str, Path], tmp_path: Path) -> None:
    for reader in ("carmen", "ros2_mcap", "mrclam"):
        a = build_case(reader, 17, seeds[reader], tmp_path / "a")
        first = _contents(a[1])
        b = build_case(reader, 17, seeds[reader], tmp_path / "b")
        assert a[0] == b[0]
        assert first == _contents(b[1])
        c = build_case(reader, 18, seeds[reader], tmp_path / "c")
        assert (c[0], _contents(c[1])) != (a[0], first)


def _contents(path: Path) -> dict[str, bytes]:
    if path.is_dir():
        return {p.name: p.read_bytes() for p in sorted(path.iterdir()) if p.is_file()}
    return {path.name: path.read_bytes()}


def test_seeds_read_cleanly(seeds: dict[str, Path]) -> None:
    for reader, seed in seeds.items():
        assert harness.read_case(reader, seed) > 0, reader


# -- the classifier can fail -------------------------------------------------------------------


def test_classifier_tells_the_outcomes_apart(tmp_path: Path) -> None:
    path = tmp_path / "log.clf"
    path.write_text("x")

    def raise_(err: BaseException) -> None:
        raise err

    assert harness.classify("carmen", path, "m", lambda: None)[0] == "read"
    typed = harness.classify("carmen", path, "m", lambda: raise_(SourceError("log.clf:3: bad")))
    assert typed[0] == "typed"
    unnamed = harness.classify("carmen", path, "m", lambda: raise_(SourceError("bad\nworse")))
    assert unnamed[0] == "typed_unclear"
    untyped = harness.classify("carmen", path, "m", lambda: raise_(ZeroDivisionError("x")))
    assert untyped[0] == "untyped"
    assert "ZeroDivisionError" in untyped[1]
    leak = harness.classify("carmen", path, "m", lambda: raise_(NonFinite("P holds NaN")))
    assert leak[0] == "nonfinite"


@pytest.mark.parametrize(
    "record",
    [
        OdometryRecord(1.0, np.array([0.0, math.nan, 0.0])),
        OdometryRecord(1.0, np.array([1e300, 0.0, 0.0])),
        ScanRecord(1.0, -math.inf, 0.01, np.ones(3), 0.0, 10.0),
        ScanRecord(1.0, 0.0, 0.01, np.ones(3), 0.0, 10.0, laser_pose=np.array([0, 0, math.nan])),
    ],
)
def test_leak_check_catches_what_must_not_reach_the_filter(record: object) -> None:
    with pytest.raises(NonFinite):
        harness.check_record(record)


def test_leak_check_allows_no_return_ranges() -> None:
    scan = ScanRecord(1.0, 0.0, 0.01, np.array([1.0, math.inf, math.nan]), 0.0, 10.0)
    harness.check_record(scan)


def _sleep_forever(_reader: str, _path: Path) -> int:
    time.sleep(60)
    return 0


def _die(_reader: str, _path: Path) -> int:
    import os

    os._exit(3)


@pytest.mark.parametrize(("target", "outcome"), [(_sleep_forever, "hang"), (_die, "crash")])
def test_hangs_and_crashes_are_caught(
    seeds: dict[str, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    target: object,
    outcome: str,
) -> None:
    monkeypatch.setattr(harness, "read_case", target)  # the forked worker inherits it
    f = Fuzzer(seeds, tmp_path, timeout_s=1.0)
    try:
        (kind, _), _, _ = f.run("tum", 0, whole=False)
    finally:
        f.close()
    assert kind == outcome
