"""Intel end to end: the motion input in this process ("off") or in a second one ("on").

Usage: python benchmarks/motion_process.py [--rounds N] [--log PATH] [--out TABLE.txt]

Each run is `lineslam.jobs.bench.realtime_row` (the default configuration) in a fresh
interpreter; the two modes alternate, the order swapped every round, so that both see the same
load. Reported per run: the 1-minute load average before it, the wall time and real-time
factor, the CPU of the filter's process and of the worker (rtf_two_cores: data time over the
larger of the two, the pace with two free cores, waits aside); then the medians and the per-round
wall ratio off / on (> 1: the second process is faster). On a machine whose cores are busy
with other work the second process has no core of its own, and the ratio says so (≤ 1).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

CODE = (
    "import json, sys; from pathlib import Path; from lineslam.jobs.bench import realtime_row; "
    "print(json.dumps(realtime_row(Path(sys.argv[1]), 'intel', sys.argv[2])))"
)


def one_run(log: Path, mode: str) -> dict[str, Any]:
    out = subprocess.run(
        [sys.executable, "-c", CODE, str(log), mode], check=True, capture_output=True, text=True
    ).stdout
    return dict(json.loads(out.strip().splitlines()[-1]))


def main() -> None:
    data = Path(os.environ.get("LINESLAM_DATA", Path.cwd().parent / "shared" / "data"))
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--log", type=Path, default=data / "intel-lab" / "intel-raw.clf")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    lines = [f"{'round':>5} {'mode':>4} {'load1':>6} {'wall_s':>7} {'rtf':>6} {'cpu_s':>6} "
             f"{'worker_cpu_s':>12} {'rtf_two_cores':>13}"]  # fmt: skip
    print(lines[0], flush=True)
    runs: dict[str, list[dict[str, Any]]] = {"off": [], "on": []}
    for r in range(args.rounds):
        for mode in ("off", "on") if r % 2 == 0 else ("on", "off"):
            load = os.getloadavg()[0]
            row = one_run(args.log, mode)
            row["load1"] = load
            runs[mode].append(row)
            lines.append(
                f"{r:>5} {mode:>4} {load:>6.2f} {row['wall_s']:>7.3f} "
                f"{row['realtime_factor']:>6.0f} {row['cpu_s']:>6.3f} {row['worker_cpu_s']:>12.3f} "
                f"{row['realtime_factor_two_cores']:>13.0f}"
            )
            print(lines[-1], flush=True)
    data_s = runs["off"][0]["data_s"]
    for mode, rows in runs.items():
        wall = statistics.median(r["wall_s"] for r in rows)
        lines.append(
            f"median {mode}: wall {wall:.3f} s (RTF {data_s / wall:.0f}), "
            f"cpu {statistics.median(r['cpu_s'] for r in rows):.3f} s, "
            f"worker cpu {statistics.median(r['worker_cpu_s'] for r in rows):.3f} s"
        )
    ratios = [a["wall_s"] / b["wall_s"] for a, b in zip(runs["off"], runs["on"], strict=True)]
    lines.append(
        "per-round wall off/on: "
        + ", ".join(f"{x:.2f}" for x in ratios)
        + f"; median {statistics.median(ratios):.3f}; cpus {len(os.sched_getaffinity(0))}"
    )
    print("\n".join(lines[-3:]))
    if args.out is not None:
        args.out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
