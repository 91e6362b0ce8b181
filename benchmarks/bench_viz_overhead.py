"""What seeing a run costs: runtime with and without the observers, ratios from the same run.

Usage: python benchmarks/bench_viz_overhead.py [--json] [--laps L] [--repeats N] [--quick]

Every row runs the filter over the same simulated world in this process; the baseline rows are
repeated and interleaved with the others, and each row reports its best wall time (the least
disturbed by other processes on a shared machine). Rows:

* ``no observers`` — ``on_step=None``: what ``lineslam run`` does without --view/--video/--rerun;
* ``observing(nothing asked)`` — the CLI's path with nothing asked for (it yields None);
* ``empty chain`` / ``playback, no limit`` — the cost of the chain and of the playback gate;
* ``sim scans on`` — the simulator also makes scans (the CLI turns them on to draw them);
* the view (off-screen), the video (every step, every 10th), the Rerun recording.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from lineslam.config import Config  # noqa: E402
from lineslam.jobs.runner import run  # noqa: E402
from lineslam.sim.source import SimulatedSource  # noqa: E402
from lineslam.slam.telemetry import StepOutput  # noqa: E402
from lineslam.viz.observers import (  # noqa: E402
    ObserverOptions,
    Observers,
    build_observers,
    observing,
)
from lineslam.viz.playback import Playback  # noqa: E402

OnStep = Callable[[StepOutput], None] | None


def _config(laps: float, scans: bool) -> Config:
    base = Config()
    return base.model_copy(
        update={"sim": base.sim.model_copy(update={"laps": laps, "scans": scans})}
    )


def _time_run(config: Config, make: Callable[[Path], tuple[OnStep, Callable[[], Any]]]) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        on_step, close = make(Path(tmp))
        source = SimulatedSource(config.sim)
        start = time.perf_counter()
        result = run(source, config, on_step=on_step)
        close()
        elapsed = time.perf_counter() - start
    assert result.steps > 0
    return elapsed


def _none(_tmp: Path) -> tuple[OnStep, Callable[[], Any]]:
    return None, lambda: None


def _observing_nothing(_tmp: Path) -> tuple[OnStep, Callable[[], Any]]:
    ctx = observing(ObserverOptions(), None, Config())
    on_step = ctx.__enter__()
    return on_step, lambda: ctx.__exit__(None, None, None)


def _empty_chain(_tmp: Path) -> tuple[OnStep, Callable[[], Any]]:
    chain = Observers()
    return chain, chain.close


def _playback(_tmp: Path) -> tuple[OnStep, Callable[[], Any]]:
    chain = Observers(playback=Playback(rate=1e12))
    return chain, chain.close


def _with(options: Callable[[Path], ObserverOptions], truth: bool = True) -> Any:
    def make(tmp: Path) -> tuple[OnStep, Callable[[], Any]]:
        source = SimulatedSource(Config().sim)
        chain = build_observers(options(tmp), source.truth_map if truth else None, out_dir=tmp)
        return chain, chain.close

    return make


ROWS: list[tuple[str, bool, Callable[[Path], tuple[OnStep, Callable[[], Any]]], bool]] = [
    # name, sim scans on, factory, heavy (run fewer times)
    ("no observers (baseline)", False, _none, False),
    ("observing(nothing asked)", False, _observing_nothing, False),
    ("empty chain", False, _empty_chain, False),
    ("playback, no limit", False, _playback, False),
    ("sim scans on, no observers", True, _none, False),
    ("rerun recording", True, _with(lambda t: ObserverOptions(rerun=t / "r.rrd")), True),
    (
        "video, every 10th step",
        True,
        _with(lambda t: ObserverOptions(video=t / "v.mp4", video_every=10)),
        True,
    ),
    ("video, every step", True, _with(lambda t: ObserverOptions(video=t / "v.mp4")), True),
    ("view, off-screen", True, _with(lambda t: ObserverOptions(view=True, hold=False)), True),
]


def benchmark(laps: float, repeats: int, quick: bool = False) -> list[dict[str, Any]]:
    best: dict[str, float] = {}
    steps = run(SimulatedSource(_config(laps, False).sim), _config(laps, False)).steps
    rounds = max(repeats, 1)
    for r in range(rounds):
        for name, scans, make, heavy in ROWS:
            if heavy and (quick or r >= max(1, rounds // 3)):
                continue
            elapsed = _time_run(_config(laps, scans), make)
            best[name] = min(best.get(name, float("inf")), elapsed)
    base = best[ROWS[0][0]]
    return [
        {
            "observers": name,
            "runtime_s": best[name],
            "ms_per_step": 1e3 * best[name] / steps,
            "ratio": best[name] / base,
            "steps": steps,
        }
        for name, *_ in ROWS
        if name in best
    ]


def format_table(rows: list[dict[str, Any]]) -> str:
    width = max(len(r["observers"]) for r in rows)
    lines = [f"{'observers':<{width}} {'runtime s':>10} {'ms/step':>9} {'× baseline':>11}"]
    for r in rows:
        lines.append(
            f"{r['observers']:<{width}} {r['runtime_s']:>10.3f} {r['ms_per_step']:>9.2f} "
            f"{r['ratio']:>11.2f}"
        )
    lines.append(f"{rows[0]['steps']} filter steps per run; best wall time of the repeats")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    parser.add_argument("--laps", type=float, default=1.0, help="laps of the simulated route")
    parser.add_argument("--repeats", type=int, default=5, help="rounds of the light rows")
    parser.add_argument("--quick", action="store_true", help="only the light rows")
    args = parser.parse_args(argv)
    rows = benchmark(args.laps, args.repeats, args.quick)
    print(json.dumps(rows, indent=2) if args.json else format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
