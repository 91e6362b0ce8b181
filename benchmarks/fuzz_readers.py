"""Fuzz every reader with deterministic mutations of real seed files (issue 12, item 12).

    nice python benchmarks/fuzz_readers.py --cases 10000 [--readers carmen,tum] [--first 0]

For each reader (CARMEN, ROS 1 bag, ROS 2 bag as sqlite3 and mcap, MRCLAM, Victoria Park, TUM,
relations, config YAML) it reads ``--cases`` mutated inputs to the end under a time limit and
runs the first 20 readable ones through the whole filter (tests/fuzz/harness.py says how), then
prints a Markdown table of outcomes per reader and up to five examples of every outcome that
is not ``read`` or ``typed``. The target: 0 untyped, 0 hangs, 0 crashes, 0 non-finite leaks.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.fuzz.harness import (  # noqa: E402
    OUTCOMES,
    READERS,
    Fuzzer,
    Tally,
    fuzz_reader,
    make_seeds,
    scratch_dir,
)


def table(tallies: dict[str, Tally], seconds: dict[str, float]) -> str:
    head = "| reader | cases | " + " | ".join(OUTCOMES) + " | filter runs (ok / not) | s |"
    rule = "|" + "---|" * (len(OUTCOMES) + 4)
    rows = [head, rule]
    for reader, t in tallies.items():
        ok = t.filter_runs["read"]
        bad = t.filter_runs.total() - ok
        cells = " | ".join(str(t.outcomes[o]) for o in OUTCOMES)
        rows.append(
            f"| {reader} | {t.outcomes.total()} | {cells} | {ok} / {bad} | {seconds[reader]:.0f} |"
        )
    total = {o: sum(t.outcomes[o] for t in tallies.values()) for o in OUTCOMES}
    n = sum(total.values())
    ok = sum(t.filter_runs["read"] for t in tallies.values())
    bad = sum(t.filter_runs.total() for t in tallies.values()) - ok
    rows.append(
        f"| **all** | {n} | "
        + " | ".join(str(total[o]) for o in OUTCOMES)
        + f" | {ok} / {bad} | {sum(seconds.values()):.0f} |"
    )
    return "\n".join(rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=10_000, help="cases per reader")
    parser.add_argument("--first", type=int, default=0, help="first case number")
    parser.add_argument("--readers", default=",".join(READERS))
    parser.add_argument("--timeout", type=float, default=20.0, help="seconds per case")
    parser.add_argument("--filter-runs", type=int, default=20)
    parser.add_argument(
        "--data",
        type=Path,
        default=Path(os.environ.get("LINESLAM_DATA", REPO.parent / "shared" / "data")),
    )
    args = parser.parse_args()
    readers = [r for r in args.readers.split(",") if r]
    unknown = sorted(set(readers) - set(READERS))
    if unknown:
        parser.error(f"unknown readers {unknown}; known: {', '.join(READERS)}")
    # SIGTERM (timeout, kill) still removes the scratch folder and stops the worker.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    scratch = scratch_dir()
    tallies: dict[str, Tally] = {}
    seconds: dict[str, float] = {}
    try:
        seeds = make_seeds(args.data, scratch / "seeds")
        fuzzer = Fuzzer(seeds, scratch, timeout_s=args.timeout)
        try:
            for reader in readers:
                start = time.perf_counter()
                cases = range(args.first, args.first + args.cases)
                tally = Tally()
                for case, tally in fuzz_reader(fuzzer, reader, cases, args.filter_runs):
                    if (case - args.first + 1) % 500 == 0:
                        print(
                            f"{reader}: {case - args.first + 1} cases {dict(tally.outcomes)}",
                            file=sys.stderr,
                            flush=True,
                        )
                tallies[reader] = tally
                seconds[reader] = time.perf_counter() - start
        finally:
            fuzzer.close()
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    print(table(tallies, seconds))
    for reader, t in tallies.items():
        for kind, examples in sorted(t.examples.items()):
            print(f"\n{reader} {kind}:")
            for line in examples:
                print(f"  {line}")
    bad = sum(
        t.outcomes[o] + t.filter_runs[o]
        for t in tallies.values()
        for o in ("untyped", "nonfinite", "hang", "crash", "typed_unclear")
    )
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
