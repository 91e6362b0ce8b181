"""Check that line extraction returns the same lines as a reference copy of the module.

Usage: python benchmarks/extraction_identity.py OLD_MODULE.py [--per-log N] [--speed]

OLD_MODULE.py is a copy of an earlier line_extraction.py, e.g.
``git show main:src/lineslam/frontend/line_extraction.py > /tmp/old_le.py``. Every scan of Intel,
the first N scans of each Radish drift log and the benchmark's synthetic scans go through both
versions with the default parameters (synthetic scans also with a 5 m range cap); the numbers
of lines must match and lines, covariances and end points agree to 1e-9.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import numpy as np

from lineslam.frontend import line_extraction as new
from lineslam.frontend.bench import synthetic_room_scans
from lineslam.records import ScanRecord
from lineslam.sources import open_source
from reference_copy import load_module_copy

TOLERANCE = 1e-9


def load_reference(path: Path) -> ModuleType:
    return load_module_copy(path, "reference_line_extraction")


def log_scans(path: Path, limit: int | None) -> Iterator[ScanRecord]:
    count = 0
    with open_source(path) as source:
        for record in source:
            if isinstance(record, ScanRecord):
                yield record
                count += 1
                if limit is not None and count >= limit:
                    return


def compare(old: ModuleType, scans: Iterator[ScanRecord], cap: float | None) -> tuple[int, float]:
    old_params = old.LineExtractionParams(max_valid_range_m=cap)
    new_params = new.LineExtractionParams(max_valid_range_m=cap)
    n, worst = 0, 0.0
    for scan in scans:
        a = old.extract_lines(scan, old_params)
        b = new.extract_lines(scan, new_params)
        if a.lines.shape != b.lines.shape:
            raise SystemExit(
                f"scan at {scan.stamp}: {a.lines.shape[0]} vs {b.lines.shape[0]} lines"
            )
        for x, y in (
            (a.lines, b.lines),
            (a.covariances, b.covariances),
            (a.endpoints, b.endpoints),
        ):
            if x.size:
                worst = max(worst, float(np.max(np.abs(x - y))))
        if (a.truth_ids is None) != (b.truth_ids is None) or (
            a.truth_ids is not None and not np.array_equal(a.truth_ids, b.truth_ids)
        ):
            raise SystemExit(f"scan at {scan.stamp}: truth ids differ")
        n += 1
    if worst > TOLERANCE:
        raise SystemExit(f"difference {worst:.3g} exceeds {TOLERANCE}")
    return n, worst


def speed_table(old: ModuleType, intel: Path, repeats: int = 7) -> None:
    """Scans/s of both versions by CPU time, interleaved pass by pass so that both see the same
    load (wall time on a shared machine mostly measures the other processes)."""
    sets = [(f"synthetic {b}", synthetic_room_scans(b, count=50)) for b in (361, 682, 1080)]
    if intel.exists():
        sets.append(("intel", list(log_scans(intel, None))))
    print(f"{'scans':>16} {'before/s':>9} {'after/s':>9} {'after/before':>12}  (CPU time)")
    for name, scans in sets:
        best = {"old": math.inf, "new": math.inf}
        for _ in range(repeats):
            for key, module in (("old", old), ("new", new)):
                params = module.LineExtractionParams()
                start = time.process_time()
                for scan in scans:
                    module.extract_lines(scan, params)
                best[key] = min(best[key], (time.process_time() - start) / len(scans))
        ratio = best["old"] / best["new"]
        print(f"{name:>16} {1 / best['old']:9.0f} {1 / best['new']:9.0f} {ratio:12.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("reference", type=Path, help="copy of the earlier line_extraction.py")
    parser.add_argument("--per-log", type=int, default=1000, help="scans per Radish log")
    parser.add_argument("--speed", action="store_true", help="also time both versions")
    args = parser.parse_args(argv)
    old = load_reference(args.reference)
    data = Path(os.environ.get("LINESLAM_DATA", "../shared/data"))
    sets: list[tuple[str, Iterator[ScanRecord], int | None]] = []
    for beams in (180, 361, 682, 1080):
        room = synthetic_room_scans(beams, count=200)
        sets.append((f"synthetic {beams}", iter(room), None))
        sets.append((f"synthetic {beams}, 5 m cap", iter(room), 5.0))
    intel = data / "intel-lab" / "intel-raw.clf"
    if intel.exists():
        sets.append(("intel", log_scans(intel, None), None))
    for log in sorted((data / "radish").glob("*-drift.clf")):
        sets.append((log.stem, log_scans(log, args.per_log), None))
    total, worst = 0, 0.0
    for name, scans, cap in sets:
        n, diff = compare(old, scans, cap)
        total += n
        worst = max(worst, diff)
        print(f"{name:>28}  {n:6d} scans  max |Δ| {diff:.3g}")
    print(f"identical: {total} scans, max |Δ| {worst:.3g} (tolerance {TOLERANCE:g})")
    if args.speed:
        speed_table(old, intel)
    return 0


if __name__ == "__main__":
    sys.exit(main())
