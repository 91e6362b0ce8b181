"""The filter-step benchmark of `lineslam bench` as a script (tables with in-run ratios).

    python benchmarks/bench_filter.py [--sections filter,realtime,jcbb,icp] [--repeats 30]

A whole step (predict, associate, update, augment) is timed against the bare rank-10 update
P − K S Kᵀ of the same N×N matrix, measured in the same run: the ratio is what to compare
across machines, not the milliseconds.
"""

from __future__ import annotations

import argparse
import os

# One BLAS thread, as the CLI does: set before numpy is imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


def main() -> None:
    from rich.console import Console

    from lineslam.jobs.bench import SECTIONS, run_benchmarks

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sections", default="filter", help=f"comma-separated of {SECTIONS}")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--sizes", default="50,100,200,400,1000")
    args = parser.parse_args()
    tables = run_benchmarks(
        [int(s) for s in args.sizes.split(",")],
        repeats=args.repeats,
        sections={s.strip() for s in args.sections.split(",")},
    )
    console = Console()
    for table in tables.values():
        console.print(table.render())


if __name__ == "__main__":
    main()
