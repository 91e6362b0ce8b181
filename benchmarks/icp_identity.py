"""Check that ICP gives the same matches as a reference copy of the module, and time both.

Usage: python benchmarks/icp_identity.py OLD_ICP.py [--rounds N] [--no-small-gicp]

OLD_ICP.py is a copy of an earlier icp.py, e.g.
``git show main:src/lineslam/frontend/icp.py > /tmp/old_icp.py``. The Intel log runs once with
its default configuration while every ``prepare_reference`` and ``icp`` call of the motion
input is recorded; then both versions replay the recorded calls (references prepared from
the same points, the same seeds and priors), interleaved round by round so that both see the
same load, timed by CPU time. Reported: the outcome of every match (ok, reason, iterations),
the largest difference of the increments and covariances, and the CPU time of each version.
``--no-small-gicp`` makes the current version use scipy's cKDTree.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from lineslam.frontend import icp as new
from reference_copy import load_module_copy

Call = tuple[Any, ...]


def load_reference(path: Path) -> ModuleType:
    return load_module_copy(path, "reference_icp")


def record_intel_calls(intel: Path) -> list[Call]:
    """Every prepare_reference / icp call of an Intel run with the default configuration."""
    from lineslam.configure import build_config
    from lineslam.jobs.runner import run_source

    calls: list[Call] = []
    prepare, match = new.prepare_reference, new.icp

    def recording_prepare(points: Any, params: Any, *args: Any) -> Any:
        calls.append(("prepare", np.array(points, copy=True), params))
        return prepare(points, params, *args)

    def recording_icp(reference: Any, points: Any, seed: Any, params: Any, cov: Any = None) -> Any:
        seed_copy = None if seed is None else np.array(seed, copy=True)
        cov_copy = None if cov is None else np.array(cov, copy=True)
        calls.append(("icp", np.array(points, copy=True), seed_copy, params, cov_copy))
        return match(reference, points, seed, params, cov)

    new.prepare_reference, new.icp = recording_prepare, recording_icp  # type: ignore[assignment]
    try:
        config, kind = build_config(None, intel, {})
        plots_off = config.output.model_copy(update={"plots": False})
        run_source(intel, kind, config.model_copy(update={"output": plots_off}))
    finally:
        new.prepare_reference, new.icp = prepare, match  # type: ignore[assignment]
    return calls


def replay(module: ModuleType, calls: list[Call]) -> tuple[list[Any], float, float]:
    """The results of the recorded matches, and the CPU seconds of preparing and matching.

    The motion input prepares each scan as the next reference before matching it to the
    previous one, so a match uses the reference prepared two calls before the latest."""
    references: list[Any] = []
    results: list[Any] = []
    t_prepare = t_match = 0.0
    for call in calls:
        start = time.process_time()
        if call[0] == "prepare":
            references.append(module.prepare_reference(call[1], call[2]))
            t_prepare += time.process_time() - start
        else:
            _, points, seed, params, cov = call
            results.append(module.icp(references[-2], points, seed, params, cov))
            t_match += time.process_time() - start
    return results, t_prepare, t_match


def compare(old: list[Any], current: list[Any]) -> dict[str, float]:
    outcome = sum(
        (a.ok, a.reason, a.iterations) != (b.ok, b.reason, b.iterations)
        for a, b in zip(old, current, strict=True)
    )
    both = [(a, b) for a, b in zip(old, current, strict=True) if a.ok and b.ok]
    delta = max((float(np.max(np.abs(a.delta - b.delta))) for a, b in both), default=0.0)
    cov = max(
        (
            float(np.max(np.abs(a.covariance - b.covariance) / np.abs(a.covariance).max()))
            for a, b in both
        ),
        default=0.0,
    )
    return {"matches": len(old), "outcome_differs": outcome, "delta": delta, "cov_rel": cov}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("reference", type=Path, help="copy of the earlier icp.py")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds")
    parser.add_argument("--no-small-gicp", action="store_true", help="current: cKDTree")
    args = parser.parse_args(argv)
    old = load_reference(args.reference)
    data = Path(os.environ.get("LINESLAM_DATA", "../shared/data"))
    intel = data / "intel-lab" / "intel-raw.clf"
    if not intel.exists():
        raise SystemExit(f"{intel}: not found (set LINESLAM_DATA)")
    calls = record_intel_calls(intel)
    if args.no_small_gicp:
        new._small_gicp = lambda: None  # type: ignore[assignment]
    best = {"old": (math.inf, math.inf), "new": (math.inf, math.inf)}
    results: dict[str, list[Any]] = {}
    for _ in range(args.rounds):
        for key, module in (("old", old), ("new", new)):
            results[key], t_prepare, t_match = replay(module, calls)
            if t_prepare + t_match < sum(best[key]):
                best[key] = (t_prepare, t_match)
    diff = compare(results["old"], results["new"])
    print(
        f"{diff['matches']:.0f} Intel matches: outcome (ok, reason, iterations) differs in "
        f"{diff['outcome_differs']:.0f}; max |Δ increment| {diff['delta']:.3g}, "
        f"max relative Δ covariance {diff['cov_rel']:.3g}"
    )
    print(
        f"{'CPU s (best of ' + str(args.rounds) + ')':>22} {'prepare':>8} {'match':>8} {'total':>8}"
    )
    for key in ("old", "new"):
        t_prepare, t_match = best[key]
        print(f"{key:>22} {t_prepare:8.3f} {t_match:8.3f} {t_prepare + t_match:8.3f}")
    print(
        f"{'old / new':>22} {best['old'][0] / best['new'][0]:8.2f} "
        f"{best['old'][1] / best['new'][1]:8.2f} {sum(best['old']) / sum(best['new']):8.2f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
