"""`lineslam bench`: per-step filter cost against the memory floor and a bare rank-10
covariance update, and the costs of JCBB (against nearest neighbour) and of ICP odometry per
scan.

Two references, both measured in the same run on an N×N array (all timings are CPU time of
this process, see ``_clock``):

* the roofline: one read and one write pass over P (``np.add(p, 0.0, out=p)`` on a
  contiguous N×N array): an EKF update must at least touch every entry of P once, so this is
  its floor once P is out of cache;
* the bare update P − K S Kᵀ for a 10-row update (m = 5 line observations), written the
  obvious way (one N×N temporary).

A whole lineslam step (predict, associate, update, augment one new line) is reported as a
multiple of both. Each repetition starts from a fresh copy of the same state, so sizes stay
fixed. The fitted exponent of step time against N (sizes with N ≥ 400) should be 2.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lineslam.features.base import FeatureKind
from lineslam.features.lines import LINE_MODEL
from lineslam.features.points import POINT_MODEL
from lineslam.geometry import compose
from lineslam.slam.associate import chi2_threshold, compatibility, nearest_neighbour
from lineslam.slam.state import JointState
from lineslam.slam.update import update_with_pairs

#: Stage timers read the process's CPU time: on a shared machine wall time also counts the
#: time other processes hold the core, which is noise here (memory stalls still count).
_clock = time.process_time

STAGES = ("predict", "associate", "update", "augment", "step")
FILTER_COLUMNS = [
    "n", "N", "P_MB", "pass_ms", "predict_x", "associate_x", "update_x", "augment_x", "step_ms",
    "step_x", "steps_per_s", "bare_rank10_ms", "update_over_bare", "step_over_bare",
]  # fmt: skip
#: Sizes whose P (with the copies the benchmark makes) does not fit in memory are skipped.
_MEMORY_COPIES = 4


def _random_map(n: int, rng: np.random.Generator) -> JointState:
    state = JointState([0.0, 0.0, 0.0], covariance=np.diag([1e-3, 1e-3, 1e-4]), capacity=n + 16)
    z = np.column_stack([rng.uniform(0.5, 30.0, n), rng.uniform(-np.pi, np.pi, n)])
    r = np.tile(np.diag([1e-3, 1e-4]), (n, 1, 1))
    for start in range(0, n, 64):  # in chunks: one augment of n lines would need (2n)² scratch
        state.augment(z[start : start + 64], r[start : start + 64], FeatureKind.LINE)
    for _ in range(3):  # correlate the map with the robot like a real run does
        state.predict(np.array([0.1, 0.0, 0.01]), np.diag([1e-4, 1e-4, 1e-5]))
    return state


def _median_ms(base: JointState, work: Callable[[JointState], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        state = base.copy()  # not timed
        t0 = _clock()
        work(state)
        times.append(_clock() - t0)
    return float(np.median(times) * 1e3)


def filter_step_row(n: int, m: int = 5, repeats: int = 30, seed: int = 0) -> dict[str, Any]:
    """Median time (ms) of each stage and of a whole step, n features, m observed lines."""
    rng = np.random.default_rng(seed)
    base = _random_map(n, rng)
    gate = chi2_threshold(0.95)
    q = np.diag([1e-4, 1e-4, 1e-5])
    u = np.array([0.1, 0.0, 0.01])
    seen = rng.choice(n, size=m, replace=False)
    r_obs = np.tile(np.diag([1e-3, 1e-4]), (m + 1, 1, 1))
    # m observations of mapped lines from the predicted pose, plus one new line.
    pose = compose(base.pose, u)
    z_seen = LINE_MODEL.predict(pose, base.feature_values(seen))[0]
    z_seen[:, 0] = np.abs(z_seen[:, 0])
    z = np.vstack([z_seen + rng.normal(size=(m, 2)) * [0.005, 0.002], [[40.0, 0.5]]])

    predicted = base.copy()
    predicted.predict(u, q)
    compat = compatibility(predicted, FeatureKind.LINE, z, r_obs, judged_below=gate, held_only=True)
    assoc = nearest_neighbour(compat, gate)

    def whole_step(state: JointState) -> None:
        state.predict(u, q)
        c = compatibility(state, FeatureKind.LINE, z, r_obs, judged_below=gate, held_only=True)
        a = nearest_neighbour(c, gate)
        update_with_pairs(state, [(c, a.pairs)])
        state.augment(z[a.new], r_obs[a.new], FeatureKind.LINE)

    row: dict[str, Any] = {"n": n, "N": base.dim, "m": m, "paired": len(assoc.pairs)}
    row["predict_ms"] = _median_ms(base, lambda s: s.predict(u, q), repeats)
    row["associate_ms"] = _median_ms(
        predicted,
        lambda s: nearest_neighbour(
            compatibility(s, FeatureKind.LINE, z, r_obs, judged_below=gate, held_only=True),
            gate,
        ),
        repeats,
    )
    row["update_ms"] = _median_ms(
        predicted, lambda s: update_with_pairs(s, [(compat, assoc.pairs)]), repeats
    )
    row["augment_ms"] = _median_ms(
        predicted, lambda s: s.augment(z[assoc.new], r_obs[assoc.new], FeatureKind.LINE), repeats
    )
    row["step_ms"] = _median_ms(base, whole_step, repeats)

    dim = base.dim
    p = base.P.copy()  # contiguous N×N, the same numbers
    k = rng.normal(size=(dim, 2 * m)) * 1e-3
    s = np.eye(2 * m)

    def timed(work: Callable[[], object]) -> float:
        times = []
        for _ in range(repeats):
            t0 = _clock()
            work()
            times.append(_clock() - t0)
        return float(np.median(times) * 1e3)

    row["P_MB"] = dim * dim * 8 / 1e6
    row["pass_ms"] = timed(lambda: np.add(p, 0.0, out=p))
    row["bare_rank10_ms"] = timed(lambda: np.subtract(p, k @ s @ k.T, out=p))
    for stage in ("predict", "associate", "update", "augment", "step"):
        row[f"{stage}_x"] = row[f"{stage}_ms"] / row["pass_ms"]
    row["steps_per_s"] = 1e3 / row["step_ms"]
    row["update_over_bare"] = row["update_ms"] / row["bare_rank10_ms"]
    row["step_over_bare"] = row["step_ms"] / row["bare_rank10_ms"]
    return row


def _available_bytes() -> float:
    """MemAvailable from /proc/meminfo (inf where unknown)."""
    try:
        with open("/proc/meminfo", encoding="ascii") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    return float("inf")


def filter_step_table(sizes: list[int], repeats: int = 30) -> list[dict[str, Any]]:
    """One row per size; a size whose P does not fit in memory gets a row saying so."""
    rows: list[dict[str, Any]] = []
    for n in sizes:
        dim = 3 + 2 * n
        if _MEMORY_COPIES * dim * dim * 8 > _available_bytes():
            rows.append({c: "skipped: memory" if c == "P_MB" else "" for c in FILTER_COLUMNS})
            rows[-1].update(n=n, N=dim)
            continue
        # Big sizes take long per repetition and are steady: fewer repetitions.
        rows.append(filter_step_row(n, repeats=repeats if n <= 1000 else max(5, repeats // 4)))
    return rows


def step_exponent(rows: list[dict[str, Any]], min_dim: int = 400) -> float:
    """Least-squares slope of log(step time) against log N over the sizes with N ≥ min_dim."""
    pts = [(r["N"], r["step_ms"]) for r in rows if isinstance(r.get("step_ms"), float)]
    pts = [(d, t) for d, t in pts if d >= min_dim]
    if len(pts) < 2:
        return float("nan")
    d, t = np.log(np.array(pts)).T
    return float(np.polyfit(d, t, 1)[0])


# -- all sections -------------------------------------------------------------------------


@dataclass
class BenchTable:
    """One benchmark section: its rows (for --json) and how to print them."""

    title: str
    columns: list[str]
    rows: list[dict[str, Any]]

    def render(self) -> Any:
        from rich.table import Table

        table = Table(title=self.title)
        for c in self.columns:
            table.add_column(c, justify="right")
        for r in self.rows:
            table.add_row(
                *[f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c]) for c in self.columns]
            )
        return table


SECTIONS = ("filter", "memory", "extraction", "realtime", "jcbb", "icp")
MEMORY_COLUMNS = [
    "n", "N", "P_MB", "baseline_rss_MB", "peak_rss_MB", "peak_over_P", "added_over_P",
]  # fmt: skip


def memory_probe(n: int, steps: int = 20, seed: int = 0) -> dict[str, Any]:
    """Peak RSS of whole filter steps at n features, in this process (run it in a fresh one:
    ``memory_row``). ``added_over_P`` counts only what the state and the steps added."""

    def rss_mb(field: str = "VmRSS") -> float:
        # VmHWM is this process's peak RSS (ru_maxrss would carry the parent's across fork).
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
        return float("nan")

    rng = np.random.default_rng(seed)
    baseline = rss_mb()
    state = _random_map(n, rng)
    gate = chi2_threshold(0.95)
    q, u = np.diag([1e-4, 1e-4, 1e-5]), np.array([0.1, 0.0, 0.01])
    r_obs = np.tile(np.diag([1e-3, 1e-4]), (6, 1, 1))
    for _ in range(steps):
        state.predict(u, q)
        seen = rng.choice(state.n_features, size=5, replace=False)
        z = LINE_MODEL.predict(state.pose, state.feature_values(seen))[0]
        z[:, 0] = np.abs(z[:, 0])
        z = np.vstack([z + rng.normal(size=(5, 2)) * [0.005, 0.002], [[40.0, 0.5]]])
        c = compatibility(state, FeatureKind.LINE, z, r_obs, judged_below=gate, held_only=True)
        a = nearest_neighbour(c, gate)
        update_with_pairs(state, [(c, a.pairs)])
        state.augment(z[a.new], r_obs[a.new], FeatureKind.LINE)
    peak = rss_mb("VmHWM")
    p_mb = state.dim**2 * 8 / 2**20
    return {
        "n": n,
        "N": state.dim,
        "P_MB": p_mb,
        "baseline_rss_MB": baseline,
        "peak_rss_MB": peak,
        "peak_over_P": peak / p_mb,
        "added_over_P": (peak - baseline) / p_mb,
    }


def memory_row(n: int) -> dict[str, Any]:
    """:func:`memory_probe` in a fresh interpreter, so the peak is this size's alone."""
    import json
    import subprocess
    import sys

    code = (
        "import json; from lineslam.jobs.bench import memory_probe; "
        f"print(json.dumps(memory_probe({n})))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True
    ).stdout
    return dict(json.loads(out.strip().splitlines()[-1]))


