"""Parameter sweeps: a grid of seeds × parameter values on the simulated world, run in parallel.

Each grid point is one seeded run (``pipeline.run`` on ``SimulatedSource``) reduced to its
``evaluate.run_metrics``. Runs are deterministic functions of their config, and ``parallel``
returns results in task order, so the merged table is the same whether the grid ran in this
process, in local processes or on a Ray cluster — except for the wall-clock columns
(``TIMING_COLUMNS``), which are measured, not computed.

    rows = run_sweep(Config(), seeds=range(10), params={"association.confidence": [0.9, 0.99]})
    write_sweep(rows, Path("results/sweep"))   # sweep.csv + one plot per swept parameter
"""

from __future__ import annotations

import csv
import io
import itertools
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lineslam.config import Config, load_config, merge_overrides, set_dotted
from lineslam.errors import ConfigError
from lineslam.jobs.parallel import ExecutorSpec, map_tasks

# Measured, not computed: they differ between any two executions of the same run.
TIMING_COLUMNS = frozenset(
    {"runtime_s", "realtime_factor", "step_time_ms.mean", "step_time_ms.max", "worker_time_s"}
)

Row = dict[str, Any]


@dataclass(frozen=True)
class SweepTask:
    """One grid point: its position in the grid, the swept values and the full config."""

    index: int
    seed: int
    params: tuple[tuple[str, Any], ...]
    config: Config


def configure(base: Config, params: Mapping[str, Any], seed: int) -> Config:
    """``base`` with dotted ``params`` (e.g. ``motion.sigma_xy_m``) and ``sim.seed`` set.

    Raises ConfigError naming the key when a value is invalid, before anything runs.
    """
    overrides: dict[str, Any] = {}
    for key, value in params.items():
        overrides = merge_overrides(overrides, set_dotted({}, key, value))
    overrides = merge_overrides(overrides, {"sim": {"seed": int(seed)}})
    return load_config(None, overrides, base=base.model_dump(mode="json"))


def grid(
    base: Config, seeds: Iterable[int], params: Mapping[str, Sequence[Any]]
) -> list[SweepTask]:
    """Every combination of parameter values (in the order given) × every seed."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ConfigError("a sweep needs at least one seed")
    keys = list(params)
    for key in keys:
        if not params[key]:
            raise ConfigError(f"sweep parameter {key!r} has no values")
    tasks: list[SweepTask] = []
    for values in itertools.product(*(params[k] for k in keys)):
        point = dict(zip(keys, values, strict=True))
        for seed in seeds:
            tasks.append(
                SweepTask(
                    index=len(tasks),
                    seed=seed,
                    params=tuple(point.items()),
                    config=configure(base, point, seed),
                )
            )
    return tasks


def flatten(metrics: Mapping[str, Any], prefix: str = "") -> Row:
    """Nested metrics → one flat row (``associations.correct``, ``step_time_ms.mean``, ...)."""
    out: Row = {}
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def run_task(task: SweepTask) -> Row:
    """One grid point: run the simulated world and return its row (module level: picklable)."""
    import time

    from lineslam.evaluate import run_metrics
    from lineslam.jobs.runner import run
    from lineslam.sim import SimulatedSource

    t0 = time.perf_counter()
    result = run(SimulatedSource(task.config.sim), task.config, source_kind="sim")
    row: Row = {"index": task.index, "seed": task.seed, **dict(task.params)}
    row.update(flatten(run_metrics(result)))
    row["worker_time_s"] = time.perf_counter() - t0
    return row


def run_sweep(
    base: Config,
    seeds: Iterable[int],
    params: Mapping[str, Sequence[Any]] | None = None,
    *,
    executor: ExecutorSpec | None = None,
    on_done: Callable[[int], None] | None = None,
) -> list[Row]:
    """Run the grid on ``executor`` (default: local processes); rows in grid order."""
    tasks = grid(base, seeds, params or {})
    return map_tasks(run_task, tasks, executor or ExecutorSpec(), on_done=on_done)


def computed(row: Mapping[str, Any]) -> Row:
    """A row without its wall-clock columns: what must agree between executors."""
    return {k: v for k, v in row.items() if k not in TIMING_COLUMNS}


def columns(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Union of the rows' keys, in first-seen order."""
    seen: dict[str, None] = {}
    for row in rows:
        for key in row:
            seen.setdefault(key, None)
    return list(seen)


def to_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    """The merged table as CSV text (missing values empty; floats with repr precision)."""
    buf = io.StringIO()
    names = columns(rows)
    writer = csv.DictWriter(buf, fieldnames=names, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in names})
    return buf.getvalue()


def summary_rows(
    rows: Sequence[Mapping[str, Any]], params: Sequence[str], metric: str
) -> list[Row]:
    """Mean, std and count of ``metric`` per parameter combination (the table users read)."""
    import numpy as np

    groups: dict[tuple[Any, ...], list[float]] = {}
    for row in rows:
        key = tuple(row.get(p) for p in params)
        value = row.get(metric)
        groups.setdefault(key, [])
        if value is not None:
            groups[key].append(float(value))
    out = []
    for key, values in groups.items():
        arr = np.asarray(values, dtype=float)
        out.append(
            {
                **dict(zip(params, key, strict=True)),
                "runs": int(arr.size),
                f"{metric}.mean": float(arr.mean()) if arr.size else None,
                f"{metric}.std": float(arr.std()) if arr.size else None,
            }
        )
    return out


def write_sweep(
    rows: Sequence[Mapping[str, Any]],
    out_dir: Path,
    params: Sequence[str] = (),
    metrics: Sequence[str] = ("ate_rmse_m", "anees"),
    plots: bool = True,
) -> list[Path]:
    """sweep.csv (all runs) and, per swept parameter and metric, a PNG plot."""
    from lineslam.files import atomic_write, prepare_folder

    out = prepare_folder(out_dir)
    files = [atomic_write(out / "sweep.csv", to_csv(rows))]
    if not plots or not rows:
        return files
    from lineslam.jobs.montecarlo_plots import plot_sweep

    x_params = list(params) or ["seed"]
    for x in x_params:
        others = [p for p in params if p != x]
        for metric in metrics:
            if all(r.get(metric) is None for r in rows):
                continue
            grouped = [{**r, "group": ", ".join(f"{p}={r.get(p)}" for p in others)} for r in rows]
            name = f"sweep_{metric}_vs_{x}.png".replace("/", "_")
            files.append(plot_sweep(grouped, x, metric, out / name))
    return files
