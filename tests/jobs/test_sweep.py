"""Sweeps: the grid, the merged CSV, and identical results on every executor (Ray included)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import pytest

from lineslam.config import Config
from lineslam.errors import ConfigError
from lineslam.jobs.parallel import ExecutorSpec, map_tasks
from lineslam.jobs.sweep import (
    TIMING_COLUMNS,
    computed,
    configure,
    grid,
    run_sweep,
    to_csv,
    write_sweep,
)


def short_world(laps: float = 0.25) -> Config:
    base = Config()
    return base.model_copy(update={"sim": base.sim.model_copy(update={"laps": laps})})


def test_grid_is_every_combination_times_every_seed_in_order() -> None:
    params = {"association.confidence": [0.9, 0.99], "motion.sigma_xy_m": [0.02, 0.03, 0.04]}
    tasks = grid(short_world(), [5, 6], params)
    assert len(tasks) == 2 * 3 * 2
    assert [t.index for t in tasks] == list(range(12))
    assert [t.seed for t in tasks[:2]] == [5, 6]
    first, last = dict(tasks[0].params), dict(tasks[-1].params)
    assert first == {"association.confidence": 0.9, "motion.sigma_xy_m": 0.02}
    assert last == {"association.confidence": 0.99, "motion.sigma_xy_m": 0.04}
    assert tasks[-1].config.association.confidence == 0.99
    assert tasks[-1].config.motion.sigma_xy_m == 0.04
    assert tasks[-1].config.sim.seed == 6
    assert tasks[-1].config.sim.laps == 0.25  # the base is kept


def test_invalid_sweep_values_fail_before_running() -> None:
    with pytest.raises(ConfigError, match=r"association\.confidence"):
        configure(short_world(), {"association.confidence": 1.5}, 0)
    with pytest.raises(ConfigError, match="no values"):
        grid(short_world(), [0], {"motion.sigma_xy_m": []})
    with pytest.raises(ConfigError, match="seed"):
        grid(short_world(), [], {})


def test_unknown_executor_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="executor"):
        map_tasks(abs, [1], ExecutorSpec(kind="gpu"))  # type: ignore[arg-type]


def test_csv_holds_every_row_and_column(tmp_path: Path) -> None:
    rows = run_sweep(
        short_world(0.1),
        range(3),
        {"association.confidence": [0.9, 0.99]},
        executor=ExecutorSpec("sequential"),
    )
    files = write_sweep(rows, tmp_path / "sweep", params=["association.confidence"])
    assert files[0].name == "sweep.csv"
    assert any(f.suffix == ".png" for f in files)
    table = list(csv.DictReader(io.StringIO(files[0].read_text())))
    assert len(table) == 6
    for row, original in zip(table, rows, strict=True):
        assert int(row["seed"]) == original["seed"]
        assert float(row["ate_rmse_m"]) == original["ate_rmse_m"]  # repr precision round-trips
        assert float(row["association.confidence"]) == original["association.confidence"]
    assert to_csv(rows) == files[0].read_text()


def test_processes_match_sequential_exactly() -> None:
    params = {"motion.sigma_theta_deg": [2.0, 3.0]}
    seq = run_sweep(short_world(0.1), range(4), params, executor=ExecutorSpec("sequential"))
    par = run_sweep(short_world(0.1), range(4), params, executor=ExecutorSpec("process", workers=2))
    assert [computed(r) for r in par] == [computed(r) for r in seq]
    assert TIMING_COLUMNS & set(seq[0])  # timing columns exist but are not compared


def test_hundred_runs_on_local_ray_match_sequential_exactly() -> None:
    pytest.importorskip("ray")
    params = {"association.confidence": [0.9, 0.99]}
    seeds = range(50)  # 2 × 50 = 100 runs
    seq = run_sweep(short_world(), seeds, params, executor=ExecutorSpec("sequential"))
    on_ray = run_sweep(
        short_world(), seeds, params, executor=ExecutorSpec("ray", workers=2, chunk_size=10)
    )
    assert len(on_ray) == len(seq) == 100
    assert [computed(r) for r in on_ray] == [computed(r) for r in seq]
    # The runs differ from each other (the equality is not of constants).
    assert len({r["ate_rmse_m"] for r in seq}) > 90