def realtime_row(path: Path, label: str, motion_process: str = "off") -> dict[str, Any]:
    """End-to-end SLAM on a real log (reading, extraction, filter): data time / wall time.
    ``motion_process`` "on": the motion input in a second process (jobs/motion_process.py);
    its CPU is ``worker_cpu_s`` (the filter's process: ``cpu_s``)."""
    import resource

    from lineslam.configure import build_config
    from lineslam.jobs.runner import run_source

    def children_cpu() -> float:
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        return usage.ru_utime + usage.ru_stime

    config, kind = build_config(None, path, {})
    config = config.model_copy(update={"output": config.output.model_copy(update={"plots": False})})
    t0, c0, w0 = time.perf_counter(), time.process_time(), children_cpu()
    result = run_source(path, kind, config, motion_process=motion_process)  # type: ignore[arg-type]
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    worker = children_cpu() - w0
    return {
        "dataset": label,
        "motion_process": motion_process,
        "worker_cpu_s": worker,
        # With two free cores the slower of the two processes sets the pace (waits aside).
        "realtime_factor_two_cores": result.data_duration_s / max(cpu, worker, 1e-9),
        "scans": result.steps,
        "features": len(result.map),
        "data_s": result.data_duration_s,
        "wall_s": wall,
        "realtime_factor": result.data_duration_s / wall if wall > 0 else float("nan"),
        # CPU time is what a shared machine's load distorts least.
        "cpu_s": cpu,
        "realtime_factor_cpu": result.data_duration_s / (cpu + worker) if cpu > 0 else float("nan"),
        "ms_per_scan": wall / max(result.steps, 1) * 1e3,
        "target_ratio": result.data_duration_s / wall / 1000.0 if wall > 0 else float("nan"),
    }


