"""Soak: a long run of the simulated world — P symmetric PSD throughout, memory flat.

    nice python benchmarks/soak.py [--steps 100000] [--every 1000] [--json soak.json]

The filter runs step by step on the default simulated world (lines observed directly, the
default configuration) for ``--steps`` motion steps. Every ``--every``-th step it checks that
P is symmetric (max |P − Pᵀ| ≤ 1e−12 · max |P|) and positive semi-definite (smallest
eigenvalue ≥ −1e−9 · largest), and samples the resident set size. The run keeps no per-step
history (``Slam(history=False)``, as a long-running node would), so after a warm-up (the
first ``--warmup`` fraction of the steps, when the map fills and the allocator settles) RSS
should stay flat: the table ends with its growth after warm-up, the target being < 5 %.
Not a test (it takes minutes): issue 12 item 13 and issue 13's "RSS flat".
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


def rss_mb() -> float:
    """Current resident set size (MB), from /proc (Linux)."""
    with open("/proc/self/status", encoding="ascii") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def check_covariance(p: Any) -> tuple[float, float]:
    """(asymmetry relative to max |P|, smallest eigenvalue relative to the largest)."""
    import numpy as np

    scale = float(np.abs(p).max()) or 1.0
    asym = float(np.abs(p - p.T).max()) / scale
    eig = np.linalg.eigvalsh(0.5 * (p + p.T))
    return asym, float(eig[0] / max(eig[-1], 1e-300))


def soak(steps: int, every: int, warmup: float, seed: int = 0) -> dict[str, Any]:
    from lineslam.config import Config
    from lineslam.jobs.runner import observer_limits
    from lineslam.sim.robot import SimConfig
    from lineslam.sim.source import SimulatedSource
    from lineslam.slam.step import Slam

    sim = SimConfig(seed=seed, laps=1e6, max_steps=steps)
    config = Config(sim=sim)
    source = SimulatedSource(sim)
    slam = Slam(
        config,
        truth_map=source.truth_map,
        frontend="lines",
        observer=observer_limits(config, "lines"),
        history=False,
    )
    samples: list[dict[str, Any]] = []
    worst_asym, worst_eig = 0.0, 1.0
    t0 = time.perf_counter()
    last = 0
    for record in source:
        slam.process(record)
        step = slam.steps_done
        if step == last or step % every:
            continue
        last = step
        assert slam.state is not None
        asym, eig = check_covariance(slam.state.P)
        worst_asym, worst_eig = max(worst_asym, asym), min(worst_eig, eig)
        samples.append(
            {
                "step": step,
                "rss_mb": rss_mb(),
                "features": slam.state.n_features,
                "N": slam.state.dim,
                "asymmetry": asym,
                "min_eig_ratio": eig,
                "wall_s": time.perf_counter() - t0,
            }
        )
    slam.flush()
    after = [s for s in samples if s["step"] >= warmup * steps] or samples[-1:]
    base = after[0]["rss_mb"]
    growth = (max(s["rss_mb"] for s in after) - base) / base
    return {
        "steps": slam.steps_done,
        "wall_s": time.perf_counter() - t0,
        "rss_after_warmup_mb": base,
        "rss_max_mb": max(s["rss_mb"] for s in after),
        "rss_final_mb": samples[-1]["rss_mb"] if samples else float("nan"),
        "rss_growth": growth,
        "worst_asymmetry": worst_asym,
        "worst_min_eig_ratio": worst_eig,
        "symmetric": worst_asym <= 1e-12,
        "psd": worst_eig >= -1e-9,
        "rss_flat": growth < 0.05,
        "samples": samples,
    }


def main() -> None:
    from rich.console import Console
    from rich.table import Table

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--every", type=int, default=1000)
    parser.add_argument("--warmup", type=float, default=0.1, help="fraction of the steps")
    parser.add_argument("--json", default=None, help="also write the result here")
    args = parser.parse_args()
    result = soak(args.steps, args.every, args.warmup)
    table = Table(title=f"soak: {result['steps']} simulated steps, checked every {args.every}")
    for col in ("step", "features", "N", "rss_mb", "asymmetry", "min_eig_ratio", "wall_s"):
        table.add_column(col, justify="right")
    samples = result["samples"]
    stride = max(1, len(samples) // 20)
    shown = samples[::stride]
    if samples and shown[-1] is not samples[-1]:
        shown.append(samples[-1])
    for s in shown:
        table.add_row(
            str(s["step"]), str(s["features"]), str(s["N"]), f"{s['rss_mb']:.1f}",
            f"{s['asymmetry']:.1e}", f"{s['min_eig_ratio']:.1e}", f"{s['wall_s']:.0f}",
        )  # fmt: skip
    console = Console()
    console.print(table)
    summary = {k: v for k, v in result.items() if k != "samples"}
    console.print(summary)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as out:
            json.dump(result, out, indent=1)


if __name__ == "__main__":
    main()