def run_benchmarks(
    sizes: list[int],
    repeats: int = 30,
    sections: set[str] | None = None,
    intel: Path | None = None,
) -> dict[str, BenchTable]:
    """Every requested section, measured in this run."""
    from lineslam.errors import ConfigError

    wanted = set(SECTIONS) if sections is None else sections
    unknown = wanted - set(SECTIONS)
    if unknown:
        raise ConfigError(f"unknown bench section(s): {', '.join(sorted(unknown))}")
    tables: dict[str, BenchTable] = {}
    if "filter" in wanted:
        filter_rows = filter_step_table(sizes, repeats=repeats)
        tables["filter"] = BenchTable(
            "filter step; m = 5 observed lines + 1 new; *_x = stage time / one read+write pass "
            f"over P (pass_ms); step time ∝ N^{step_exponent(filter_rows):.2f} (N ≥ 400)",
            FILTER_COLUMNS,
            filter_rows,
        )
    if "memory" in wanted:
        mem_sizes = [n for n in sizes if n >= 400] or sizes
        tables["memory"] = BenchTable(
            "peak RSS of 20 whole steps against the bytes of P (MB = 2²⁰ B); target ≤ 3× at "
            "n = 2,000",
            MEMORY_COLUMNS,
            [memory_row(n) for n in mem_sizes],
        )
    if "extraction" in wanted:
        from lineslam.frontend.bench import benchmark_line_extraction

        rows: list[dict[str, Any]] = [dict(r) for r in benchmark_line_extraction()]
        tables["extraction"] = BenchTable(
            "line extraction (synthetic room scans); ratio to the 5,000 scans/s target",
            list(rows[0].keys()) if rows else [],
            rows,
        )
    if "realtime" in wanted:
        import os

        data = Path(os.environ.get("LINESLAM_DATA", Path.cwd().parent / "shared" / "data"))
        path = intel if intel is not None else data / "intel-lab" / "intel-raw.clf"
        # One process, then the motion input in a second one (same results, jobs/motion_process.py).
        modes = ("off", "on")
        realtime = [realtime_row(path, "intel", m) for m in modes] if path.is_file() else []
        tables["realtime"] = BenchTable(
            "SLAM end to end on a real log, the motion input in this process (off) or a second "
            "one (on); cpu_s: this process, realtime_factor_cpu: over both processes' CPU, "
            "_two_cores: over the larger of the two; target ratio = factor / 1,000",
            [
                "dataset",
                "motion_process",
                "scans",
                "features",
                "data_s",
                "wall_s",
                "realtime_factor",
                "cpu_s",
                "realtime_factor_cpu",
                "worker_cpu_s",
                "realtime_factor_two_cores",
                "ms_per_scan",
                "target_ratio",
            ],
            realtime,
        )
    if "jcbb" in wanted:
        tables["jcbb"] = BenchTable(
            "association per step (median ms): NN vs JCBB, m = 10 point observations, each "
            "with the shared compatibility",
            ["n", "m", "candidates", "nodes", "paired", "nn_ms", "jcbb_ms", "jcbb_over_nn"],
            jcbb_table(sizes, repeats=repeats),
        )
    if "icp" in wanted:
        tables["icp"] = BenchTable(
            "ICP odometry per scan (median ms): prepare the reference + point-to-line match",
            ["beams", "points", "iterations", "error_mm", "prepare_ms", "icp_ms", "step_ms"],
            icp_table([180, 360, 720, 1080], repeats=repeats),
        )
    return tables


# -- JCBB -----------------------------------------------------------------------------------


def _point_map(n: int, rng: np.random.Generator) -> JointState:
    """n point landmarks (2 m apart on average, within 30 m), mapped precisely, then a poor
    prediction (σ 0.2 m, 3°) so that every observation has a few candidates."""
    state = JointState([0.0, 0.0, 0.0], covariance=np.diag([1e-6, 1e-6, 1e-8]), capacity=n + 16)
    side = 2.0 * np.sqrt(n)
    pts = rng.uniform(-0.5 * side, 0.5 * side, (n, 2)) + np.array([0.5 * side + 1.0, 0.0])
    z = POINT_MODEL.predict(state.pose, pts)[0]
    state.augment(z, np.tile(np.diag([1e-4, 1e-6]), (n, 1, 1)), FeatureKind.POINT)
    state.predict(np.array([0.3, 0.0, 0.0]), np.diag([0.04, 0.04, np.deg2rad(3.0) ** 2]))
    return state


def jcbb_row(n: int, m: int = 10, repeats: int = 30, seed: int = 0) -> dict[str, Any]:
    """Median association time (ms) of NN and of JCBB (each with the shared compatibility)
    for m point observations of the m landmarks nearest the robot, among n."""
    from lineslam.slam.associate import jcbb_search, joint_compatibility_branch_and_bound

    rng = np.random.default_rng(seed)
    state = _point_map(n, rng)
    pts = state.feature_values()
    truth = np.array([0.45, 0.1, np.deg2rad(2.0)])  # the prediction is off by ~1σ
    near = np.argsort(np.hypot(*(pts - truth[:2]).T))[:m]
    r = np.tile(np.diag([0.05**2, np.deg2rad(1.0) ** 2]), (m, 1, 1))
    z = POINT_MODEL.predict(truth, pts[near])[0] + rng.normal(size=(m, 2)) * [0.05, 0.017]
    gate, wide = chi2_threshold(0.95), chi2_threshold(0.9999)
    compat = compatibility(state, FeatureKind.POINT, z, r)
    search = jcbb_search(compat, state, 0.95)

    def nn(s: JointState) -> None:
        nearest_neighbour(compatibility(s, FeatureKind.POINT, z, r), gate, wide)

    def jcbb(s: JointState) -> None:
        c = compatibility(s, FeatureKind.POINT, z, r)
        joint_compatibility_branch_and_bound(c, s, 0.95, new_confidence=0.9999)

    row: dict[str, Any] = {
        "n": n,
        "m": m,
        "candidates": float((compat.d2 < gate).sum(axis=1).mean()),
        "nodes": search.nodes,
        "paired": len(search.pairs),
    }
    row["nn_ms"] = _median_ms(state, nn, repeats)
    row["jcbb_ms"] = _median_ms(state, jcbb, repeats)
    row["jcbb_over_nn"] = row["jcbb_ms"] / row["nn_ms"]
    return row


def jcbb_table(sizes: list[int], m: int = 10, repeats: int = 30) -> list[dict[str, Any]]:
    return [jcbb_row(n, m=m, repeats=repeats) for n in sizes]


def format_jcbb_table(rows: list[dict[str, Any]]) -> Any:
    from rich.table import Table

    table = Table(title="association per step (median ms): NN vs JCBB, m point observations")
    cols = ["n", "m", "candidates", "nodes", "paired", "nn_ms", "jcbb_ms", "jcbb_over_nn"]
    heads = ["n", "m", "cand./obs", "JCBB nodes", "paired", "NN", "JCBB", "JCBB/NN"]
    for h in heads:
        table.add_column(h, justify="right")
    for r in rows:
        table.add_row(*[str(r[c]) if isinstance(r[c], int) else f"{r[c]:.3f}" for c in cols])
    return table


# -- ICP ------------------------------------------------------------------------------------


def icp_row(beams: int, repeats: int = 30, seed: int = 0) -> dict[str, Any]:
    """Median time (ms) to prepare a reference scan and to match the next one, ``beams`` over
    360° in the simulated room, 0.3 m and 5° apart, seeded 5 cm and 2° off."""
    from lineslam.frontend.icp import IcpParams, icp, prepare_reference
    from lineslam.frontend.line_extraction import LineExtractionParams, scan_points
    from lineslam.sim.robot import NoiseStreams, Sensors, SimConfig
    from lineslam.sim.world import default_world

    params, extraction = IcpParams(), LineExtractionParams()
    sensors = Sensors(default_world(), SimConfig(beams=beams), NoiseStreams.from_seed(seed))
    a = np.array([1.0, 0.5, 0.2])
    u = np.array([0.3, 0.02, np.deg2rad(5.0)])
    pts_a = scan_points(sensors.scan(sensors.cast(a), 0.0), extraction)[0]
    pts_b = scan_points(sensors.scan(sensors.cast(compose(a, u)), 1.0), extraction)[0]
    seed_u = u + np.array([0.05, -0.03, np.deg2rad(2.0)])
    ref = prepare_reference(pts_a, params)
    result = icp(ref, pts_b, seed_u, params)

    def timed(work: Callable[[], object]) -> float:
        times = []
        for _ in range(repeats):
            t0 = _clock()
            work()
            times.append(_clock() - t0)
        return float(np.median(times) * 1e3)

    row: dict[str, Any] = {
        "beams": beams,
        "points": int(pts_b.shape[0]),
        "iterations": result.iterations,
        "error_mm": float(np.hypot(*(result.delta - u)[:2]) * 1e3),
    }
    row["prepare_ms"] = timed(lambda: prepare_reference(pts_a, params))
    row["icp_ms"] = timed(lambda: icp(ref, pts_b, seed_u, params))
    row["step_ms"] = row["prepare_ms"] + row["icp_ms"]
    return row


def icp_table(beams: list[int], repeats: int = 30) -> list[dict[str, Any]]:
    return [icp_row(b, repeats=repeats) for b in beams]


def format_icp_table(rows: list[dict[str, Any]]) -> Any:
    from rich.table import Table

    table = Table(title="ICP odometry per scan (median ms): reference + point-to-line match")
    cols = ["beams", "points", "iterations", "error_mm", "prepare_ms", "icp_ms", "step_ms"]
    heads = ["beams", "points", "iterations", "error [mm]", "prepare", "match", "per scan"]
    for h in heads:
        table.add_column(h, justify="right")
    for r in rows:
        table.add_row(*[str(r[c]) if isinstance(r[c], int) else f"{r[c]:.3f}" for c in cols])
    return table
